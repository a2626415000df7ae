# Benchmarks. mapping_bench runs adit and its peer (Open3D) side by side in one process and
# prints ratios; `bench/run NAME` builds and runs them (bench/README.md).
# simulator_bench needs only adit_tracking (bench/run simulator).
add_executable(simulator_bench simulator_bench.cpp)
target_link_libraries(simulator_bench PRIVATE adit_tracking opencv_core)
adit_target(simulator_bench)

# stereo_middlebury: adit's stereo disparity vs stock OpenCV SGBM on Middlebury Aloe
# (bench/run stereo_middlebury).
add_executable(stereo_middlebury_bench stereo_middlebury_bench.cpp)
target_link_libraries(stereo_middlebury_bench PRIVATE adit_tracking opencv_core opencv_calib3d
                                                      opencv_imgcodecs)
adit_target(stereo_middlebury_bench)

# longrange: the LED tracker chain, two trackers vs one over 14 m (000 Sect. 3.2;
# bench/run longrange).
add_executable(longrange_bench longrange_bench.cpp)
target_link_libraries(longrange_bench PRIVATE adit_tracking opencv_core)
adit_target(longrange_bench)

# plate: the bent plate scanned through the whole chain, fused and scored (000 Sect. 3.1, 3.3;
# bench/run plate).
add_executable(plate_bench plate_bench.cpp)
target_link_libraries(plate_bench PRIVATE adit_tracking adit_mapping opencv_core)
adit_target(plate_bench)

# line_speed: the laser-line path (extraction, triangulation, Eq. 8-9, TSDF) per 5 MP stereo pair
# on one core vs the memory-read floor and cv::remap (bench/run line_speed).
add_executable(line_speed_bench line_speed_bench.cpp)
target_link_libraries(line_speed_bench PRIVATE adit_tracking adit_mapping opencv_core opencv_imgproc
                                               opencv_imgcodecs TBB::tbb)
adit_target(line_speed_bench)

# tunnel_drift: simulated Edgar-mine survey runs tracked by the visual odometry, scored for
# drift, map RMS and completion against the scene (bench/run tunnel_drift).
add_executable(tunnel_drift_bench tunnel_drift_bench.cpp)
target_link_libraries(tunnel_drift_bench PRIVATE adit_tracking adit_mapping opencv_core)
adit_target(tunnel_drift_bench)

# vo_speed: visual odometry frames/s at 640x480 vs stock OpenCV SGBM alone (bench/run vo_speed).
add_executable(vo_speed_bench vo_speed_bench.cpp)
target_link_libraries(vo_speed_bench PRIVATE adit_tracking adit_mapping opencv_core opencv_calib3d
                                             TBB::tbb)
adit_target(vo_speed_bench)

# redwood_odometry: correlation feature matching + RANSAC pose between consecutive real RGB-D
# frames against trajectory.log (bench/run redwood_odometry).
add_executable(redwood_odometry_bench redwood_odometry_bench.cpp)
target_link_libraries(redwood_odometry_bench PRIVATE adit_tracking opencv_core opencv_imgproc
                                                     opencv_imgcodecs)
adit_target(redwood_odometry_bench)

# server_load: a real aditd (spawned like the integration tests do) under ingest and mesh
# polling, then full-mesh throughput against nginx (bench/run server_load).
add_executable(server_load server_load.cpp
                           ${PROJECT_SOURCE_DIR}/tests/integration/server/process.cpp)
target_include_directories(server_load PRIVATE ${PROJECT_SOURCE_DIR}/tests/integration/server)
target_link_libraries(server_load PRIVATE adit_tracking adit_proto PkgConfig::HTTPLIB
                                          nlohmann_json::nlohmann_json)
target_compile_definitions(server_load PRIVATE ADITD_PATH="$<TARGET_FILE:aditd>"
                                               ADIT_REPO_ROOT="${PROJECT_SOURCE_DIR}")
add_dependencies(server_load aditd)
adit_target(server_load)

if(NOT TARGET adit_test_support)
  message(STATUS "bench/: needs adit_test_support (ADIT_BUILD_TESTS=ON); benches not built")
  return()
endif()
# ballbar: the ball bar of 004 Sect. 5.2 at ten placements through the whole chain, spheres
# fitted to the fused TSDF's zero crossings (bench/run ballbar).
add_executable(ballbar_bench ballbar_bench.cpp)
target_link_libraries(ballbar_bench PRIVATE adit_test_support adit_tracking adit_mapping opencv_core)
adit_target(ballbar_bench)

if(NOT TARGET adit_open3d_peer)
  message(STATUS "bench/: Open3D (the peer) not available; mapping_bench not built")
  return()
endif()

add_executable(mapping_bench mapping_bench.cpp)
target_link_libraries(mapping_bench PRIVATE adit_open3d_peer adit_test_support adit_mapping TBB::tbb)
target_compile_definitions(mapping_bench PRIVATE ADIT_REPO_ROOT="${PROJECT_SOURCE_DIR}")
adit_target(mapping_bench)
