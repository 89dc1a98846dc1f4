"""Feature-space alignment modules (paper sec. 3.2): the point projection head and the domain-aware
cross-modality module (eqs. fea-forward1/2).

Design note -- what the paper leaves open, and what m3net does:

* **c, c_v, h, w.** F_v (image) and F_p (points) share c, so c is the frozen image encoder's
  ``out_channels`` (SAM: 256, as the M3Net release's ``Linear(backbone -> 256)``) and the
  :class:`ProjectionHead` maps backbone features to it. c_v = S·c with S = the number of datasets
  of the run (fixed when the model is built, so the module has static shapes whichever datasets a
  batch holds). h × w is the encoder's feature-map size (``input_hw / out_stride``; every camera is
  resized to the encoder's input, so all maps agree); ``feature_hw`` optionally average-pools the
  maps first, because F~_v costs Kt·S·c·h·w floats (36 cameras · 768 · 64² ≈ 450 MB for SAM).
* **Stacking when a batch holds only some datasets.** F~_v of a camera of dataset d has S slots of
  c channels; slot d holds the camera's own features. Two readings of "the sets of features from
  all datasets are concatenated" are plausible, so ``other_datasets`` chooses:
  ``mean`` (default) -- slot d' ≠ d holds the mean feature map of the batch's cameras of dataset d'
  (the paper's intent: "image features encompass ... scenes from other datasets"), zeros when the
  batch has no camera of d'; ``zeros`` -- other slots are zero, i.e. the concatenation only
  positions each dataset's features in its own channel group (a dataset-conditioned gate).
  The mean is deterministic (no random partner pick), so a batch always gives the same F~_v.
* **The softmax.** Eq. fea-forward1 applies G(·) to the auxiliary branch's c_v-vector; over all
  c_v channels is the literal reading (``softmax_over: channels``); ``datasets`` normalises each
  channel over the S dataset slots instead (attention across datasets), the other plausible one.
* **MLPs.** The two pooled branches are SE-style ``Linear(c_v, c_v/r) - ReLU - Linear(c_v/r, c_v)``
  with separate weights; the output MLP is per pixel (1x1 convolutions ``c_v -> hidden -> c``).
* **The output, and why L_v2p alone can collapse.** Eq. fea-forward2 read literally (``output:
  mlp``) is ``F_vf = MLP(sigmoid(F_m)·F~_v + F~_v)``. A freshly initialised MLP maps the stacked
  maps to nearly one vector (its bias and the shared mean dominate: the cells' mean cosine to their
  mean direction is ~0.95 on the synthetic oracle, against ~0.3 for F_v itself), and L_v2p trains
  both F_vf and F^_p, so without L_cma the cheapest way to lower it is to pull both onto one
  direction: the point features then learn nothing about the image. ``output: residual`` adds the
  camera's own features: ``F_vf = F~_v[own slot] + MLP(...)`` with the MLP's last layer zero at
  initialisation, so F_vf starts as F_v (class-informative, L_v2p = L_cma at step 0) and the
  module learns a correction on top of it. That slows the collapse but does not prevent it (the
  correction can still add one shared vector; benchmarks/RESULTS.md, "L_v2p collapse: residual
  output and stop-gradient"): only a target anchored to F_v (L_cma) keeps F^_p off the trivial
  minimiser. A stop-gradient on F_vf is no alternative: L_v2p is the module's only loss, so the
  module would stay at its initialisation (with ``mlp`` a near-constant target, with ``residual``
  exactly F_v, i.e. L_cma again).
"""
from __future__ import annotations

from typing import Any, Mapping, Optional, Sequence

import torch
import torch.nn.functional as F
from torch import Tensor, nn

__all__ = ["DomainAwareFusion", "ProjectionHead", "build_domain_aware", "build_projection_head", "stack_dataset_features"]

OTHER_DATASETS = ("mean", "zeros")
SOFTMAX_OVER = ("channels", "datasets")
# mlp: eq. fea-forward2 literally (F_vf = MLP(...)); residual: F_vf = own slot of F~_v + MLP(...), the
# MLP's last layer zero-initialised (see the design note).
OUTPUTS = ("mlp", "residual")


