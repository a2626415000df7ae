# adit_npm_ci(STAMP_VAR COMMENT): copies package.json + package-lock.json of the calling
# directory into its build directory and runs `npm ci` there (pinned packages, never into the
# source tree). Sets STAMP_VAR to a file that custom commands can depend on.
function(adit_npm_ci stamp_var comment)
  find_program(ADIT_NPM npm REQUIRED)
  set(build ${CMAKE_CURRENT_BINARY_DIR})
  set(stamp ${build}/node_modules/.adit-installed)
  add_custom_command(
    OUTPUT ${stamp}
    COMMAND ${CMAKE_COMMAND} -E copy ${CMAKE_CURRENT_SOURCE_DIR}/package.json
            ${CMAKE_CURRENT_SOURCE_DIR}/package-lock.json ${build}
    COMMAND ${ADIT_NPM} ci --no-audit --no-fund --loglevel=error --prefix ${build}
    COMMAND ${CMAKE_COMMAND} -E touch ${stamp}
    DEPENDS ${CMAKE_CURRENT_SOURCE_DIR}/package.json ${CMAKE_CURRENT_SOURCE_DIR}/package-lock.json
    COMMENT "${comment}"
    VERBATIM)
  set(${stamp_var} ${stamp} PARENT_SCOPE)
endfunction()
