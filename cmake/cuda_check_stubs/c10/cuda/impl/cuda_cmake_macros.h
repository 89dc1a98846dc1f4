// Stand-in for the header a CUDA build of torch generates; used ONLY by scripts/check_cuda_syntax.sh
// to compile-check .cu files on machines whose torch is a CPU build. Never used by the real build.
#pragma once
#define C10_CUDA_BUILD_MAIN_LIB
