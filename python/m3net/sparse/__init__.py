"""m3net's sparse-convolution engine: SparseTensor, kernel maps and nn-style layers."""
from .backend import BACKENDS, ConvBackend, current_backend, use_backend
from .conv import SparseConv3d, SparseInverseConv3d, SubMConv3d
from ..ops.kernel_map import KernelMap, build_downsample_map, build_submanifold_map
from ..ops.sparse_conv import use_conv_algorithm
from .modules import SparseBatchNorm, SparseReLU, sparse_cat
from .tensor import DomainRouting, KernelMapCache, KernelMapKey, SparseTensor

__all__ = [
    "BACKENDS",
    "ConvBackend",
    "DomainRouting",
    "KernelMap",
    "KernelMapCache",
    "KernelMapKey",
    "SparseBatchNorm",
    "SparseConv3d",
    "SparseInverseConv3d",
    "SparseReLU",
    "SparseTensor",
    "SubMConv3d",
    "build_downsample_map",
    "build_submanifold_map",
    "current_backend",
    "sparse_cat",
    "use_backend",
    "use_conv_algorithm",
]
