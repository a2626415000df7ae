# adit_mapping: the TSDF volume, integrators, view banks, mesher, snapshots, comparison.
# Depends on OpenVDB, TBB and Eigen only (DESIGN.md module graph).
add_library(adit_mapping STATIC
  src/status.cpp
  src/validation.cpp
  src/tsdf_volume.cpp
  src/integrators.cpp
  src/marching_cubes.cpp
  src/mesher.cpp
  src/mesh_io.cpp
  src/file_util.cpp
  src/keyframes.cpp
  src/view_bank.cpp
  src/snapshot.cpp
  src/compare.cpp
)
target_include_directories(adit_mapping PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(adit_mapping
  PUBLIC Eigen3::Eigen
  PRIVATE OpenVDB::openvdb TBB::tbb)
adit_target(adit_mapping)
