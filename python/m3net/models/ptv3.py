"""Point Transformer V3 (Wu et al., CVPR 2024) on m3net's own serialization, sparse-conv and
segment ops.

The layer structure follows Pointcept's ``PT-v3m1`` (point_transformer_v3m1_base.py):

    stem        SubMConv3d(in -> C0, k=stem_kernel) + norm + GELU                   stride 1
    enc[s]      s > 0: SerializedPooling (Linear, max over the 2x2x2 cells, norm + GELU);
                then enc_depths[s] Blocks                                           stride 2^s
    dec[i]      SerializedUnpooling: Linear + norm + GELU of the coarse features mapped back to
                the finer voxels, plus Linear + norm + GELU of the encoder skip; dec_depths[i] Blocks
    Block       x += CPE(x)            CPE = SubMConv3d(C, C, 3, bias) -> Linear -> norm
                x += DropPath(Attn(norm1(x)))
                x += DropPath(MLP(norm2(x)))   MLP = Linear(C, r C) -> GELU -> Linear(r C, C)
    Attn        qkv = Linear(x); the voxels of a level are serialized along a space-filling curve
                (``orders``), cut into patches of ``patch_size`` voxels (padded per sample, see
                :func:`~m3net.ops.patch_partition`), and every patch runs multi-head attention
                through ``torch.nn.functional.scaled_dot_product_attention`` (flash / memory-
                efficient kernels on GPUs that have them); proj = Linear(C, C).

Block j of a stage uses order ``orders[perm[j % len(orders)]]``; in training ``perm`` is drawn
afresh for every level of every batch (Pointcept's ``shuffle_orders``), in eval it is the identity.
The serialization and the patch layouts of a level are computed once and shared by its encoder and
decoder blocks. Pooling clusters are ``floor(coords / 2)`` (:func:`~m3net.ops.voxelize`, the same
coarse voxels m3net's strided sparse convolution produces); pooled features are segment maxima and
unpooling is a row gather (:func:`~m3net.ops.pool_to_voxels` / :func:`~m3net.ops.unpool_to_points`).

Differences from Pointcept, on purpose:
- every norm is the ``norm_layer`` factory (decoupled per-dataset BatchNorm in M3Net's presets), also
  inside the blocks where Pointcept uses LayerNorm: each voxel is normalised with its own dataset's
  statistics, as in MinkUNet and PTv2 here;
- attention over patches of one size per level: ``patch_size``, or the largest sample's voxel count
  where that is smaller; samples with fewer voxels fill one patch by repetition with the repeats
  masked out as keys (Pointcept's flash path uses variable-length patches instead; the results are
  the same, masking only costs the memory-efficient kernel instead of flash for such batches); no
  relative position encoding (Pointcept's outdoor configs disable it).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from typing import Callable, NamedTuple, Sequence

import torch
from torch import Tensor, nn
from torch.nn import functional as F

from m3net.ops import gather_rows, pool_to_voxels, unpool_to_points, voxelize
from m3net.ops.serialization import ORDERS, patch_partition, sample_offsets, serialize_orders

from ..sparse import SparseBatchNorm, SparseTensor, SubMConv3d
from .build import BACKBONES
from .decoupled_norm import recompute_in_backward
from .minkunet import count_parameters
from .ptv2 import DropPath, _rates

__all__ = ["PTV3_PRESETS", "PointTransformerV3", "SerializedAttention", "count_parameters"]

NormLayer = Callable[[int], nn.Module]

PTV3_PRESETS: dict[str, dict] = {
    # Pointcept's outdoor PTv3 (configs/{nuscenes,semantic_kitti,waymo}/semseg-pt-v3m1-0-base.py).
    "pointcept_outdoor": dict(
        stem_kernel=5,
        enc_channels=(32, 64, 128, 256, 512), enc_depths=(2, 2, 2, 6, 2), enc_heads=(2, 4, 8, 16, 32),
        enc_patch_size=(1024, 1024, 1024, 1024, 1024),
        dec_channels=(64, 64, 128, 256), dec_depths=(2, 2, 2, 2), dec_heads=(4, 4, 8, 16),
        dec_patch_size=(1024, 1024, 1024, 1024),
        mlp_ratio=4.0, orders=ORDERS, shuffle_orders=True, drop_path=0.3,
    ),
    # A CPU-sized variant for the quickstart presets and tests: three levels, one block each.
    "cpu_tiny": dict(
        stem_kernel=3,
        enc_channels=(16, 32, 64), enc_depths=(1, 1, 1), enc_heads=(1, 2, 4), enc_patch_size=(64, 64, 64),
        dec_channels=(32, 32), dec_depths=(1, 1), dec_heads=(2, 2), dec_patch_size=(64, 64),
        mlp_ratio=2.0, orders=ORDERS, shuffle_orders=True, drop_path=0.1,
    ),
}


# ---- serialized patches ---------------------------------------------------------------------------


class Patches(NamedTuple):
    """One order's patch layout over the voxels of a level: ``gather`` [S] voxel row of each slot
    (S = patches x patch_size), ``scatter`` [N] slot holding each voxel's own output, ``key_mask``
    [P, 1, 1, K] bool (False = a repeated slot that is no key) or None when every slot is a key."""

    gather: Tensor
    scatter: Tensor
    key_mask: Tensor | None
    patch_size: int


@dataclass
class LevelSerialization:
    """The serialized orders of one level's voxels and their patch layouts (built on first use)."""

    order: Tensor  # [O, N] voxel rows in curve order, one row per order
    inverse: Tensor  # [O, N]
    offsets: Tensor  # [B + 1] samples in the sorted order
    order_perm: list[int]  # block j uses order order_perm[j % O]
    patches: dict[tuple[int, int], Patches] = field(default_factory=dict)
    largest_sample: int | None = None  # voxels of the largest sample (read once, on first use)

    @classmethod
    def build(cls, x: SparseTensor, orders: Sequence[str], shuffle: bool) -> "LevelSerialization":
        batch_size = x.batch_size
        s = serialize_orders(x.coords, orders, batch_size=batch_size)
        offsets = sample_offsets(s.codes[0].gather(0, s.order[0]), batch_size)
        perm = torch.randperm(len(orders)).tolist() if shuffle else list(range(len(orders)))
        return cls(s.order, s.inverse, offsets, perm)

    def patch_size_for(self, patch_size: int) -> int:
        """``patch_size``, or the largest sample's voxel count where every sample is smaller: each
        such sample is one patch either way, so the attention is the same at a fraction of the cost
        (deep levels of a LiDAR batch hold a few hundred voxels per sample, not 1024)."""
        if self.largest_sample is None:
            counts = self.offsets.diff()
            self.largest_sample = int(counts.max()) if counts.numel() else 0
        return max(1, min(int(patch_size), self.largest_sample))

    def for_block(self, block_index: int, patch_size: int) -> Patches:
        o = self.order_perm[block_index % len(self.order_perm)]
        patch_size = self.patch_size_for(patch_size)
        key = (o, patch_size)
        if key not in self.patches:
            part = patch_partition(self.offsets, patch_size)
            gather = self.order[o].index_select(0, part.pad_index)
            scatter = part.unpad_index.index_select(0, self.inverse[o])
            # One host sync per level and patch size: with every slot a key, SDPA may pick flash.
            mask = None if bool(part.key_valid.all()) else part.key_valid.view(-1, 1, 1, patch_size)
            self.patches[key] = Patches(gather, scatter, mask, int(patch_size))
        return self.patches[key]


