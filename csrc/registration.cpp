// The one schema block of the m3net operator library. Each backend file registers its kernels
// with its own TORCH_LIBRARY_IMPL(m3net, CPU|CUDA, m); Python adds fake kernels and autograd
// formulas (python/m3net/ops/). Ops whose name starts with `_` exist for backward passes only.
#include <Python.h>
#include <torch/library.h>

// Importing `m3net._C` loads this shared object, which runs the registrations below. The module
// itself is empty: no libtorch_python linkage, no pybind11 ABI coupling.
extern "C" {
PyObject* PyInit__C(void) {
  static struct PyModuleDef module_def = {PyModuleDef_HEAD_INIT, "_C", nullptr, -1, nullptr};
  return PyModule_Create(&module_def);
}
}

TORCH_LIBRARY(m3net, m) {
  // ---- voxel hashing ---------------------------------------------------------------------
  // Unique voxels sorted by (b, x, y, z); point2voxel maps each point to its voxel row.
  m.def("voxelize(Tensor points, Tensor batch, Tensor voxel_size) -> "
        "(Tensor coords, Tensor point2voxel, Tensor counts)");
  // Hash table over unique (b, x, y, z) int32 rows: (keys int64 [cap], values int64 [cap]).
  m.def("hash_build(Tensor coords) -> (Tensor table_keys, Tensor table_values)");
  // Row index of each query coordinate in the table, -1 where absent.
  m.def("hash_query(Tensor table_keys, Tensor table_values, Tensor coords) -> Tensor");
  // Row reduction into segments (reduce = sum | mean | max); argmax is [S, C] for max, else [0].
  m.def("segment_reduce(Tensor src, Tensor index, SymInt num_segments, str reduce) -> "
        "(Tensor out, Tensor argmax)");
  m.def("gather_rows(Tensor src, Tensor index) -> Tensor");
  m.def("_segment_max_backward(Tensor grad_out, Tensor argmax, SymInt num_rows) -> Tensor");

  // ---- sparse convolution ----------------------------------------------------------------
  // (schemas added by the sparse-convolution family)

  // ---- point-to-pixel projection ---------------------------------------------------------
  // (schemas added by the projection family)

  // ---- mean-shift clustering -------------------------------------------------------------
  // (schemas added by the mean-shift family)
}
