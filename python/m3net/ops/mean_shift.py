"""Mean-shift clustering (flat kernel, bin seeding) batched over the samples of a batch.

``mean_shift`` reproduces scikit-learn's
``MeanShift(bandwidth=h, bin_seeding=True, min_bin_freq=..., cluster_all=..., max_iter=...)``
sample by sample, in one call, on CPU (multi-threaded) and CUDA:

- seeds: points binned on a grid of side ``h`` (``round(p / h)``, half to even), bins in order of
  their first point, those with ``>= min_bin_freq`` points seeded at ``float32(bin) * float32(h)``;
  when every point has a bin of its own the points are the seeds (scikit-learn's fallback);
- each seed moves to the mean of the points within ``h`` (distance ``<= h``) until it moves by at
  most ``1e-3 h`` or ``max_iter + 1`` means were taken; its intensity is the size of its last window;
- centres sorted by (intensity, coordinates) descending; a centre within ``h`` of a kept one is a
  duplicate;
- every point gets its nearest centre (ties: the lower index); ``cluster_all=False`` leaves points
  farther than ``h`` from every centre at ``-1``.

The arithmetic is float64 whatever the input dtype, so the labels equal scikit-learn's on the
float64 points (numbering included). Where scikit-learn raises (no seed has a point within ``h``,
possible for D > 4; no bin reaches ``min_bin_freq``) the sample simply gets no centre (labels -1).
The neighbour search is a sorted grid of cells of side ``h`` (cost grows with the points near each
seed, not with N²). Not differentiable.
"""
from __future__ import annotations

from typing import NamedTuple, Sequence, Union

import torch
from torch import Tensor

__all__ = ["MAX_DIMS", "MeanShiftResult", "mean_shift"]

MAX_DIMS = 8


class MeanShiftResult(NamedTuple):
    """What :func:`mean_shift` returns.

    Attributes:
        labels: ``[N]`` int64 row of each point's centre in ``centers`` (-1: unassigned). Centres of
            one batch are numbered consecutively, sample after sample, so labels are unique per batch;
            ``labels - first_center[batch]`` gives scikit-learn's per-sample numbering.
        centers: ``[K, D]`` cluster centres (the points' dtype), sample after sample, each sample's in
            scikit-learn's ``cluster_centers_`` order.
        center_batch: ``[K]`` int64 sample of each centre.
    """

    labels: Tensor
    centers: Tensor
    center_batch: Tensor

    def first_center(self, num_samples: int) -> Tensor:
        """``[num_samples]`` row of each sample's first centre in ``centers``."""
        counts = torch.bincount(self.center_batch, minlength=num_samples)
        return torch.cumsum(counts, 0) - counts


Bandwidth = Union[float, Sequence[float], Tensor]


def mean_shift(
    points: Tensor,
    batch: Tensor | None,
    bandwidth: Bandwidth,
    *,
    min_bin_freq: int = 1,
    cluster_all: bool = True,
    max_iter: int = 300,
) -> MeanShiftResult:
    """Cluster ``points`` [N, D] (D <= 8) per sample.

    The arguments come in the order of the other point ops (``points, batch, ...``, as in
    ``voxelize`` and ``knn_query``): ``mean_shift(points, None, 1.2)`` clusters one sample.

    Args:
        points: ``[N, D]`` float32/float64.
        batch: ``[N]`` int64 sample index of each point in ``[0, B)``; None = one sample.
        bandwidth: the flat kernel's radius: one float for every sample, or one per sample ``[B]``
            (mixed-dataset batches: 1.2 for SemanticKITTI samples, 2.5 for nuScenes ...).
        min_bin_freq: bins with fewer points do not seed.
        cluster_all: False leaves points farther than ``bandwidth`` from every centre at -1.
        max_iter: at most ``max_iter + 1`` mean steps per seed (scikit-learn's count).
    """
    if batch is not None and not isinstance(batch, Tensor):
        raise TypeError(f"mean_shift(points, batch, bandwidth): `batch` must be an int64 tensor or None, got "
                        f"{type(batch).__name__} (a bandwidth in the batch's place?)")
    bw = torch.as_tensor(bandwidth, dtype=torch.float64).reshape(-1).to(points.device)
    if batch is None:
        if bw.numel() != 1:
            raise ValueError(f"mean_shift: {bw.numel()} bandwidths given but no `batch`; pass one bandwidth per sample with `batch`")
        batch = torch.zeros(points.shape[0], dtype=torch.long, device=points.device)
    elif bw.numel() == 1 and batch.numel():
        bw = bw.expand(int(batch.max()) + 1).contiguous() if batch.min() >= 0 else bw
    return MeanShiftResult(
        *torch.ops.m3net.mean_shift.default(points, batch, bw, int(min_bin_freq), bool(cluster_all), int(max_iter))
    )


@torch.library.register_fake("m3net::mean_shift")
def _mean_shift_fake(points, batch, bandwidth, min_bin_freq, cluster_all, max_iter):
    num_centers = torch.library.get_ctx().new_dynamic_size()
    return (
        points.new_empty((points.shape[0],), dtype=torch.long),
        points.new_empty((num_centers, points.shape[1])),
        points.new_empty((num_centers,), dtype=torch.long),
    )
