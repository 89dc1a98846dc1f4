"""Point Transformer V2 (Wu et al., NeurIPS 2022) on m3net's own neighbour and pooling ops.

The layer structure follows Pointcept's ``PT-v2m2`` (point_transformer_v2m2_base.py), so a state
dict maps one to one; kNN, neighbour gathers and grid pooling are m3net ops (``knn_query``,
``gather_neighbors``, ``grid_pool`` = ``voxelize`` + segment reductions) instead of ``pointops``.

    patch embed   Linear(in -> C0) + norm + ReLU, then a BlockSequence (k = 8)
    enc[i]        GridPool(grid_sizes[i]): Linear + norm + ReLU, max over each grid cell,
                  cell position = mean of its points; then a BlockSequence (k = 16)
    dec[i]        UnpoolWithSkip: Linear + norm + ReLU of the coarse features mapped back through
                  the pooling clusters, plus Linear + norm + ReLU of the encoder skip; BlockSequence
    Block         fc1-norm-ReLU -> grouped vector attention -> norm-ReLU -> fc3-norm, + identity
                  (stochastic depth per point) -> ReLU
    GVA           q, k = ReLU(norm(Linear(x))), v = Linear(x); relation r = k_j - q_i;
                  PE multiplier: r *= MLP_mul(p_j - p_i); PE bias: r += MLP_bias(p_j - p_i) and
                  v_j += MLP_bias(p_j - p_i); group weights w = Linear(ReLU(norm(Linear(r))))
                  [N, k, G], softmax over the neighbours; out_i = sum_j w_ijg * v_j (per group).

Each BlockSequence runs one kNN for all of its blocks. All per-neighbour work is batched over an
``[N, k, C]`` tensor (no Python loop over neighbours).

Differences from Pointcept, on purpose:
- every norm is the ``norm_layer`` factory (decoupled per-dataset BatchNorm, mixed-dataset batches);
  each point is normalised with its own dataset's statistics, also inside the ``[N, k, C]`` MLPs;
- padded neighbours (a sample with fewer than k points) are masked *before* the softmax, so the
  attention weights of every point sum to 1 (Pointcept zeroes them after the softmax);
- the points are the voxels of the stride-1 SparseTensor at their metric centres
  ``(coords + 0.5) * voxel_size`` (Pointcept: one grid-sampled raw point per voxel).

The input SparseTensor must carry ``voxel_size`` ([B, 3] metres, as the Segmentor builds it), since
grid sizes and position encodings are metric.

Configurations (``PTV2_PRESETS``; ``python -m m3net.models.ptv2`` prints both):

    stage        level (grid)        m3net_paper  C / groups / k / blocks    pointcept_base
    patch_embed  input voxels        32 / 4 / 8 / 1                           48 / 6 / 8 / 1
    enc0         cells of 0.15 m     64 / 8 / 16 / 2                          96 / 12 / 16 / 2
    enc1         0.375 m             128 / 16 / 16 / 2                        192 / 24 / 16 / 2
    enc2         0.9375 m            256 / 32 / 16 / 6                        384 / 48 / 16 / 6
    enc3         2.34375 m           512 / 64 / 16 / 2                        512 / 64 / 16 / 2
    dec3 .. dec0 back to the input   256/32, 128/16, 64/8, 64/8 (k 16, 1)     384/48, 192/24, 96/12, 48/6
    parameters (backbone, shared BN, 4 input channels)   8,034,176            11,320,280

How these were established: ``pointcept_base`` is the backbone block of Pointcept's config text
configs/semantic_kitti/semseg-pt-v2m2-0-base.py (identical in configs/nuscenes/): widths, groups,
depths, neighbours, grid sizes (0.15 x2.5 ...), pe_multiplier False, drop_path 0.3. The layer list
is Pointcept's point_transformer_v2m2_base.py. ``m3net_paper`` takes the M3Net paper's widths
(appendix: encoder {32, 64, 128, 256, 512} = patch embed + four stages, decoder {64, 64, 128, 256}
in Pointcept's dec_channels order, output first) and the PE multiplier its text describes; the
paper gives nothing else, so depths, neighbours and grid sizes are Pointcept's and the groups keep
Pointcept's 8 channels per group (our reading, not stated by the paper). The parameter counts are
this module's, checked in tests/test_ptv2.py against a closed-form count written independently
from Pointcept's layer list; Pointcept itself could not be run here (it needs pointops and CUDA).
With decoupled BatchNorm each norm has one affine per dataset (8,141,648 for three datasets).
"""
from __future__ import annotations

