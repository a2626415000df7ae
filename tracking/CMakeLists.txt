# adit_tracking: the tracking core and its sources (see README.md). So far: RGB-D sequences.
add_library(adit_tracking STATIC
  src/sources/rgbd_sequence.cpp
)
target_include_directories(adit_tracking PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(adit_tracking
  PUBLIC adit_mapping Eigen3::Eigen
  PRIVATE opencv_core opencv_imgcodecs)
adit_target(adit_tracking)
