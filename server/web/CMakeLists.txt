# The web viewer (index.html + src/*.js), bundled with three.js by esbuild. npm installs the
# pinned packages (package-lock.json) into the build tree, never into the source tree; the
# bundle lands in ${ADIT_WEB_DIR}, which aditd serves under /viewer/.
set(web_build ${CMAKE_CURRENT_BINARY_DIR})
set(ADIT_WEB_DIR ${web_build}/dist CACHE INTERNAL "Bundled web viewer")
set(viewer_sources
  ${CMAKE_CURRENT_SOURCE_DIR}/src/viewer.js
  ${CMAKE_CURRENT_SOURCE_DIR}/src/drift_plot.js)

include(AditNpm)
adit_npm_ci(npm_stamp "npm ci (three.js, esbuild) for the web viewer")

add_custom_command(
  OUTPUT ${ADIT_WEB_DIR}/viewer.js ${ADIT_WEB_DIR}/index.html
  COMMAND ${CMAKE_COMMAND} -E env NODE_PATH=${web_build}/node_modules
          ${web_build}/node_modules/.bin/esbuild ${CMAKE_CURRENT_SOURCE_DIR}/src/viewer.js
          --bundle --format=esm --minify --log-level=warning --outfile=${ADIT_WEB_DIR}/viewer.js
  COMMAND ${CMAKE_COMMAND} -E copy ${CMAKE_CURRENT_SOURCE_DIR}/index.html ${ADIT_WEB_DIR}/index.html
  DEPENDS ${npm_stamp} ${viewer_sources}
          ${CMAKE_CURRENT_SOURCE_DIR}/index.html
  COMMENT "Bundling the web viewer"
  VERBATIM)

add_custom_target(adit_web ALL DEPENDS ${ADIT_WEB_DIR}/viewer.js ${ADIT_WEB_DIR}/index.html)
