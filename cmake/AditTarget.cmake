# Integrator and mesher inner loops need SSE4.1 rounding and benefit from AVX2/FMA; every
# machine adit targets has them (x86-64-v3). Off by default where the build machine lacks AVX2.
set(_adit_has_avx2 OFF)
if(EXISTS /proc/cpuinfo)
  file(STRINGS /proc/cpuinfo _adit_flags REGEX "^flags.* avx2 " LIMIT_COUNT 1)
  if(_adit_flags)
    set(_adit_has_avx2 ON)
  endif()
endif()
option(ADIT_X86_64_V3 "Compile for x86-64-v3 (AVX2, FMA)" ${_adit_has_avx2})
# For every target of the project, not just ours: the flag changes Eigen's alignment of
# fixed-size types (e.g. Isometry3d), so all code sharing them must be built the same way.
if(ADIT_X86_64_V3 AND CMAKE_SYSTEM_PROCESSOR MATCHES "x86_64|AMD64")
  add_compile_options(-march=x86-64-v3)
endif()

# One place that gives every target of our own the language level and warnings.
# Third-party headers are included as SYSTEM so -Werror applies to our code only.
function(adit_target target)
  target_compile_features(${target} PUBLIC cxx_std_20)
  set_target_properties(${target} PROPERTIES CXX_EXTENSIONS OFF POSITION_INDEPENDENT_CODE ON)
  target_compile_options(${target} PRIVATE -Wall -Wextra -Wconversion -Werror)
endfunction()
