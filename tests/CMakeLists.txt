find_package(GTest REQUIRED)
include(GoogleTest)

# adit_add_test(NAME SOURCES... LIBS ... [PROPERTIES prop value ...]): one GoogleTest binary,
# cases discovered by CTest; PROPERTIES are added to every discovered case (e.g. RUN_SERIAL TRUE).
function(adit_add_test name)
  cmake_parse_arguments(T "" "" "SOURCES;LIBS;PROPERTIES" ${ARGN})
  add_executable(${name} ${T_SOURCES})
  target_link_libraries(${name} PRIVATE ${T_LIBS} GTest::gtest GTest::gtest_main)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/tests)
  target_compile_definitions(${name} PRIVATE ADIT_SHARED_DATA_DIR="${ADIT_SHARED_DATA_DIR}")
  adit_target(${name})
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600 ${T_PROPERTIES})
endfunction()

# Real recorded data lives beside the project (../shared/data), never in the repository.
set(ADIT_SHARED_DATA_DIR "${PROJECT_SOURCE_DIR}/../shared/data" CACHE PATH "Shared real data")

# adit_test_support: fixtures shared by tests and benches (tunnel scans; the Redwood frames are
# read with adit_tracking's RGB-D sequence reader).
add_library(adit_test_support STATIC
  support/tunnel_scans.cpp
  support/handheld_chain.cpp)
target_include_directories(adit_test_support PUBLIC ${PROJECT_SOURCE_DIR}/tests)
target_link_libraries(adit_test_support
  PUBLIC adit_tracking adit_mapping Eigen3::Eigen
  PRIVATE TBB::tbb)
adit_target(adit_test_support)

# adit_open3d_peer: Open3D (the peer) behind a light header; the only target that compiles
# Open3D's headers. Built only with ADIT_WITH_OPEN3D and Open3D installed.
if(ADIT_WITH_OPEN3D)
  # GLOBAL: the imported targets must be visible where bench/ links adit_open3d_peer.
  find_package(Open3D QUIET GLOBAL)
  if(Open3D_FOUND)
    find_package(OpenMP REQUIRED GLOBAL)
    add_library(adit_open3d_peer STATIC support/open3d_peer.cpp)
    target_link_libraries(adit_open3d_peer
      PUBLIC adit_test_support
      PRIVATE Open3D::Open3D OpenMP::OpenMP_CXX)
    adit_target(adit_open3d_peer)
  else()
    message(STATUS "Open3D not found: the Open3D comparisons are not built")
  endif()
endif()

adit_add_test(mapping_tests
  SOURCES
    unit/mapping/test_integrators.cpp
    unit/mapping/test_mesher.cpp
    unit/mapping/test_mesh_io.cpp
    unit/mapping/test_volume.cpp
    unit/mapping/test_snapshot.cpp
    unit/mapping/test_compare.cpp
  LIBS adit_mapping assimp::assimp)

# integratePoints' two band kernels (ray walk vs per-leaf slices) give the same volume.
adit_add_test(mapping_point_kernel_tests
  SOURCES unit/mapping/test_integrate_points_kernel.cpp
  LIBS adit_mapping)

adit_add_test(tracking_tests
  SOURCES unit/tracking/test_rgbd_sequence.cpp
          unit/tracking/test_dataset.cpp
          unit/tracking/test_survey.cpp
          unit/tracking/test_calibration.cpp
          unit/tracking/test_stereo_depth.cpp
          unit/tracking/test_laser_line.cpp
          unit/tracking/test_laser_line_window.cpp
          unit/tracking/test_laser_line_speed.cpp
          unit/tracking/test_laser_line_fast.cpp
          unit/tracking/test_markers.cpp
          unit/tracking/test_absolute_orientation.cpp
          unit/tracking/test_features.cpp
          unit/tracking/test_visual_odometry.cpp
          unit/tracking/test_vo_disparity_offset.cpp
          unit/tracking/test_led_tracking.cpp
          unit/tracking/test_tracker_chain.cpp
          unit/tracking/test_registration.cpp
          unit/tracking/test_map_evaluation.cpp
          unit/tracking/test_sphere_fit.cpp
  LIBS adit_tracking opencv_imgcodecs opencv_calib3d)

