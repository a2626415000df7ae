# Browser end-to-end test of the web viewer: node + playwright-core (npm, pinned by
# package-lock.json, installed into the build tree) driving Debian's headless chromium against
# a real aditd. The script is copied beside its node_modules (ES modules ignore NODE_PATH).
if(NOT TARGET aditd)
  return()
endif()
find_program(ADIT_NODE node REQUIRED)
set(e2e_build ${CMAKE_CURRENT_BINARY_DIR})
include(AditNpm)
adit_npm_ci(npm_stamp "npm ci (playwright-core) for the browser test")
add_custom_command(
  OUTPUT ${e2e_build}/viewer_e2e.mjs
  COMMAND ${CMAKE_COMMAND} -E copy ${CMAKE_CURRENT_SOURCE_DIR}/viewer_e2e.mjs ${e2e_build}
  DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/viewer_e2e.mjs ${npm_stamp}
  VERBATIM)
add_custom_target(adit_e2e ALL DEPENDS ${e2e_build}/viewer_e2e.mjs)
add_dependencies(adit_e2e aditd adit_web)

add_test(NAME ViewerEndToEnd
         COMMAND ${ADIT_NODE} ${e2e_build}/viewer_e2e.mjs --aditd $<TARGET_FILE:aditd>
                 --web ${ADIT_WEB_DIR} --out ${CMAKE_BINARY_DIR}/test-artifacts)
set_tests_properties(ViewerEndToEnd PROPERTIES TIMEOUT 300)
