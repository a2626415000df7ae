# The `adit` command-line tool (and, later, aditd). Only transport and orchestration here.
find_package(CLI11 CONFIG REQUIRED)
add_executable(adit src/adit_main.cpp)
target_link_libraries(adit PRIVATE adit_tracking adit_mapping CLI11::CLI11)
adit_target(adit)