# The api facade (maps, runs, WAL, recovery); test_wal.cpp also tests api/src internals.
adit_add_test(api_tests
  SOURCES unit/api/test_requests.cpp
          unit/api/test_wal.cpp
          unit/api/test_map_service.cpp
  LIBS adit_api)
target_include_directories(api_tests PRIVATE ${PROJECT_SOURCE_DIR}/api/src)

# LED deblending (split merged LED blobs by a k-PSF fit).
# Stripe centres on a rendered ball through the stereo triangulation (kDogRawPeak's answer).
adit_add_test(laser_sphere_tests
  SOURCES unit/tracking/test_laser_line_sphere.cpp
  LIBS adit_tracking opencv_core)

adit_add_test(led_deblend_tests
  SOURCES unit/tracking/test_led_deblend.cpp
  LIBS adit_tracking opencv_core)

# Temporal filtering of the triangulated LEDs.
adit_add_test(led_temporal_tests
  SOURCES unit/tracking/test_led_temporal.cpp
  LIBS adit_tracking)

# The Embree simulator (sources/sim).
adit_add_test(sim_tests
  SOURCES unit/tracking/test_simulator.cpp
  LIBS adit_tracking opencv_imgproc opencv_calib3d opencv_imgcodecs)

# Issue 5: 10 m of the simulated tunnel tracked by the stereo visual odometry from images alone.
adit_add_test(tunnel_vo_tests
  SOURCES integration/test_tunnel_vo.cpp
  LIBS adit_tracking adit_mapping)

# Issue 4: a simulated handheld sweep through the LED tracker chain from raw tracker frames.
adit_add_test(handheld_chain_tests
  SOURCES integration/test_handheld_chain.cpp
  LIBS adit_tracking opencv_core)

# Issue 4: the bunny scanned through the whole chain (stripes, LEDs, chain, TSDF at 0.5 mm).
adit_add_test(bunny_chain_tests
  SOURCES integration/bunny_chain_test.cpp
  LIBS adit_test_support adit_tracking adit_mapping opencv_core)

# Issue 4: field self-calibration of an LED stereo tracker from the scanner's marker body.
adit_add_test(tracker_calibration_tests
  SOURCES unit/tracking/test_tracker_calibration.cpp
  LIBS adit_tracking)

# Issue 5: self-calibration of the survey vehicle's two stereo rigs by bundle adjustment.
adit_add_test(survey_calibration_tests
  SOURCES unit/tracking/test_survey_calibration.cpp
  LIBS adit_tracking)

# Live Aravis cameras against arv-fake-gv-camera-0.8 processes on 127.0.0.1. Serial: only one
# fake GigE Vision camera can serve UDP 127.0.0.1:3956 at a time.
adit_add_test(live_camera_tests
  SOURCES integration/test_live_camera.cpp
  LIBS adit_tracking opencv_core
  PROPERTIES RUN_SERIAL TRUE)
target_compile_definitions(live_camera_tests PRIVATE ADIT_CLI_PATH="$<TARGET_FILE:adit>")
add_dependencies(live_camera_tests adit)

# aditd against real processes on 127.0.0.1 (REST with curl and httplib, SIGTERM/SIGKILL,
# durability after kill -9).
adit_add_test(server_tests
  SOURCES integration/server/process.cpp
          integration/server/test_aditd.cpp
          integration/server/test_durability.cpp
          integration/server/test_grpc.cpp
          unit/server/test_status_map.cpp
          ${PROJECT_SOURCE_DIR}/server/src/aditd/status_map.cpp
  LIBS adit_api adit_proto PkgConfig::HTTPLIB nlohmann_json::nlohmann_json)
