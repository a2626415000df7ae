# Fails when a module includes a module (or a third-party library) it may not use
# (DESIGN.md, "Modules and what each may depend on"). Run by CTest:
#   cmake -DROOT=<repo> -P check_module_includes.cmake
# Every #include "adit/<module>/..." and every #include <lib/...> of a known library in a
# module's headers and sources is checked against that module's allowed list.
cmake_minimum_required(VERSION 3.25)

set(allowed_mapping   mapping openvdb tbb Eigen)
set(allowed_tracking  tracking mapping openvdb tbb Eigen opencv2 embree3 arv pcl assimp)
set(allowed_api       api tracking mapping Eigen)
set(allowed_proto     proto google grpcpp)
# server: aditd talks to the core only through api (of mapping it includes only status.hpp,
# whose Status the api returns); the `adit` tool's offline commands (simulate,
# record, replay, calibrate, fuse-rgbd) call tracking and mapping directly.
set(allowed_server    server api proto tracking mapping Eigen httplib grpcpp google nlohmann spdlog CLI)
# Third-party include prefixes this check knows; anything else (std headers) is not checked.
set(known_libs openvdb tbb Eigen opencv2 embree3 arv pcl google grpcpp httplib nlohmann spdlog CLI open3d
               assimp tiny_gltf)

set(failures "")
foreach(module mapping tracking api proto server)
  # (find, not a CMake glob: globs are banned from this project's CMake files.)
  set(files "")
  if(IS_DIRECTORY "${ROOT}/${module}")
    execute_process(COMMAND find "${ROOT}/${module}" -type f ( -name *.hpp -o -name *.h -o -name *.cpp )
                    OUTPUT_VARIABLE found OUTPUT_STRIP_TRAILING_WHITESPACE)
    if(found)
      string(REPLACE "\n" ";" files "${found}")
    endif()
  endif()
  foreach(f ${files})
    file(STRINGS "${f}" lines REGEX "^[ \t]*#[ \t]*include")
    foreach(line ${lines})
      set(target "")
      if(line MATCHES "#[ \t]*include[ \t]*[\"<]adit/([a-z_]+)/")
        set(target ${CMAKE_MATCH_1})
      elseif(line MATCHES "#[ \t]*include[ \t]*<([A-Za-z0-9_]+)[/.>]")
        list(FIND known_libs "${CMAKE_MATCH_1}" known)
        if(known GREATER -1)
          set(target ${CMAKE_MATCH_1})
        endif()
      endif()
      if(target STREQUAL "")
        continue()
      endif()
      list(FIND allowed_${module} "${target}" ok)
      # Mesh export may use the header-only glTF writer (DESIGN.md: do not write GLB by hand).
      if(ok EQUAL -1 AND module STREQUAL "mapping" AND target STREQUAL "tiny_gltf")
        set(ok 0)
      endif()
      if(ok EQUAL -1)
        file(RELATIVE_PATH rel "${ROOT}" "${f}")
        string(APPEND failures "  ${rel}: ${module} may not include ${target}: ${line}\n")
      endif()
    endforeach()
  endforeach()
endforeach()

if(NOT failures STREQUAL "")
  message(FATAL_ERROR "module include rules violated:\n${failures}")
endif()
message(STATUS "module include rules hold")