from typing import Callable, NamedTuple, Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from m3net.ops import gather_neighbors, grid_pool, knn_query, pool_to_voxels, relative_positions, unpool_to_points

from ..sparse import SparseBatchNorm, SparseTensor
from .build import BACKBONES
from .decoupled_norm import recompute_in_backward
from .minkunet import count_parameters

__all__ = ["PTV2_PRESETS", "GroupedVectorAttention", "PointTransformerV2", "count_parameters", "layer_shapes"]

NormLayer = Callable[[int], nn.Module]

PTV2_PRESETS: dict[str, dict] = {
    # Pointcept's configs/{semantic_kitti,nuscenes}/semseg-pt-v2m2-0-base.py backbone (outdoor grid sizes).
    "pointcept_base": dict(
        patch_embed_channels=48, patch_embed_groups=6, patch_embed_neighbours=8, patch_embed_depth=1,
        enc_channels=(96, 192, 384, 512), enc_groups=(12, 24, 48, 64), enc_depths=(2, 2, 6, 2),
        enc_neighbours=(16, 16, 16, 16),
        dec_channels=(48, 96, 192, 384), dec_groups=(6, 12, 24, 48), dec_depths=(1, 1, 1, 1),
        dec_neighbours=(16, 16, 16, 16),
        grid_sizes=(0.15, 0.375, 0.9375, 2.34375), pe_multiplier=False, pe_bias=True, drop_path=0.3,
    ),
    # The M3Net paper's PTv2+: encoder {32, 64, 128, 256, 512} (patch embed + 4 stages), decoder
    # {64, 64, 128, 256} (Pointcept order: dec_channels[0] is the output), with the PE multiplier.
    # Depths, neighbours, grid sizes and 8 channels per group as in Pointcept's base config.
    "m3net_paper": dict(
        patch_embed_channels=32, patch_embed_groups=4, patch_embed_neighbours=8, patch_embed_depth=1,
        enc_channels=(64, 128, 256, 512), enc_groups=(8, 16, 32, 64), enc_depths=(2, 2, 6, 2),
        enc_neighbours=(16, 16, 16, 16),
        dec_channels=(64, 64, 128, 256), dec_groups=(8, 8, 16, 32), dec_depths=(1, 1, 1, 1),
        dec_neighbours=(16, 16, 16, 16),
        grid_sizes=(0.15, 0.375, 0.9375, 2.34375), pe_multiplier=True, pe_bias=True, drop_path=0.3,
    ),
}


# ---- points and norms -------------------------------------------------------------------------


class Points(NamedTuple):
    """One level of the point hierarchy: ``positions`` [N, 3] metres, ``feats`` [N, C], ``batch``
    [N] sample index, ``domain`` [N] dataset index (selects the decoupled-norm statistics)."""

    positions: Tensor
    feats: Tensor
    batch: Tensor
    domain: Tensor

    def with_feats(self, feats: Tensor) -> "Points":
        return self._replace(feats=feats)


class PointNorm(nn.Module):
    """``norm_layer(C)`` over ``[N, C]`` or ``[N, k, C]`` features; row n uses ``domain[n]``
    (the norm contract's ``normalize``, :mod:`m3net.sparse.modules`)."""

    def __init__(self, channels: int, norm_layer: NormLayer) -> None:
        super().__init__()
        self.norm = norm_layer(channels)

    def forward(self, feats: Tensor, domain: Tensor) -> Tensor:
        if feats.dim() == 3:
            n, k, c = feats.shape
            rows = self.norm.normalize(feats.reshape(n * k, c), domain.view(n, 1).expand(n, k).reshape(n * k))
            return rows.view(n, k, c)
        return self.norm.normalize(feats, domain)


class LinearNormReLU(nn.Module):
    def __init__(self, in_channels: int, out_channels: int, norm_layer: NormLayer, bias: bool) -> None:
        super().__init__()
        self.linear = nn.Linear(in_channels, out_channels, bias=bias)
        self.norm = PointNorm(out_channels, norm_layer)

    def forward(self, feats: Tensor, domain: Tensor) -> Tensor:
        return F.relu(self.norm(self.linear(feats), domain))