target_include_directories(server_tests PRIVATE ${PROJECT_SOURCE_DIR}/server/src/aditd)
target_compile_definitions(server_tests PRIVATE ADITD_PATH="$<TARGET_FILE:aditd>")
add_dependencies(server_tests aditd)

# Server-side survey sources (simulator runs tracked inside a real aditd).
adit_add_test(server_source_tests
  SOURCES integration/server/process.cpp
          integration/server/test_sources.cpp
  LIBS adit_api PkgConfig::HTTPLIB nlohmann_json::nlohmann_json)
target_compile_definitions(server_source_tests PRIVATE ADITD_PATH="$<TARGET_FILE:aditd>")
add_dependencies(server_source_tests aditd)

# The "aravis" source inside a real aditd against an arv-fake-gv-camera-0.8 on 127.0.0.1 and
# Aravis' in-process fake camera. Serial, as live_camera_tests: one fake GigE Vision camera.
adit_add_test(server_aravis_tests
  SOURCES integration/server/process.cpp
          integration/server/test_aravis_source.cpp
  LIBS adit_api PkgConfig::HTTPLIB nlohmann_json::nlohmann_json
  PROPERTIES RUN_SERIAL TRUE)
target_compile_definitions(server_aravis_tests PRIVATE ADITD_PATH="$<TARGET_FILE:aditd>")
add_dependencies(server_aravis_tests aditd)

# The gRPC API from Node (@grpc/grpc-js + @grpc/proto-loader on proto/adit/v1/*.proto): the
# client starts its own aditd. `npm ci` runs first as a fixture (needs the npm registry).
find_program(NODE_PROGRAM node)
find_program(NPM_PROGRAM npm)
if(NODE_PROGRAM AND NPM_PROGRAM)
  set(_grpc_node_dir ${CMAKE_CURRENT_SOURCE_DIR}/integration/grpc_node)
  add_test(NAME grpc_node_npm_ci COMMAND ${NPM_PROGRAM} ci --no-audit --no-fund
           WORKING_DIRECTORY ${_grpc_node_dir})
  set_tests_properties(grpc_node_npm_ci PROPERTIES FIXTURES_SETUP grpc_node_modules TIMEOUT 300)
  add_test(NAME grpc_node_client
           COMMAND ${NODE_PROGRAM} client.js $<TARGET_FILE:aditd> ${PROJECT_SOURCE_DIR}/proto
           WORKING_DIRECTORY ${_grpc_node_dir})
  set_tests_properties(grpc_node_client PROPERTIES FIXTURES_REQUIRED grpc_node_modules TIMEOUT 120)
else()
  message(STATUS "node/npm not found: the Node gRPC client test is not registered")
endif()

# Cross-check against Open3D on the real Redwood frames (a separate binary: Open3D is heavy).
if(TARGET adit_open3d_peer)
  adit_add_test(mapping_open3d_tests
    SOURCES unit/mapping/test_redwood_open3d.cpp
    LIBS adit_open3d_peer adit_test_support adit_mapping)
endif()

# Module graph: headers and sources include only what their module may use.
add_test(NAME ModuleIncludeRules
         COMMAND ${CMAKE_COMMAND} -DROOT=${PROJECT_SOURCE_DIR} -P ${CMAKE_CURRENT_SOURCE_DIR}/structure/check_module_includes.cmake)
add_test(NAME ModuleIncludeRulesCatchViolations
         COMMAND ${CMAKE_COMMAND} -DROOT=${CMAKE_CURRENT_SOURCE_DIR}/structure/violation_fixture
                 -P ${CMAKE_CURRENT_SOURCE_DIR}/structure/check_module_includes.cmake)
set_tests_properties(ModuleIncludeRulesCatchViolations PROPERTIES WILL_FAIL TRUE)

# The web viewer in a real browser (tests/e2e).
add_subdirectory(e2e)
