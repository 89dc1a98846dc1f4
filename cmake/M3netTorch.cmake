# Ask the Python that runs the build about its torch: where its CMake config lives, its version,
# and whether it is a CUDA build. scikit-build-core already puts site-packages on the prefix path;
# torch.utils.cmake_prefix_path is the fallback (e.g. plain `cmake` invocations).
execute_process(
  COMMAND "${Python_EXECUTABLE}" -c
          "import torch, torch.utils; print(torch.utils.cmake_prefix_path); print(torch.__version__); print(torch.version.cuda or '')"
  OUTPUT_VARIABLE _m3net_torch_info
  RESULT_VARIABLE _m3net_torch_rc
  OUTPUT_STRIP_TRAILING_WHITESPACE)
if(NOT _m3net_torch_rc EQUAL 0)
  message(FATAL_ERROR "m3net: `import torch` failed in ${Python_EXECUTABLE}. Install torch first, "
                      "then build with `pip install --no-build-isolation .`")
endif()
string(REPLACE "\n" ";" _m3net_torch_info "${_m3net_torch_info}")
list(GET _m3net_torch_info 0 _m3net_torch_prefix)
list(GET _m3net_torch_info 1 M3NET_TORCH_VERSION)
list(LENGTH _m3net_torch_info _m3net_len)
set(M3NET_TORCH_CUDA "")
if(_m3net_len GREATER 2)
  list(GET _m3net_torch_info 2 M3NET_TORCH_CUDA)
endif()
list(APPEND CMAKE_PREFIX_PATH "${_m3net_torch_prefix}")
message(STATUS "m3net: torch ${M3NET_TORCH_VERSION} (CUDA: '${M3NET_TORCH_CUDA}')")