class PositionMLP(nn.Module):
    """Linear(3 -> C) + norm + ReLU + Linear(C -> C) over relative positions ``[N, k, 3]``."""

    def __init__(self, channels: int, norm_layer: NormLayer) -> None:
        super().__init__()
        self.hidden = LinearNormReLU(3, channels, norm_layer, bias=True)
        self.out = nn.Linear(channels, channels)

    def forward(self, rel_pos: Tensor, domain: Tensor) -> Tensor:
        return self.out(self.hidden(rel_pos, domain))


class DropPath(nn.Module):
    """Stochastic depth per point (timm's DropPath applied to ``[N, C]`` rows, as in Pointcept)."""

    def __init__(self, p: float) -> None:
        super().__init__()
        self.p = float(p)

    def forward(self, x: Tensor) -> Tensor:
        if not self.training or self.p == 0.0:
            return x
        keep = 1.0 - self.p
        mask = x.new_empty((x.shape[0], 1)).bernoulli_(keep)
        return x * mask / keep

    def extra_repr(self) -> str:
        return f"p={self.p}"


# ---- attention ----------------------------------------------------------------------------------


class Neighbourhood(NamedTuple):
    """The kNN of one BlockSequence, shared by its blocks."""

    index: Tensor  # [N, k] int64, -1 = padding
    valid: Tensor  # [N, k] bool
    rel_pos: Tensor  # [N, k, 3] p_j - p_i (zeros for padding)