class SerializedAttention(nn.Module):
    """Multi-head self-attention inside serialized patches (PTv3 Sec. 3.3), through SDPA."""

    def __init__(self, channels: int, heads: int, qkv_bias: bool = True, attn_drop: float = 0.0,
                 proj_drop: float = 0.0) -> None:
        super().__init__()
        if channels % heads:
            raise ValueError(f"SerializedAttention: {channels} channels do not split into {heads} heads")
        self.channels, self.heads = int(channels), int(heads)
        self.qkv = nn.Linear(channels, 3 * channels, bias=qkv_bias)
        self.proj = nn.Linear(channels, channels)
        self.attn_drop = float(attn_drop)
        self.proj_drop = nn.Dropout(proj_drop)

    def forward(self, feats: Tensor, patches: Patches) -> Tensor:
        c, h, k = self.channels, self.heads, patches.patch_size
        qkv = gather_rows(self.qkv(feats), patches.gather)  # [S, 3C]
        q, key, v = qkv.view(-1, k, 3, h, c // h).permute(2, 0, 3, 1, 4).unbind(0)  # [P, H, K, d] each
        mask = patches.key_mask
        out = F.scaled_dot_product_attention(q, key, v, attn_mask=mask,
                                             dropout_p=self.attn_drop if self.training else 0.0)
        out = out.transpose(1, 2).reshape(-1, c)  # [S, C]
        return self.proj_drop(self.proj(gather_rows(out, patches.scatter)))


# ---- blocks -----------------------------------------------------------------------------------------


def _normed(norm: nn.Module, x: SparseTensor, feats: Tensor) -> Tensor:
    """``norm`` (a norm_layer module taking SparseTensors) over ``feats`` at ``x``'s voxels."""
    return norm(x.replace_feats(feats)).feats


class Block(nn.Module):
    """Pre-norm PTv3 block: conditional positional encoding, serialized attention, MLP.

    ``checkpoint``: keep only the block's input for backward and recompute the rest then
    (activation checkpointing). The 4x-wide MLP hidden layer, its GELU, qkv and the padded patches
    are most of PTv3's training memory; recomputing them costs about one more forward."""

    def __init__(self, channels: int, heads: int, patch_size: int, norm_layer: NormLayer, mlp_ratio: float = 4.0,
                 qkv_bias: bool = True, attn_drop: float = 0.0, proj_drop: float = 0.0,
                 drop_path: float = 0.0, checkpoint: bool = False) -> None:
        super().__init__()
        self.patch_size = int(patch_size)
        self.checkpoint = bool(checkpoint)
        self.cpe_conv = SubMConv3d(channels, channels, 3, bias=True)
        self.cpe_linear = nn.Linear(channels, channels)
        self.cpe_norm = norm_layer(channels)
        self.norm1 = norm_layer(channels)
        self.attn = SerializedAttention(channels, heads, qkv_bias, attn_drop, proj_drop)
        self.norm2 = norm_layer(channels)
        hidden = int(round(channels * mlp_ratio))
        self.mlp = nn.Sequential(nn.Linear(channels, hidden), nn.GELU(), nn.Linear(hidden, channels),
                                 nn.Dropout(proj_drop))
        self.drop_path = DropPath(drop_path)

    def body(self, feats: Tensor, x: SparseTensor, patches: Patches) -> Tensor:
        """The block on ``feats`` at ``x``'s voxels (``x`` lends coordinates and kernel maps)."""
        x = x.replace_feats(feats)
        feats = feats + _normed(self.cpe_norm, x, self.cpe_linear(self.cpe_conv(x).feats))
        feats = feats + self.drop_path(self.attn(_normed(self.norm1, x, feats), patches))
        return feats + self.drop_path(self.mlp(_normed(self.norm2, x, feats)))

    def forward(self, x: SparseTensor, patches: Patches) -> SparseTensor:
        return x.replace_feats(recompute_in_backward(self, self.body, x.feats, x, patches, enabled=self.checkpoint))


class Stage(nn.Module):
    """``depth`` blocks over one level; block j takes the level's j-th (shuffled) order."""

    def __init__(self, depth: int, channels: int, heads: int, patch_size: int, norm_layer: NormLayer,
                 drop_path: Sequence[float] = (), **block_kwargs) -> None:
        super().__init__()
        rates = list(drop_path) or [0.0] * depth
        if len(rates) != depth:
            raise ValueError(f"Stage: {len(rates)} drop-path rates for {depth} blocks")
        self.blocks = nn.ModuleList(
            Block(channels, heads, patch_size, norm_layer, drop_path=rate, **block_kwargs) for rate in rates
        )

    def forward(self, x: SparseTensor, level: LevelSerialization) -> SparseTensor:
        for j, block in enumerate(self.blocks):
            x = block(x, level.for_block(j, block.patch_size))
        return x


class SerializedPooling(nn.Module):
    """Stride-2 grid pooling: Linear, max over each 2x2x2 cell of the level, norm + GELU."""

    def __init__(self, in_channels: int, out_channels: int, norm_layer: NormLayer) -> None:
        super().__init__()
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = norm_layer(out_channels)

    def forward(self, x: SparseTensor) -> tuple[SparseTensor, Tensor]:
        # The coarse voxels of m3net's strided convolution (same call, same row order).
        coarse, cluster, _ = voxelize(x.coords[:, 1:].float(), x.coords[:, 0].long(), 2.0)
        pooled = pool_to_voxels(self.proj(x.feats), cluster, int(coarse.shape[0]), "max")
        out = x.with_level(coarse, pooled, x.stride * 2)
        return out.replace_feats(F.gelu(_normed(self.norm, out, pooled))), cluster


class SerializedUnpooling(nn.Module):
    """Coarse features back to the finer voxels through the pooling clusters, plus the projected skip."""

    def __init__(self, in_channels: int, skip_channels: int, out_channels: int, norm_layer: NormLayer) -> None:
        super().__init__()
        self.proj = nn.Linear(in_channels, out_channels)
        self.norm = norm_layer(out_channels)
        self.proj_skip = nn.Linear(skip_channels, out_channels)
        self.norm_skip = norm_layer(out_channels)

    def forward(self, coarse: SparseTensor, skip: SparseTensor, cluster: Tensor) -> SparseTensor:
        up = F.gelu(_normed(self.norm, coarse, self.proj(coarse.feats)))
        lateral = F.gelu(_normed(self.norm_skip, skip, self.proj_skip(skip.feats)))
        return skip.replace_feats(lateral + unpool_to_points(up, cluster))


# ---- the backbone -----------------------------------------------------------------------------------


@BACKBONES.register("ptv3")
class PointTransformerV3(nn.Module):
    """PTv3 backbone: ``forward(SparseTensor at stride 1) -> SparseTensor`` of ``out_channels =
    dec_channels[0]`` features (or ``enc_channels[-1]`` without a decoder) at the input voxels.

    Args:
        in_channels: voxel input features (4: xyz + intensity).
        stem_kernel: kernel of the stem's submanifold convolution (Pointcept: 5).
        enc_channels, enc_depths, enc_heads, enc_patch_size: per encoder level (level s has stride
            2^s; level 0 is the stem's).
        dec_channels, dec_depths, dec_heads, dec_patch_size: per decoder stage, listed from the
            output level up (``dec_channels[0]`` is the output width); one fewer than the encoder's.
        mlp_ratio: hidden width of the blocks' MLP, in channels.
        orders: serialization orders cycled over the blocks of a stage.
        shuffle_orders: draw a new order permutation per level in training.
        qkv_bias, attn_drop, proj_drop: attention options.
        drop_path: largest stochastic-depth rate (linear over the encoder blocks, and the decoder's).
        checkpoint: activation checkpointing of every block (training memory for compute).
        norm_layer: ``norm_layer(C)`` -> module taking a SparseTensor (decoupled BatchNorm).
    """

    def __init__(
        self,
        in_channels: int = 4,
        stem_kernel: int = 5,
        enc_channels: Sequence[int] = PTV3_PRESETS["pointcept_outdoor"]["enc_channels"],
        enc_depths: Sequence[int] = PTV3_PRESETS["pointcept_outdoor"]["enc_depths"],
        enc_heads: Sequence[int] = PTV3_PRESETS["pointcept_outdoor"]["enc_heads"],
        enc_patch_size: Sequence[int] = PTV3_PRESETS["pointcept_outdoor"]["enc_patch_size"],
        dec_channels: Sequence[int] = PTV3_PRESETS["pointcept_outdoor"]["dec_channels"],
        dec_depths: Sequence[int] = PTV3_PRESETS["pointcept_outdoor"]["dec_depths"],
        dec_heads: Sequence[int] = PTV3_PRESETS["pointcept_outdoor"]["dec_heads"],
        dec_patch_size: Sequence[int] = PTV3_PRESETS["pointcept_outdoor"]["dec_patch_size"],
        mlp_ratio: float = 4.0,
        orders: Sequence[str] = ORDERS,
        shuffle_orders: bool = True,
        qkv_bias: bool = True,
        attn_drop: float = 0.0,
        proj_drop: float = 0.0,
        drop_path: float = 0.3,
        checkpoint: bool = False,
        norm_layer: NormLayer = SparseBatchNorm,
    ) -> None:
        super().__init__()
        levels = len(enc_channels)
        if levels == 0:
            raise ValueError("PointTransformerV3 needs at least one encoder level")
        for name, values, want in (("enc_depths", enc_depths, levels), ("enc_heads", enc_heads, levels),
                                   ("enc_patch_size", enc_patch_size, levels),
                                   ("dec_channels", dec_channels, levels - 1), ("dec_depths", dec_depths, levels - 1),
                                   ("dec_heads", dec_heads, levels - 1), ("dec_patch_size", dec_patch_size, levels - 1)):
            if len(values) != want:
                raise ValueError(f"PointTransformerV3: {name} has {len(values)} entries, expected {want} "
                                 f"(enc_channels has {levels} levels, the decoder one fewer)")
        unknown = [o for o in orders if o not in ORDERS]
        if not orders or unknown:
            raise ValueError(f"PointTransformerV3: orders must be a non-empty list of {list(ORDERS)}, got {list(orders)}")
        if any(int(p) < 1 for p in (*enc_patch_size, *dec_patch_size)):
            raise ValueError("PointTransformerV3: patch sizes must be >= 1")
        self.in_channels = int(in_channels)
        self.orders = tuple(orders)
        self.shuffle_orders = bool(shuffle_orders)
        block = dict(mlp_ratio=mlp_ratio, qkv_bias=qkv_bias, attn_drop=attn_drop, proj_drop=proj_drop,
                     checkpoint=checkpoint)

        self.stem_conv = SubMConv3d(in_channels, enc_channels[0], stem_kernel)
        self.stem_norm = norm_layer(enc_channels[0])
        enc_rates, dec_rates = _rates(drop_path, enc_depths), _rates(drop_path, dec_depths)
        self.down, self.enc = nn.ModuleList(), nn.ModuleList()
        for s in range(levels):
            if s > 0:
                self.down.append(SerializedPooling(enc_channels[s - 1], enc_channels[s], norm_layer))
            self.enc.append(Stage(enc_depths[s], enc_channels[s], enc_heads[s], enc_patch_size[s], norm_layer,
                                  drop_path=enc_rates[s], **block))
        self.up, self.dec = nn.ModuleList(), nn.ModuleList()
        up_widths = [*dec_channels, enc_channels[-1]]
        for i in range(levels - 1):
            # Decoder i lifts level i + 1 back to level i (applied deepest first).
            self.up.append(SerializedUnpooling(up_widths[i + 1], enc_channels[i], dec_channels[i], norm_layer))
            self.dec.append(Stage(dec_depths[i], dec_channels[i], dec_heads[i], dec_patch_size[i], norm_layer,
                                  drop_path=dec_rates[i], **block))
        self.out_channels = int(dec_channels[0] if levels > 1 else enc_channels[0])

    def forward(self, x: SparseTensor) -> SparseTensor:
        if x.stride != 1:
            raise ValueError(f"PointTransformerV3 expects a stride-1 input tensor, got stride {x.stride}")
        h = self.stem_conv(x)
        h = h.replace_feats(F.gelu(_normed(self.stem_norm, h, h.feats)))
        shuffle = self.training and self.shuffle_orders
        skips, serials, clusters = [], [], []
        for s, stage in enumerate(self.enc):
            if s > 0:
                h, cluster = self.down[s - 1](h)
                clusters.append(cluster)
            serial = LevelSerialization.build(h, self.orders, shuffle)
            h = stage(h, serial)
            skips.append(h)
            serials.append(serial)
        for i in reversed(range(len(self.up))):
            h = self.dec[i](self.up[i](h, skips[i], clusters[i]), serials[i])
        return x.replace_feats(h.feats)

    @classmethod
    def from_preset(cls, name: str, **kwargs) -> "PointTransformerV3":
        """``PointTransformerV3.from_preset("pointcept_outdoor" | "cpu_tiny", in_channels=4, ...)``."""
        if name not in PTV3_PRESETS:
            raise ValueError(f"unknown PTv3 preset {name!r}; choose from {sorted(PTV3_PRESETS)}")
        return cls(**{**PTV3_PRESETS[name], **kwargs})


if __name__ == "__main__":  # python -m m3net.models.ptv3: parameter counts of the presets
    for preset in PTV3_PRESETS:
        print(f"PTv3[{preset}]: {count_parameters(PointTransformerV3.from_preset(preset)):,} parameters (shared BatchNorm)")
