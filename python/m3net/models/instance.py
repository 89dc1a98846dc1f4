"""Panoptic parts of M3Net: the DS-Net-style instance head, its offset targets and L1 loss, and the
inference step that turns semantic predictions plus offsets into per-scan instance ids.

What the M3Net release does (youquanl/M3Net, ``pointcept/models/ins_head/instance_head.py``,
``pointcept/datasets/transform.py`` ``Offset_kitti`` / ``Offset_nusc``, ``pointcept/engines/test.py``
``meanshift_cluster``), and where m3net differs:

- Head: three 3x3x3 submanifold convolutions 64 -> 64 -> 64 -> 32 (BatchNorm + ReLU) on the
  backbone's voxel features, gathered to the points, concatenated with the points' xyz, then
  ``Linear(35, 32) + BatchNorm + ReLU`` and ``Linear(32, 3)``: a 3-D offset per point. Here the
  widths are arguments and every norm comes from one ``norm_layer`` factory, so decoupled
  (per-dataset) BatchNorm covers the head too, voxels and points alike.
- Target: the centre of the instance's axis-aligned box (mid of min and max) minus the point. The
  release also regresses SemanticKITTI thing points *without* an instance id towards the box of all
  such points of their class, and zeroes the target of nuScenes instances under 20 points while
  still training on them; here only points with an instance id (> 0) are thing points, each
  instance keyed by (sample, id).
- Loss: DS-Net's ``sum |pred - target|_1 / #thing points`` per sample, averaged over the samples
  that have thing points.
- Clustering: the release clusters the predicted thing points of a scan *class-agnostically* (one
  scikit-learn ``MeanShift(bandwidth, bin_seeding=True)`` on xyz + offset, ``cluster_all`` on) and
  keeps every cluster; its 50 / 20 "min points" are the panoptic evaluator's thresholds. Here
  :func:`panoptic_inference` runs :func:`m3net.ops.mean_shift` on the whole batch at once,
  class-agnostic by default or per predicted class, and may drop clusters smaller than
  ``min_points`` (their points keep their class but get instance 0); the default ``min_points=1``
  keeps every cluster, as the release does (dropping small clusters costs perfect predictions
  PQ_things: the evaluator's own threshold already ignores unmatched small segments).
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Any, Callable, Mapping, Sequence

import torch
from torch import Tensor, nn

from m3net.ops import mean_shift
from m3net.sparse import SparseBatchNorm, SparseReLU, SparseTensor, SubMConv3d

from .heads import AUX_HEADS

__all__ = [
    "ClusteringParams",
    "INSTANCE_OFFSET",
    "InstanceAuxHead",
    "InstanceHead",
    "OffsetTargets",
    "clustering_params",
    "default_clustering",
    "offset_l1_loss",
    "offset_targets",
    "panoptic_inference",
]

NormLayer = Callable[[int], nn.Module]


@dataclass(frozen=True)
class ClusteringParams:
    """Mean-shift bandwidth (metres, in xyz + offset space) and the smallest cluster kept."""

    bandwidth: float
    min_points: int


def default_clustering(dataset: str) -> ClusteringParams | None:
    """The dataset's default clustering (``DatasetInfo.panoptic_bandwidth / panoptic_min_points``),
    None where it has none (or no DatasetInfo)."""
    from m3net.data.datasets import dataset_info

    try:
        info = dataset_info(dataset)
    except KeyError:
        return None
    if info.panoptic_bandwidth is None or info.panoptic_min_points is None:
        return None
    return ClusteringParams(float(info.panoptic_bandwidth), int(info.panoptic_min_points))


def clustering_params(datasets: Sequence[str], sample_domain: Tensor,
                      table: Mapping[str, ClusteringParams] | None = None) -> tuple[Tensor, Tensor]:
    """Per-sample ``(bandwidth [B] float64, min_points [B] int64)`` for samples of datasets
    ``datasets[sample_domain[b]]``; ``table`` (default: each dataset's :func:`default_clustering`)."""
    if table is None:
        table = {d: p for d in datasets if (p := default_clustering(d)) is not None}
    missing = [d for d in datasets if d not in table]
    if missing:
        raise KeyError(f"no clustering parameters for {missing}; known: {sorted(table)}")
    bw = torch.tensor([table[d].bandwidth for d in datasets], dtype=torch.float64, device=sample_domain.device)
    mp = torch.tensor([table[d].min_points for d in datasets], dtype=torch.long, device=sample_domain.device)
    return bw.index_select(0, sample_domain), mp.index_select(0, sample_domain)


class InstanceHead(nn.Module):
    """Per-point offsets to the instance centre from the backbone's stride-1 voxel features.

    Args:
        in_channels: backbone output channels (64 in the release).
        conv_channels: output widths of the submanifold convolutions; default
            ``(in_channels, 64, 32)``, the release's (64 -> 64 -> 64 -> 32 for its 64 channels).
        hidden_channels: width of the point MLP after concatenating xyz (release: 32).
        norm_layer: ``norm_layer(C)`` -> a norm of the contract in :mod:`m3net.sparse.modules`
            (``SparseBatchNorm``, or a ``decoupled_norm_layer(...)`` factory for per-dataset statistics).
        kernel_size: kernel of the submanifold convolutions.
    """

    def __init__(self, in_channels: int = 64, conv_channels: Sequence[int] | None = None, hidden_channels: int = 32,
                 norm_layer: NormLayer = SparseBatchNorm, kernel_size: int = 3):
        super().__init__()
        if conv_channels is None:
            conv_channels = (in_channels, 64, 32)
        widths = [int(in_channels), *[int(c) for c in conv_channels]]
        if len(widths) < 2:
            raise ValueError("InstanceHead needs at least one convolution")
        layers: list[nn.Module] = []
        for cin, cout in zip(widths[:-1], widths[1:]):
            layers += [SubMConv3d(cin, cout, kernel_size), norm_layer(cout), SparseReLU(inplace=True)]
        self.convs = nn.Sequential(*layers)
        self.point_linear = nn.Linear(widths[-1] + 3, int(hidden_channels))
        self.point_norm = norm_layer(int(hidden_channels))
        self.offset = nn.Linear(int(hidden_channels), 3)
        self.in_channels = widths[0]

    def forward(self, voxels: SparseTensor, point2voxel: Tensor, coord: Tensor) -> Tensor:
        """``voxels`` stride-1 features, ``point2voxel`` [N] voxel row of each point, ``coord`` [N, 3]
        point xyz (the coordinates the offsets are relative to) -> offsets [N, 3]."""
        if voxels.stride != 1:
            raise ValueError(f"InstanceHead expects stride-1 voxel features, got stride {voxels.stride}")
        if coord.shape != (point2voxel.shape[0], 3):
            raise ValueError(f"InstanceHead: coord must be [N={point2voxel.shape[0]}, 3], got {tuple(coord.shape)}")
        x = self.convs(voxels)
        point_feats = x.feats.index_select(0, point2voxel)
        domain = voxels.voxel_domain.index_select(0, point2voxel)
        hidden = self.point_linear(torch.cat([point_feats, coord.to(point_feats.dtype)], dim=1))
        hidden = self.point_norm.normalize(hidden, domain)  # rows of points: the norm contract's row side
        return self.offset(torch.relu(hidden))


INSTANCE_OFFSET = "instance_offset"  # the key of the predicted offsets [N, 3] in SegmentationOutput.extras


class InstanceAuxHead(nn.Module):
    """The segmentor's auxiliary head ``AUX_HEADS["instance"]``: :class:`InstanceHead` on the
    backbone's stride-1 features, relative to the batch's point coordinates; its offsets land in
    ``out.extras[INSTANCE_OFFSET]``. It also carries the run's clustering settings (plain
    attributes, not in the ``state_dict``: they come from the config the model is built from, so
    ``m3net-eval RUN panoptic.clustering.bandwidth.nuscenes=2.0`` changes them).

    Args:
        head: the offset network.
        clustering: one :class:`ClusteringParams` per dataset, in domain order.
        per_class: cluster each predicted thing class separately (the release: False).
        cluster_all: mean-shift's ``cluster_all``.
    """

    def __init__(self, head: InstanceHead, clustering: Sequence[ClusteringParams], per_class: bool = False,
                 cluster_all: bool = True):
        super().__init__()
        self.head = head
        self.clustering = tuple(clustering)
        self.per_class = bool(per_class)
        self.cluster_all = bool(cluster_all)

    def forward(self, features: SparseTensor, batch: Any, out: Any) -> dict[str, Tensor]:
        return {INSTANCE_OFFSET: self.head(features, out.point2voxel, batch.coord)}

    def sample_params(self, sample_domain: Tensor) -> tuple[Tensor, Tensor]:
        """Per-sample ``(bandwidth [B] float64, min_points [B] int64)`` of samples of domains ``sample_domain``."""
        device = sample_domain.device
        bw = torch.tensor([p.bandwidth for p in self.clustering], dtype=torch.float64, device=device)
        mp = torch.tensor([p.min_points for p in self.clustering], dtype=torch.long, device=device)
        return bw.index_select(0, sample_domain), mp.index_select(0, sample_domain)


def _per_dataset_value(section: Mapping[str, Any], key: str, dataset: str) -> Any:
    value = section.get(key)
    return value.get(dataset) if isinstance(value, Mapping) else value


@AUX_HEADS.register("instance")
def build_instance_aux_head(ctx: Any) -> InstanceAuxHead | None:
    """``AUX_HEADS["instance"]``: built when the config's ``panoptic.enabled`` is true."""
    section = ctx.section("panoptic")
    if not section.get("enabled", False):
        return None
    if not ctx.dataset_names:
        raise ValueError("panoptic.enabled needs the run's dataset names (build_model(..., dataset_names=...))")
    clustering_cfg = section.get("clustering") or {}
    params = []
    for name in ctx.dataset_names:
        default = default_clustering(name)
        bandwidth = _per_dataset_value(clustering_cfg, "bandwidth", name)
        min_points = _per_dataset_value(clustering_cfg, "min_points", name)
        if bandwidth is None:
            bandwidth = default.bandwidth if default else None
        if min_points is None:
            min_points = default.min_points if default else None
        if bandwidth is None or min_points is None:
            raise ValueError(f"panoptic.clustering.bandwidth / min_points: no value for dataset {name!r} "
                             f"(set panoptic.clustering.bandwidth.{name} and panoptic.clustering.min_points.{name})")
        if not float(bandwidth) > 0 or int(min_points) < 1:
            raise ValueError(f"panoptic.clustering for {name!r}: bandwidth must be > 0 and min_points >= 1, "
                             f"got {bandwidth} and {min_points}")
        params.append(ClusteringParams(float(bandwidth), int(min_points)))
    head_cfg = section.get("head") or {}
    conv = head_cfg.get("conv_channels")
    head = InstanceHead(ctx.in_channels, None if conv is None else [int(c) for c in conv],
                        int(head_cfg.get("hidden_channels", 32)), norm_layer=ctx.norm_layer)
    return InstanceAuxHead(head, params, per_class=bool(clustering_cfg.get("per_class", False)),
                           cluster_all=bool(clustering_cfg.get("cluster_all", True)))


@dataclass
class OffsetTargets:
    """``offset [N, 3]`` (box centre - point, 0 off things) and ``valid [N]`` (thing points)."""

    offset: Tensor
    valid: Tensor


def offset_targets(coord: Tensor, instance: Tensor, batch: Tensor) -> OffsetTargets:
    """Offset of every point to the centre (mid of min / max per axis) of its instance's box.

    ``instance`` [N] int64: > 0 for points of a thing instance (ids unique within a sample, e.g.
    from the readers' ``compact_instances``), 0 otherwise; instances are keyed by (sample, id).
    """
    if coord.dim() != 2 or coord.shape[1] != 3 or instance.shape != (coord.shape[0],) or batch.shape != instance.shape:
        raise ValueError(f"offset_targets: need coord [N, 3], instance [N], batch [N]; got {tuple(coord.shape)}, "
                         f"{tuple(instance.shape)}, {tuple(batch.shape)}")
    valid = instance > 0
    offset = torch.zeros_like(coord)
    if not bool(valid.any()):
        return OffsetTargets(offset, valid)
    key = batch[valid].long() * (int(instance.max()) + 1) + instance[valid].long()
    _, group = torch.unique(key, return_inverse=True)
    pts = coord[valid]
    num = int(group.max()) + 1
    index = group.unsqueeze(1).expand_as(pts)
    lo = pts.new_full((num, 3), float("inf")).scatter_reduce(0, index, pts, "amin")
    hi = pts.new_full((num, 3), float("-inf")).scatter_reduce(0, index, pts, "amax")
    offset[valid] = ((lo + hi) / 2).index_select(0, group) - pts
    return OffsetTargets(offset, valid)


def offset_l1_loss(pred: Tensor, target: OffsetTargets, batch: Tensor, num_samples: int | None = None) -> Tensor:
    """DS-Net's offset loss: per sample, ``sum over thing points of |pred - target|_1 / #thing
    points``; averaged over the samples that have thing points (0, still in the graph, if none)."""
    if pred.shape != target.offset.shape:
        raise ValueError(f"offset_l1_loss: pred {tuple(pred.shape)} vs target {tuple(target.offset.shape)}")
    num = int(num_samples) if num_samples is not None else (int(batch.max()) + 1 if batch.numel() else 0)
    per_point = (pred.float() - target.offset.float()).abs().sum(dim=1) * target.valid
    total = torch.zeros(num, dtype=per_point.dtype, device=pred.device).index_add_(0, batch, per_point)
    count = torch.bincount(batch[target.valid], minlength=num).to(per_point.dtype)
    has = count > 0
    if not bool(has.any()):
        return pred.sum() * 0.0
    return (total[has] / count[has]).mean()


def panoptic_inference(coord: Tensor, offset: Tensor, semantic: Tensor, batch: Tensor, thing_classes: Tensor,
                       bandwidth: float | Sequence[float] | Tensor, min_points: int | Sequence[int] | Tensor = 1,
                       per_class: bool = False, cluster_all: bool = True, num_samples: int | None = None) -> Tensor:
    """Instance ids [N] int64 from semantic predictions and predicted offsets.

    Points predicted as a thing class are shifted by their offsets and clustered with mean-shift
    per sample (``per_class``: per sample and predicted class); clusters with fewer than the
    sample's ``min_points`` points are dropped. Ids are 1..M per scan (consecutive, in mean-shift's
    centre order); stuff points, dropped clusters and unassigned points get 0.

    Args:
        coord, offset: ``[N, 3]`` point xyz and predicted offsets.
        semantic: ``[N]`` int64 predicted class (any id space ``[0, K)``; -1 = no prediction).
        batch: ``[N]`` int64 sample of each point.
        thing_classes: ``[K]`` bool (classes that are things), or ``[B, K]`` per sample (mixed
            datasets in one unified space).
        bandwidth, min_points: one value or one per sample (see :func:`clustering_params`).
        per_class: cluster each predicted thing class separately (the release: False).
        cluster_all: mean-shift's rule for points farther than the bandwidth from every centre.
        num_samples: B (default: ``batch.max() + 1``).
    """
    n = coord.shape[0]
    if offset.shape != coord.shape or semantic.shape != (n,) or batch.shape != (n,):
        raise ValueError(f"panoptic_inference: need coord/offset [N, 3], semantic/batch [N]; got {tuple(coord.shape)}, "
                         f"{tuple(offset.shape)}, {tuple(semantic.shape)}, {tuple(batch.shape)}")
    num = int(num_samples) if num_samples is not None else (int(batch.max()) + 1 if n else 0)
    device = coord.device
    instance = torch.zeros(n, dtype=torch.long, device=device)
    if n == 0 or num == 0:
        return instance
    things = thing_classes.to(device=device, dtype=torch.bool)
    if things.dim() == 1:
        things = things.unsqueeze(0).expand(num, -1)
    if things.shape[0] != num:
        raise ValueError(f"panoptic_inference: thing_classes has {things.shape[0]} rows for {num} samples")
    num_classes = things.shape[1]
    sem = semantic.long()
    if sem.numel() and int(sem.max()) >= num_classes:
        raise ValueError(f"panoptic_inference: semantic id {int(sem.max())} >= {num_classes} classes")
    is_thing = (sem >= 0) & things[batch, sem.clamp(min=0)]
    rows = is_thing.nonzero().squeeze(1)
    if rows.numel() == 0:
        return instance
    bw = torch.as_tensor(bandwidth, dtype=torch.float64, device=device).reshape(-1).expand(num)
    min_pts = torch.as_tensor(min_points, dtype=torch.long, device=device).reshape(-1).expand(num)
    sample = batch[rows]
    # Mean-shift "samples" are (sample, class) groups when clustering per class.
    group = sample * num_classes + sem[rows] if per_class else sample
    group_bw = bw.repeat_interleave(num_classes) if per_class else bw
    shifted = coord[rows].double() + offset[rows].double()
    result = mean_shift(shifted, group, group_bw, cluster_all=cluster_all)
    labels = result.labels
    centre_sample = result.center_batch // num_classes if per_class else result.center_batch
    # Keep clusters with enough points; number the survivors 1..M per scan in centre order.
    size = torch.bincount(labels[labels >= 0], minlength=result.centers.shape[0])
    keep = size >= min_pts[centre_sample]
    kept = keep.long()
    rank = torch.cumsum(kept, 0)
    first = torch.zeros(num, dtype=torch.long, device=device).index_add_(0, centre_sample, kept)
    first = torch.cumsum(first, 0) - first  # kept centres of earlier samples
    ids = torch.where(keep, rank - first[centre_sample], 0)
    assigned = labels >= 0
    instance[rows[assigned]] = ids[labels[assigned]]
    return instance