class GroupedVectorAttention(nn.Module):
    """Grouped vector attention with the position-encoding multiplier (PTv2 Sec. 3.2-3.3).

    Args:
        channels: C (divisible by ``groups``).
        groups: G; the C value channels are split into G groups sharing one weight.
        norm_layer: ``norm_layer(C)`` factory.
        qkv_bias: biases of the q / k / v projections.
        pe_multiplier: multiply the relation by an MLP of the relative position.
        pe_bias: add an MLP of the relative position to the relation and the values.
        attn_drop: dropout on the attention weights.
    """

    def __init__(self, channels: int, groups: int, norm_layer: NormLayer, qkv_bias: bool = True,
                 pe_multiplier: bool = True, pe_bias: bool = True, attn_drop: float = 0.0) -> None:
        super().__init__()
        if channels % groups:
            raise ValueError(f"GroupedVectorAttention: {channels} channels do not split into {groups} groups")
        self.channels, self.groups = channels, groups
        self.query = LinearNormReLU(channels, channels, norm_layer, bias=qkv_bias)
        self.key = LinearNormReLU(channels, channels, norm_layer, bias=qkv_bias)
        self.value = nn.Linear(channels, channels, bias=qkv_bias)
        self.pe_multiplier = PositionMLP(channels, norm_layer) if pe_multiplier else None
        self.pe_bias = PositionMLP(channels, norm_layer) if pe_bias else None
        self.weight_hidden = LinearNormReLU(channels, groups, norm_layer, bias=True)
        self.weight_out = nn.Linear(groups, groups)
        self.attn_drop = nn.Dropout(attn_drop)

    def forward(self, feats: Tensor, nbrs: Neighbourhood, domain: Tensor) -> Tensor:
        n, c = feats.shape
        query = self.query(feats, domain)
        # One gather for keys and values: [N, k, 2C].
        kv = gather_neighbors(torch.cat([self.key(feats, domain), self.value(feats)], dim=1), nbrs.index)
        key, value = kv.split(c, dim=-1)  # split, not slices: its backward is one cat, not two zero-fills
        relation = key - query.unsqueeze(1)
        rel_pos = nbrs.rel_pos.to(relation.dtype)
        if self.pe_multiplier is not None:
            relation = relation * self.pe_multiplier(rel_pos, domain)
        if self.pe_bias is not None:
            bias = self.pe_bias(rel_pos, domain)
            relation = relation + bias
            value = value + bias
        weight = self.weight_out(self.weight_hidden(relation, domain))  # [N, k, G]
        weight = weight.masked_fill(~nbrs.valid.unsqueeze(-1), float("-inf")).softmax(dim=1)
        weight = self.attn_drop(weight)
        value = value.reshape(n, value.shape[1], self.groups, c // self.groups)
        return torch.einsum("nkgi,nkg->ngi", value, weight.to(value.dtype)).reshape(n, c)


class Block(nn.Module):
    """``checkpoint``: keep only the block's input for backward and recompute its ``[N, k, C]``
    attention intermediates then (activation checkpointing): most of PTv2's training memory, for
    about one more forward of compute."""

    def __init__(self, channels: int, groups: int, norm_layer: NormLayer, drop_path: float = 0.0,
                 checkpoint: bool = False, **attn_kwargs) -> None:
        super().__init__()
        self.checkpoint = bool(checkpoint)
        self.fc1 = nn.Linear(channels, channels, bias=False)
        self.norm1 = PointNorm(channels, norm_layer)
        self.attn = GroupedVectorAttention(channels, groups, norm_layer, **attn_kwargs)
        self.norm2 = PointNorm(channels, norm_layer)
        self.fc3 = nn.Linear(channels, channels, bias=False)
        self.norm3 = PointNorm(channels, norm_layer)
        self.drop_path = DropPath(drop_path)

    def residual(self, x: Tensor, nbrs: Neighbourhood, domain: Tensor) -> Tensor:
        out = F.relu(self.norm1(self.fc1(x), domain))
        out = F.relu(self.norm2(self.attn(out, nbrs, domain), domain))
        return self.norm3(self.fc3(out), domain)

    def forward(self, points: Points, nbrs: Neighbourhood) -> Points:
        x, domain = points.feats, points.domain
        out = recompute_in_backward(self, self.residual, x, nbrs, domain, enabled=self.checkpoint)
        return points.with_feats(F.relu(x + self.drop_path(out)))


class BlockSequence(nn.Module):
    """``depth`` blocks sharing one kNN of ``neighbours`` points."""

    def __init__(self, depth: int, channels: int, groups: int, neighbours: int, norm_layer: NormLayer,
                 drop_path: Sequence[float] = (), checkpoint: bool = False, **attn_kwargs) -> None:
        super().__init__()
        rates = list(drop_path) or [0.0] * depth
        if len(rates) != depth:
            raise ValueError(f"BlockSequence: {len(rates)} drop-path rates for {depth} blocks")
        self.neighbours = int(neighbours)
        self.blocks = nn.ModuleList(
            Block(channels, groups, norm_layer, drop_path=rate, checkpoint=checkpoint, **attn_kwargs) for rate in rates
        )

    def forward(self, points: Points) -> Points:
        index = knn_query(points.positions, points.batch, self.neighbours).index
        nbrs = Neighbourhood(index, index >= 0, relative_positions(points.positions, index))
        for block in self.blocks:
            points = block(points, nbrs)
        return points


# ---- pooling ------------------------------------------------------------------------------------


class GridPool(nn.Module):
    """Partition-based (grid) pooling: Linear + norm + ReLU, then max over each cube of ``grid_size`` m."""

    def __init__(self, in_channels: int, out_channels: int, grid_size: float, norm_layer: NormLayer) -> None:
        super().__init__()
        self.grid_size = float(grid_size)
        self.proj = LinearNormReLU(in_channels, out_channels, norm_layer, bias=False)

    def forward(self, points: Points, sample_domain: Tensor) -> tuple[Points, Tensor]:
        feats = self.proj(points.feats, points.domain)
        cells = grid_pool(points.positions, points.batch, self.grid_size)
        pooled = pool_to_voxels(feats, cells.cluster, cells.num_cells, "max")
        return Points(cells.positions, pooled, cells.batch, sample_domain[cells.batch]), cells.cluster

    def extra_repr(self) -> str:
        return f"grid_size={self.grid_size}"


class UnpoolWithSkip(nn.Module):
    """Map unpooling: coarse features back through the pooling clusters, plus the projected skip."""

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int, norm_layer: NormLayer) -> None:
        super().__init__()
        self.proj = LinearNormReLU(in_channels, out_channels, norm_layer, bias=True)
        self.proj_skip = LinearNormReLU(skip_channels, out_channels, norm_layer, bias=True)

    def forward(self, coarse: Points, skip: Points, cluster: Tensor) -> Points:
        up = unpool_to_points(self.proj(coarse.feats, coarse.domain), cluster)
        return skip.with_feats(up + self.proj_skip(skip.feats, skip.domain))


# ---- the backbone -------------------------------------------------------------------------------