class ProjectionHead(nn.Module):
    """Point (voxel) features ``[M, C_in]`` -> ``[M, c]`` in the image features' space (F_p).

    ``hidden=None`` is the M3Net release's single Linear layer; otherwise Linear-ReLU-Linear.
    """

    def __init__(self, in_channels: int, out_channels: int, hidden: Optional[int] = None):
        super().__init__()
        self.in_channels, self.out_channels = int(in_channels), int(out_channels)
        if hidden:
            self.net = nn.Sequential(nn.Linear(in_channels, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, out_channels))
        else:
            self.net = nn.Linear(in_channels, out_channels)

    def forward(self, feats: Tensor) -> Tensor:
        return self.net(feats)


def stack_dataset_features(features: Tensor, camera_domain: Tensor, num_datasets: int, other_datasets: str = "mean") -> Tensor:
    """F~_v: ``[Kt, c, h, w]`` per-camera maps -> ``[Kt, S·c, h, w]`` (slot ``d`` = dataset ``d``).

    Each camera's own dataset slot holds its features; the other slots hold the batch mean of that
    dataset's cameras (``mean``) or zeros (``zeros``), see the module's design note. The per-dataset
    sums are a matrix product (deterministic, no atomics).
    """
    if other_datasets not in OTHER_DATASETS:
        raise ValueError(f"other_datasets must be one of {OTHER_DATASETS}, got {other_datasets!r}")
    if features.dim() != 4 or camera_domain.shape != (features.shape[0],):
        raise ValueError(f"need features [Kt, c, h, w] and camera_domain [Kt], got {tuple(features.shape)} and "
                         f"{tuple(camera_domain.shape)}")
    if camera_domain.numel() and (int(camera_domain.min()) < 0 or int(camera_domain.max()) >= num_datasets):
        raise ValueError(f"camera_domain must lie in [0, {num_datasets}), got [{int(camera_domain.min())}, "
                         f"{int(camera_domain.max())}]")
    kt, c, h, w = features.shape
    one_hot = F.one_hot(camera_domain, num_datasets).to(features.dtype)  # [Kt, S]
    if other_datasets == "mean":
        counts = one_hot.sum(0).clamp(min=1.0)
        means = (one_hot.t() @ features.reshape(kt, -1)) / counts[:, None]  # [S, c·h·w]
        slots = means.unsqueeze(0).expand(kt, -1, -1)  # [Kt, S, c·h·w]
    else:
        slots = features.new_zeros((kt, num_datasets, c * h * w))
    own = one_hot.unsqueeze(-1)  # replace the own slot by the camera's features
    stacked = slots * (1.0 - own) + own * features.reshape(kt, 1, -1)
    return stacked.reshape(kt, num_datasets * c, h, w)


