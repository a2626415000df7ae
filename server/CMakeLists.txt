# The `adit` command-line tool (and, later, aditd). Only transport and orchestration here.
add_subdirectory(web)  # the web viewer bundle (ADIT_WEB_DIR)
find_package(CLI11 CONFIG REQUIRED)
add_executable(adit src/adit_main.cpp src/cmd_client.cpp src/cmd_record.cpp
                    src/cmd_replay.cpp src/cmd_calibrate.cpp src/cmd_simulate.cpp)
target_link_libraries(adit PRIVATE adit_tracking adit_mapping CLI11::CLI11
                                   PkgConfig::HTTPLIB nlohmann_json::nlohmann_json)
adit_target(adit)

# aditd: the map server (REST over cpp-httplib, gRPC). Transport, conversion, auth, metrics.
find_package(Threads REQUIRED)
add_executable(aditd
  src/aditd/main.cpp
  src/aditd/config.cpp
  src/aditd/auth.cpp
  src/aditd/metrics.cpp
  src/aditd/status_map.cpp
  src/aditd/json_codec.cpp
  src/aditd/proto_codec.cpp
  src/aditd/http_server.cpp
  src/aditd/grpc_server.cpp)
target_link_libraries(aditd PRIVATE adit_api adit_proto PkgConfig::HTTPLIB gRPC::grpc++
  nlohmann_json::nlohmann_json spdlog::spdlog CLI11::CLI11 Threads::Threads)
adit_target(aditd)
# Simulator run sources find their scenes (mines/) in the shared data beside the source tree.
target_compile_definitions(aditd PRIVATE
  ADIT_SCENES_DIR_DEFAULT="${PROJECT_SOURCE_DIR}/../shared/data")
if(ADIT_WEB_DIR)
  target_compile_definitions(aditd PRIVATE ADIT_WEB_DIR_DEFAULT="${ADIT_WEB_DIR}")
endif()
