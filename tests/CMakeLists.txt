find_package(GTest REQUIRED)
include(GoogleTest)

# adit_add_test(NAME SOURCES... LIBS ...): one GoogleTest binary, cases discovered by CTest.
function(adit_add_test name)
  cmake_parse_arguments(T "" "" "SOURCES;LIBS" ${ARGN})
  add_executable(${name} ${T_SOURCES})
  target_link_libraries(${name} PRIVATE ${T_LIBS} GTest::gtest GTest::gtest_main)
  target_include_directories(${name} PRIVATE ${PROJECT_SOURCE_DIR}/tests)
  target_compile_definitions(${name} PRIVATE ADIT_SHARED_DATA_DIR="${ADIT_SHARED_DATA_DIR}")
  adit_target(${name})
  gtest_discover_tests(${name} DISCOVERY_TIMEOUT 60 PROPERTIES TIMEOUT 600)
endfunction()

# Real recorded data lives beside the project (../shared/data), never in the repository.
set(ADIT_SHARED_DATA_DIR "${PROJECT_SOURCE_DIR}/../shared/data" CACHE PATH "Shared real data")

adit_add_test(mapping_tests
  SOURCES
    unit/mapping/test_integrators.cpp
    unit/mapping/test_volume.cpp
    unit/mapping/test_snapshot.cpp
    unit/mapping/test_compare.cpp
  LIBS adit_mapping)

# Module graph: headers and sources include only what their module may use.
add_test(NAME ModuleIncludeRules
         COMMAND ${CMAKE_COMMAND} -DROOT=${PROJECT_SOURCE_DIR} -P ${CMAKE_CURRENT_SOURCE_DIR}/structure/check_module_includes.cmake)
add_test(NAME ModuleIncludeRulesCatchViolations
         COMMAND ${CMAKE_COMMAND} -DROOT=${CMAKE_CURRENT_SOURCE_DIR}/structure/violation_fixture
                 -P ${CMAKE_CURRENT_SOURCE_DIR}/structure/check_module_includes.cmake)
set_tests_properties(ModuleIncludeRulesCatchViolations PROPERTIES WILL_FAIL TRUE)
