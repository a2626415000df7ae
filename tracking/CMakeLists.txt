# adit_tracking: the tracking core and its sources (see README.md). One library; the source
# lists below are grouped by area so each area's files are listed in one place.
set(ADIT_TRACKING_CORE_SOURCES
  src/camera.cpp
  src/laser_line.cpp
  src/laser_plane.cpp
  src/markers.cpp
  src/stereo_depth.cpp
  src/absolute_orientation.cpp
  src/registration.cpp
  src/features.cpp
  src/visual_odometry.cpp
  src/led_tracking.cpp
  src/tracker_chain.cpp
  src/tracker_calibration.cpp
  src/survey_calibration.cpp
  src/line_scanner.cpp
  src/sphere_fit.cpp
)
# sources/: recorded data (dataset format, replay, RGB-D sequences) and calibration.
set(ADIT_TRACKING_DATASET_SOURCES
  src/sources/rgbd_sequence.cpp
  src/sources/dataset.cpp
  src/sources/replay.cpp
  src/sources/stereo_pairing.cpp
  src/sources/survey.cpp
  src/calibration.cpp
)
# sources/sim: the Embree simulator.
set(ADIT_TRACKING_SIM_SOURCES
  src/sources/sim/artefacts.cpp
  src/sources/sim/renderer.cpp
  src/sources/sim/route.cpp
  src/sources/sim/scanner.cpp
  src/sources/sim/scanner_sim.cpp
  src/sources/sim/scene.cpp
  src/sources/sim/simulator.cpp
  src/sources/sim/vehicle.cpp
  src/map_evaluation.cpp  # scores maps with the simulator's scene ray casting
)
# sources/live: Aravis cameras.
set(ADIT_TRACKING_LIVE_SOURCES
  src/sources/live/aravis_camera.cpp
  src/sources/live/aravis_stereo.cpp
  src/sources/live/live_recorder.cpp
)

# PCL for ICP (registration.cpp only; its headers stay out of every other translation unit).
# Its imported targets are linked one by one: PCL_LIBRARIES (and pcl_registration, through
# pcl_features) would drag in VTK and Qt. registration.cpp compiles PCL's templates itself
# (PCL_NO_PRECOMPILE), so only pcl_common and pcl_kdtree are linked.
find_package(PCL 1.13 REQUIRED COMPONENTS common kdtree registration)

add_library(adit_tracking STATIC
  ${ADIT_TRACKING_CORE_SOURCES}
  ${ADIT_TRACKING_DATASET_SOURCES}
  ${ADIT_TRACKING_SIM_SOURCES}
  ${ADIT_TRACKING_LIVE_SOURCES}
)
target_include_directories(adit_tracking PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(adit_tracking
  PUBLIC adit_mapping Eigen3::Eigen opencv_core
  PRIVATE opencv_imgproc opencv_imgcodecs opencv_calib3d opencv_features2d opencv_video
          embree assimp::assimp PkgConfig::ARAVIS TBB::tbb
          pcl_common pcl_kdtree FLANN::FLANN)
adit_target(adit_tracking)
