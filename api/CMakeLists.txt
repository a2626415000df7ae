# adit_api: the transport-free facade (see README.md): maps, runs, durable ingest (write-ahead
# log), queries, recovery. Uses mapping and tracking only; knows nothing of HTTP, gRPC or JSON.
find_package(Threads REQUIRED)
find_package(ZLIB REQUIRED)  # crc32 of WAL records
add_library(adit_api STATIC
  src/requests.cpp
  src/codec.cpp
  src/durable_file.cpp
  src/wal.cpp
  src/map_service.cpp
  src/survey_source.cpp
)
target_include_directories(adit_api PUBLIC ${CMAKE_CURRENT_SOURCE_DIR}/include)
target_link_libraries(adit_api
  PUBLIC adit_mapping adit_tracking Eigen3::Eigen
  PRIVATE Threads::Threads ZLIB::ZLIB)
adit_target(adit_api)
