"""m3net: M3Net (CVPR 2024) universal LiDAR segmentation with C++/CUDA torch custom ops."""
import torch  # noqa: F401  -- torch first: the extension links against its libraries

from ._loading import load_extension

_C, build_info = load_extension()

from . import ops  # noqa: E402  -- registers fake kernels and autograd formulas

__version__ = "0.1.0"
WITH_CUDA: bool = bool(build_info.WITH_CUDA)

__all__ = ["ops", "WITH_CUDA", "__version__"]
