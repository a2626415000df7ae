cmake_minimum_required(VERSION 3.25)
project(adit VERSION 0.1.0 LANGUAGES C CXX)

# Build type is the caller's choice; default to Release for a plain configure so the
# main job and benchmarks are not accidentally measured unoptimised.
if(NOT CMAKE_BUILD_TYPE AND NOT CMAKE_CONFIGURATION_TYPES)
  set(CMAKE_BUILD_TYPE Release CACHE STRING "Build type" FORCE)
endif()

list(APPEND CMAKE_MODULE_PATH ${CMAKE_CURRENT_SOURCE_DIR}/cmake)
include(AditTarget)

option(ADIT_BUILD_TESTS "Build the GoogleTest suite" ON)
option(ADIT_BUILD_BENCH "Build benchmarks and evaluation programs" ON)
option(ADIT_TSAN "Build with ThreadSanitizer (separate build directory)" OFF)
option(ADIT_WITH_OPEN3D "Link Open3D (the peer) into tests and benchmarks" ON)

find_program(CCACHE_PROGRAM ccache)
if(CCACHE_PROGRAM)
  set(CMAKE_CXX_COMPILER_LAUNCHER ${CCACHE_PROGRAM})
endif()

if(ADIT_TSAN)
  # ADIT_TSAN also makes the integrators run on std::threads instead of (uninstrumented) TBB,
  # see mapping/src/parallel.hpp.
  add_compile_options(-fsanitize=thread -g -O1)
  add_compile_definitions(ADIT_TSAN=1)
  add_link_options(-fsanitize=thread)
endif()

# Dependencies (Debian bookworm packages; see README.md).
find_package(TBB CONFIG REQUIRED)  # before OpenVDB, see DESIGN.md
list(APPEND CMAKE_MODULE_PATH /usr/lib/x86_64-linux-gnu/cmake/OpenVDB)
find_package(OpenVDB REQUIRED)
find_package(Eigen3 3.4 REQUIRED NO_MODULE)
find_package(OpenCV REQUIRED COMPONENTS core imgproc imgcodecs calib3d features2d video)
find_package(embree 3 CONFIG REQUIRED)        # target `embree` (simulator only)
find_package(assimp CONFIG REQUIRED)          # mesh import for the simulator and tests
find_package(PkgConfig REQUIRED)
pkg_check_modules(ARAVIS REQUIRED IMPORTED_TARGET aravis-0.8)     # live cameras
pkg_check_modules(HTTPLIB REQUIRED IMPORTED_TARGET cpp-httplib)   # see DESIGN.md: only this way
find_package(Protobuf REQUIRED)
find_package(gRPC CONFIG REQUIRED)
find_package(nlohmann_json CONFIG REQUIRED)
find_package(spdlog CONFIG REQUIRED)

enable_testing()

add_subdirectory(mapping)
add_subdirectory(tracking)
add_subdirectory(api)
add_subdirectory(proto)
add_subdirectory(server)
if(ADIT_BUILD_TESTS)
  add_subdirectory(tests)
endif()
if(ADIT_BUILD_BENCH)
  add_subdirectory(bench)
endif()