def _squeeze_excite(channels: int, reduction: int) -> nn.Sequential:
    hidden = max(1, channels // max(1, int(reduction)))
    return nn.Sequential(nn.Linear(channels, hidden), nn.ReLU(inplace=True), nn.Linear(hidden, channels))


class DomainAwareFusion(nn.Module):
    """Domain-aware cross-modality module (eqs. fea-forward1/2): F_v, datasets -> F_vf ``[Kt, c, h, w]``.

    ``F_m = MLP_a(GAP(F~_v)) · softmax(MLP_b(GAP(F~_v)))``; ``F_vf = MLP(sigmoid(F_m)·F~_v + F~_v)``
    (``output="mlp"``, the paper's eq.) or ``F_v + MLP(...)`` with the MLP's last layer zero at
    initialisation (``output="residual"``, so F_vf starts as the camera's own features F_v).

    Args:
        channels: c (the image encoder's ``out_channels``; also the projection head's output).
        num_datasets: S, the datasets of the run.
        other_datasets: ``mean | zeros`` (how F~_v's other-dataset slots are filled).
        softmax_over: ``channels | datasets``.
        output: ``mlp | residual`` (see the module's design note).
        reduction: r of the pooled branches (c_v -> c_v / r -> c_v).
        hidden: width of the output MLP (default c).
        feature_hw: average-pool the maps to ``(h, w)`` first (None: keep the encoder's size).
    """

    def __init__(self, channels: int, num_datasets: int, other_datasets: str = "mean", softmax_over: str = "channels",
                 reduction: int = 4, hidden: Optional[int] = None, feature_hw: Optional[Sequence[int]] = None,
                 output: str = "mlp"):
        super().__init__()
        if other_datasets not in OTHER_DATASETS:
            raise ValueError(f"other_datasets must be one of {OTHER_DATASETS}, got {other_datasets!r}")
        if softmax_over not in SOFTMAX_OVER:
            raise ValueError(f"softmax_over must be one of {SOFTMAX_OVER}, got {softmax_over!r}")
        if output not in OUTPUTS:
            raise ValueError(f"output must be one of {OUTPUTS}, got {output!r}")
        if channels <= 0 or num_datasets <= 0:
            raise ValueError(f"channels and num_datasets must be positive, got {channels}, {num_datasets}")
        self.channels, self.num_datasets = int(channels), int(num_datasets)
        self.other_datasets, self.softmax_over, self.output = other_datasets, softmax_over, output
        self.feature_hw = None if feature_hw is None else (int(feature_hw[0]), int(feature_hw[1]))
        stacked = self.channels * self.num_datasets  # c_v
        hidden = int(hidden or self.channels)
        self.gate = _squeeze_excite(stacked, reduction)  # GAP -> MLP
        self.attention = _squeeze_excite(stacked, reduction)  # GAP -> MLP -> softmax
        self.out = nn.Sequential(nn.Conv2d(stacked, hidden, 1), nn.ReLU(inplace=True), nn.Conv2d(hidden, self.channels, 1))
        if output == "residual":  # the correction starts at zero: F_vf = F_v at initialisation
            nn.init.zeros_(self.out[-1].weight)
            nn.init.zeros_(self.out[-1].bias)

    def modulation(self, stacked: Tensor) -> Tensor:
        """F_m ``[Kt, c_v]`` of eq. fea-forward1 from F~_v ``[Kt, c_v, h, w]``."""
        pooled = stacked.mean(dim=(2, 3))
        logits = self.attention(pooled)
        if self.softmax_over == "channels":
            weights = logits.softmax(dim=1)
        else:
            weights = logits.view(-1, self.num_datasets, self.channels).softmax(dim=1).reshape_as(logits)
        return self.gate(pooled) * weights

    def forward(self, features: Tensor, camera_domain: Tensor) -> Tensor:
        if features.shape[1] != self.channels:
            raise ValueError(f"DomainAwareFusion was built for c={self.channels} image channels, got {features.shape[1]}")
        features = features.float() if features.dtype in (torch.float16, torch.bfloat16) else features  # fp16 cache
        if self.feature_hw is not None and tuple(features.shape[2:]) != self.feature_hw:
            features = F.adaptive_avg_pool2d(features, self.feature_hw)
        stacked = stack_dataset_features(features, camera_domain, self.num_datasets, self.other_datasets)
        gate = torch.sigmoid(self.modulation(stacked))
        # sigmoid(F_m) starts near 0.5 everywhere (the softmax over c_v channels makes F_m tiny):
        # its spread over the batch's cameras and channels says whether the module learnt to gate.
        self.last_gate_stats = {"domain_gate_mean": gate.detach().mean(), "domain_gate_std": gate.detach().std(unbiased=False)}
        gate = gate[:, :, None, None]
        fused = self.out(gate * stacked + stacked)
        return features + fused if self.output == "residual" else fused


def build_projection_head(cfg: Mapping[str, Any], in_channels: int, image_channels: int) -> ProjectionHead:
    """From ``feature_alignment.projection`` ({channels, hidden}); channels null = image channels."""
    channels = cfg.get("channels") or image_channels
    return ProjectionHead(int(in_channels), int(channels), cfg.get("hidden"))


def build_domain_aware(cfg: Mapping[str, Any], channels: int, num_datasets: int) -> DomainAwareFusion:
    """From ``feature_alignment.domain_aware``."""
    return DomainAwareFusion(
        channels=int(channels),
        num_datasets=int(num_datasets),
        other_datasets=str(cfg.get("other_datasets", "mean")),
        softmax_over=str(cfg.get("softmax_over", "channels")),
        reduction=int(cfg.get("reduction", 4)),
        hidden=cfg.get("hidden"),
        feature_hw=cfg.get("feature_hw"),
        output=str(cfg.get("output", "mlp")),
    )
