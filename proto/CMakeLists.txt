# adit_proto: adit/v1/*.proto and the generated messages and gRPC stubs (see README.md).
# Outputs land under the binary dir with the source-relative path, so code includes
# "adit/v1/map_service.grpc.pb.h".
set(ADIT_PROTO_FILES
  ${CMAKE_CURRENT_SOURCE_DIR}/adit/v1/measurements.proto
  ${CMAKE_CURRENT_SOURCE_DIR}/adit/v1/map_service.proto)
add_library(adit_proto STATIC ${ADIT_PROTO_FILES})
target_link_libraries(adit_proto PUBLIC protobuf::libprotobuf gRPC::grpc++)
target_include_directories(adit_proto SYSTEM PUBLIC ${CMAKE_CURRENT_BINARY_DIR})
set_target_properties(adit_proto PROPERTIES POSITION_INDEPENDENT_CODE ON)
protobuf_generate(TARGET adit_proto LANGUAGE cpp
  IMPORT_DIRS ${CMAKE_CURRENT_SOURCE_DIR}
  PROTOC_OUT_DIR ${CMAKE_CURRENT_BINARY_DIR})
protobuf_generate(TARGET adit_proto LANGUAGE grpc
  GENERATE_EXTENSIONS .grpc.pb.h .grpc.pb.cc
  PLUGIN "protoc-gen-grpc=$<TARGET_FILE:gRPC::grpc_cpp_plugin>"
  IMPORT_DIRS ${CMAKE_CURRENT_SOURCE_DIR}
  PROTOC_OUT_DIR ${CMAKE_CURRENT_BINARY_DIR})
# Where the .proto files are, for clients that load them at run time (the Node test).
set(ADIT_PROTO_DIR ${CMAKE_CURRENT_SOURCE_DIR} CACHE INTERNAL "adit .proto root")