def _rates(drop_path: float, depths: Sequence[int]) -> list[list[float]]:
    """Stochastic-depth rates rising linearly over all blocks of ``depths``, split per stage."""
    total = sum(depths)
    flat = torch.linspace(0, drop_path, total).tolist() if total else []
    out, start = [], 0
    for d in depths:
        out.append(flat[start:start + d])
        start += d
    return out


@BACKBONES.register("ptv2")
class PointTransformerV2(nn.Module):
    """PTv2 backbone: ``forward(SparseTensor at stride 1) -> SparseTensor`` of ``out_channels =
    dec_channels[0]`` features at the input voxels. Argument names follow Pointcept's PT-v2m2.

    Args:
        in_channels: voxel input features (4: xyz + intensity).
        patch_embed_*: width / groups / kNN size / depth of the stride-1 stage.
        enc_*: per encoder stage (after each grid pooling); ``dec_*``: per decoder stage, listed
            from the output level up (``dec_channels[0]`` is the output width).
        grid_sizes: grid-pooling cube edge of each encoder stage, metres.
        pe_multiplier, pe_bias, qkv_bias, attn_drop: grouped-vector-attention options.
        drop_path: largest stochastic-depth rate (linear over the encoder blocks, and over the
            decoder blocks).
        checkpoint: activation checkpointing of every block (training memory for compute).
        norm_layer: ``norm_layer(C)`` -> a norm of the contract in :mod:`m3net.sparse.modules`
            (its ``normalize(feats, domain)`` on point rows; decoupled BatchNorm in m3net runs).
    """

    def __init__(
        self,
        in_channels: int = 4,
        patch_embed_channels: int = 32,
        patch_embed_groups: int = 4,
        patch_embed_neighbours: int = 8,
        patch_embed_depth: int = 1,
        enc_channels: Sequence[int] = PTV2_PRESETS["m3net_paper"]["enc_channels"],
        enc_groups: Sequence[int] = PTV2_PRESETS["m3net_paper"]["enc_groups"],
        enc_depths: Sequence[int] = PTV2_PRESETS["m3net_paper"]["enc_depths"],
        enc_neighbours: Sequence[int] = PTV2_PRESETS["m3net_paper"]["enc_neighbours"],
        dec_channels: Sequence[int] = PTV2_PRESETS["m3net_paper"]["dec_channels"],
        dec_groups: Sequence[int] = PTV2_PRESETS["m3net_paper"]["dec_groups"],
        dec_depths: Sequence[int] = PTV2_PRESETS["m3net_paper"]["dec_depths"],
        dec_neighbours: Sequence[int] = PTV2_PRESETS["m3net_paper"]["dec_neighbours"],
        grid_sizes: Sequence[float] = PTV2_PRESETS["m3net_paper"]["grid_sizes"],
        pe_multiplier: bool = True,
        pe_bias: bool = True,
        qkv_bias: bool = True,
        attn_drop: float = 0.0,
        drop_path: float = 0.3,
        checkpoint: bool = False,
        norm_layer: NormLayer = SparseBatchNorm,
    ) -> None:
        super().__init__()
        stages = len(enc_channels)
        per_stage = dict(enc_groups=enc_groups, enc_depths=enc_depths, enc_neighbours=enc_neighbours,
                         dec_channels=dec_channels, dec_groups=dec_groups, dec_depths=dec_depths,
                         dec_neighbours=dec_neighbours, grid_sizes=grid_sizes)
        for name, values in per_stage.items():
            if len(values) != stages:
                raise ValueError(f"PointTransformerV2: {name} has {len(values)} entries, enc_channels has {stages}")
        if stages == 0:
            raise ValueError("PointTransformerV2 needs at least one encoder stage")
        if any(not g > 0 for g in grid_sizes):
            raise ValueError(f"PointTransformerV2: grid sizes must be positive, got {list(grid_sizes)}")
        attn = dict(qkv_bias=qkv_bias, pe_multiplier=pe_multiplier, pe_bias=pe_bias, attn_drop=attn_drop,
                    checkpoint=checkpoint)
        self.in_channels = int(in_channels)

        self.patch_proj = LinearNormReLU(in_channels, patch_embed_channels, norm_layer, bias=False)
        self.patch_blocks = BlockSequence(patch_embed_depth, patch_embed_channels, patch_embed_groups,
                                          patch_embed_neighbours, norm_layer, **attn)
        widths = [patch_embed_channels, *enc_channels]
        up_widths = [*dec_channels, widths[-1]]
        enc_rates, dec_rates = _rates(drop_path, enc_depths), _rates(drop_path, dec_depths)
        self.down, self.enc, self.up, self.dec = nn.ModuleList(), nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
        for i in range(stages):
            self.down.append(GridPool(widths[i], widths[i + 1], grid_sizes[i], norm_layer))
            self.enc.append(BlockSequence(enc_depths[i], widths[i + 1], enc_groups[i], enc_neighbours[i], norm_layer,
                                          drop_path=enc_rates[i], **attn))
            # Decoder i lifts level i+1 back to level i (applied deepest first).
            self.up.append(UnpoolWithSkip(up_widths[i + 1], widths[i], dec_channels[i], norm_layer))
            self.dec.append(BlockSequence(dec_depths[i], dec_channels[i], dec_groups[i], dec_neighbours[i], norm_layer,
                                          drop_path=dec_rates[i], **attn))
        self.out_channels = int(dec_channels[0])

    def forward(self, x: SparseTensor) -> SparseTensor:
        points, sample_domain = self.input_points(x)
        points = self.patch_blocks(points.with_feats(self.patch_proj(points.feats, points.domain)))
        levels, clusters = [points], []
        for down, enc in zip(self.down, self.enc):
            points, cluster = down(points, sample_domain)
            points = enc(points)
            levels.append(points)
            clusters.append(cluster)
        for i in reversed(range(len(self.up))):
            points = self.dec[i](self.up[i](points, levels[i], clusters[i]))
        return x.replace_feats(points.feats)

    @staticmethod
    def input_points(x: SparseTensor) -> tuple[Points, Tensor]:
        """The voxels of ``x`` as points at their metric centres, and the per-sample dataset ids."""
        if x.stride != 1:
            raise ValueError(f"PointTransformerV2 expects a stride-1 input tensor, got stride {x.stride}")
        voxel_size = getattr(x, "voxel_size", None)
        if voxel_size is None:
            raise ValueError("PointTransformerV2 needs metric voxel positions: build the SparseTensor with "
                             "voxel_size=[B, 3] (metres per voxel of each sample), as the Segmentor does")
        batch = x.coords[:, 0].long()
        vs = torch.as_tensor(voxel_size, dtype=torch.float64, device=x.device).reshape(-1, 3)
        if vs.shape[0] == 1:
            vs = vs.expand(int(batch.max()) + 1 if batch.numel() else 1, 3)
        positions = ((x.coords[:, 1:].double() + 0.5) * vs[batch]).float()
        num_samples = vs.shape[0]
        sample_domain = (x.sample_domain.to(x.device).long() if x.sample_domain is not None
                         else torch.zeros(num_samples, dtype=torch.long, device=x.device))
        return Points(positions, x.feats, batch, x.voxel_domain), sample_domain

    @classmethod
    def from_preset(cls, name: str, **kwargs) -> "PointTransformerV2":
        """``PointTransformerV2.from_preset("m3net_paper" | "pointcept_base", in_channels=4, ...)``."""
        if name not in PTV2_PRESETS:
            raise ValueError(f"unknown PTv2 preset {name!r}; choose from {sorted(PTV2_PRESETS)}")
        return cls(**{**PTV2_PRESETS[name], **kwargs})


def layer_shapes(model: PointTransformerV2) -> list[tuple[str, int, int, int]]:
    """(stage, channels, groups, neighbours) of every BlockSequence, input level first."""
    rows = [("patch_embed", model.patch_proj.linear.out_features, model.patch_blocks.blocks[0].attn.groups,
             model.patch_blocks.neighbours)] if len(model.patch_blocks.blocks) else []
    for prefix, seqs in (("enc", model.enc), ("dec", model.dec)):
        for i, seq in enumerate(seqs):
            if len(seq.blocks):
                attn = seq.blocks[0].attn
                rows.append((f"{prefix}{i}", attn.channels, attn.groups, seq.neighbours))
    return rows


if __name__ == "__main__":  # python -m m3net.models.ptv2: parameter counts and stage shapes of the presets
    for preset in PTV2_PRESETS:
        model = PointTransformerV2.from_preset(preset)
        print(f"PTv2[{preset}]: {count_parameters(model):,} parameters (shared BatchNorm)")
        for stage, channels, groups, k in layer_shapes(model):
            print(f"  {stage:<12} C={channels:<4} groups={groups:<3} k={k}")
