# Browser end-to-end test of the web viewer: node + playwright-core (npm, pinned by
# package-lock.json, installed into the build tree) driving Debian's headless chromium against
# a real aditd. The script is copied beside its node_modules (ES modules ignore NODE_PATH).
if(NOT TARGET aditd)
  return()
endif()
find_program(ADIT_NODE node REQUIRED)
find_program(ADIT_NPM npm REQUIRED)
set(e2e_build ${CMAKE_CURRENT_BINARY_DIR})
add_custom_command(
  OUTPUT ${e2e_build}/node_modules/.adit-installed
  COMMAND ${CMAKE_COMMAND} -E copy ${CMAKE_CURRENT_SOURCE_DIR}/package.json
          ${CMAKE_CURRENT_SOURCE_DIR}/package-lock.json ${e2e_build}
  COMMAND ${ADIT_NPM} ci --no-audit --no-fund --loglevel=error --prefix ${e2e_build}
  COMMAND ${CMAKE_COMMAND} -E touch ${e2e_build}/node_modules/.adit-installed
  DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/package.json ${CMAKE_CURRENT_SOURCE_DIR}/package-lock.json
  COMMENT "npm ci (playwright-core) for the browser test"
  VERBATIM)
add_custom_command(
  OUTPUT ${e2e_build}/viewer_e2e.mjs
  COMMAND ${CMAKE_COMMAND} -E copy ${CMAKE_CURRENT_SOURCE_DIR}/viewer_e2e.mjs ${e2e_build}
  DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/viewer_e2e.mjs ${e2e_build}/node_modules/.adit-installed
  VERBATIM)
add_custom_target(adit_e2e ALL DEPENDS ${e2e_build}/viewer_e2e.mjs)
add_dependencies(adit_e2e aditd adit_web)

add_test(NAME ViewerEndToEnd
         COMMAND ${ADIT_NODE} ${e2e_build}/viewer_e2e.mjs --aditd $<TARGET_FILE:aditd>
                 --web ${ADIT_WEB_DIR} --out ${CMAKE_BINARY_DIR}/test-artifacts)
set_tests_properties(ViewerEndToEnd PROPERTIES TIMEOUT 300)
