# The `adit` command-line tool (and, later, aditd). Only transport and orchestration here.
find_package(CLI11 CONFIG REQUIRED)
add_executable(adit src/adit_main.cpp src/cmd_record.cpp
                    src/cmd_replay.cpp src/cmd_calibrate.cpp src/cmd_simulate.cpp)
target_link_libraries(adit PRIVATE adit_tracking adit_mapping CLI11::CLI11)
adit_target(adit)

