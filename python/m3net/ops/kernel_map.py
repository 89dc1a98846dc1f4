"""Kernel maps: which input voxel feeds which output voxel through which kernel offset.

Coordinate convention: a tensor at *tensor stride* ``s`` has integer coordinates in units of
``s`` base voxels (``coarse = floor(fine / 2)`` for a stride-2 layer), so every level's
coordinates stay dense small integers and the same voxel hash serves every level.

- Submanifold (stride 1, odd kernel, optional dilation): output coordinates = input coordinates;
  ``nbr[o, k]`` is looked up in the input's hash table. The kernel centre maps every voxel to
  itself and is kept out of the pair lists (``identity_offset``): it is one plain GEMM.
- Strided (``kernel_size == stride``, e.g. k2 s2): output = ``unique(floor(in / s))`` per sample;
  input ``i`` feeds exactly one output through offset ``in - s * out`` in ``[0, s)^3``.
- Transposed (k2 s2 up): the downsampling map with inputs and outputs swapped
  (:meth:`KernelMap.transposed`), back onto the finer level's own coordinates.

Pairs are stored in padded *slots* (one per kernel offset) grouped so that each group is one
batched GEMM; see ``csrc/sparse_conv/sparse_conv.h``. A :class:`KernelMap` is exactly the set of
pair-list arguments of ``torch.ops.m3net.sparse_conv`` (:func:`m3net.ops.sparse_conv.sparse_conv`).

Kernel offset ``k`` enumerates ``(dx, dy, dz)`` in ``[0, kernel_size)^3`` with ``dz`` fastest (the
order of conv3d's weight); a stride-1 kernel centred on voxel ``o`` reads voxel
``o + dilation * (d - kernel_size // 2)``.
"""
from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from typing import Callable, Sequence

import torch
from torch import Tensor

from .voxel import HashTable, hash_build, voxelize

__all__ = [
    "KernelMap",
    "PairLists",
    "SlotPolicy",
    "build_downsample_map",
    "build_submanifold_map",
    "downsample_offsets",
    "identity_map",
    "kernel_map_neighbors",
    "pack_pairs",
    "pairs_from_neighbors",
    "plan_slots",
    "slot_policy",
]


def kernel_map_neighbors(table: HashTable, out_coords: Tensor, kernel_size: int, dilation: int = 1) -> Tensor:
    """Neighbour table ``nbr`` int32 ``[M, kernel_size**3]`` of a stride-1 convolution.

    ``nbr[o, k]`` is the row (in ``table``) of the voxel at
    ``out_coords[o] + dilation * (offset_k - kernel_size // 2)``, or -1 where there is none.
    """
    return torch.ops.m3net.kernel_map_neighbors.default(table.keys, table.values, out_coords, kernel_size, dilation)


@torch.library.register_fake("m3net::kernel_map_neighbors")
def _kernel_map_neighbors_fake(table_keys, table_values, out_coords, kernel_size, dilation):
    return out_coords.new_empty((out_coords.shape[0], kernel_size**3), dtype=torch.int32)


@dataclass(frozen=True, eq=False)
class PairLists:
    """The pair lists of one kernel map, laid out for ``torch.ops.m3net.sparse_conv``.

    Attributes:
        in_idx, out_idx: int32 ``[Q]`` pair rows in padded slots (-1 = padding).
        in_ptr, in_pos / out_ptr, out_pos: CSR lists of the pair rows of each input / output
            row (int64 ``[num + 1]``, int32 ``[P]``, fixed order) for the atomic-free reductions.
        slot_kernel: int64 ``[S]`` (on the device) weight index of each slot;
            ``slot_kernels`` is the same on the host.
        group_slots, group_rows: slots per group and rows per slot of each group.
        pair_counts: pairs per kernel offset (``K`` entries; 0 for the identity offset).
    """

    in_idx: Tensor
    out_idx: Tensor
    in_ptr: Tensor
    in_pos: Tensor
    out_ptr: Tensor
    out_pos: Tensor
    slot_kernel: Tensor
    slot_kernels: tuple[int, ...]
    group_slots: tuple[int, ...]
    group_rows: tuple[int, ...]
    pair_counts: tuple[int, ...]

    def transposed(self) -> "PairLists":
        return dataclasses.replace(self, in_idx=self.out_idx, out_idx=self.in_idx, in_ptr=self.out_ptr,
                                   in_pos=self.out_pos, out_ptr=self.in_ptr, out_pos=self.in_pos)


def _pair_field(name: str) -> property:
    return property(lambda self: getattr(self.pairs, name), doc=f"``pairs.{name}`` (see :class:`PairLists`).")


class KernelMap:
    """The (input row -> output row) pairs of one sparse convolution, per kernel offset.

    Attributes:
        num_in, num_out: rows of the input and output features.
        kernel_volume: K, the first dimension of the weight.
        identity_offset: weight index applied row to row (submanifold centre), or -1.
        neighbors: int32 ``[num_out, K]`` neighbour table of a submanifold map (centre
            included; -1 = none), from which :func:`m3net.ops.sparse_conv.submanifold_conv`
            computes the same convolution without the pair lists; None for other maps.
        pairs: the :class:`PairLists` (their fields are also attributes of the map: ``in_idx``,
            ``group_rows``, ...). A map with a neighbour table may make them on first use: a
            network whose layers all take the implicit GEMM never packs them (no host sync).
    """

    def __init__(self, num_in: int, num_out: int, kernel_volume: int, identity_offset: int,
                 pairs: "PairLists | Callable[[], PairLists]", neighbors: Tensor | None = None) -> None:
        self.num_in, self.num_out = int(num_in), int(num_out)
        self.kernel_volume, self.identity_offset = int(kernel_volume), int(identity_offset)
        self.neighbors = neighbors
        self._pairs = pairs

    @property
    def pairs(self) -> PairLists:
        if not isinstance(self._pairs, PairLists):
            with torch.profiler.record_function("m3net::kernel_map"):
                self._pairs = self._pairs()
        return self._pairs

    @property
    def pairs_packed(self) -> bool:
        """Whether the pair lists exist yet (see ``pairs``)."""
        return isinstance(self._pairs, PairLists)

    in_idx = _pair_field("in_idx")
    out_idx = _pair_field("out_idx")
    in_ptr = _pair_field("in_ptr")
    in_pos = _pair_field("in_pos")
    out_ptr = _pair_field("out_ptr")
    out_pos = _pair_field("out_pos")
    slot_kernel = _pair_field("slot_kernel")
    slot_kernels = _pair_field("slot_kernels")
    group_slots = _pair_field("group_slots")
    group_rows = _pair_field("group_rows")
    pair_counts = _pair_field("pair_counts")

    def transposed(self) -> "KernelMap":
        """The same pairs read backwards (output -> input): the transposed convolution's map.

        The neighbour table is dropped: read backwards it pairs each offset with the mirrored weight.
        """
        return KernelMap(self.num_out, self.num_in, self.kernel_volume, self.identity_offset,
                         self.pairs.transposed())

    @property
    def num_pairs(self) -> int:
        """Real (input, output, offset) triples, the identity offset included."""
        return sum(self.pair_counts) + (self.num_in if self.identity_offset >= 0 else 0)

    @property
    def num_rows(self) -> int:
        """Pair rows including padding."""
        return int(self.in_idx.shape[0])

    def slots(self):
        """Yield ``(weight_index, in_rows, out_rows)`` per slot, padding removed (int64 tensors)."""
        row = 0
        slot = 0
        for count, rows in zip(self.group_slots, self.group_rows):
            for _ in range(count):
                k = self.slot_kernels[slot]
                n = self.pair_counts[k]
                yield k, self.in_idx[row : row + n].long(), self.out_idx[row : row + n].long()
                row += rows
                slot += 1

    def __repr__(self) -> str:
        packed = "packed" if self.pairs_packed else "not packed yet"
        table = ", neighbour table" if self.neighbors is not None else ""
        return (f"KernelMap(num_in={self.num_in}, num_out={self.num_out}, kernel_volume={self.kernel_volume}, "
                f"identity_offset={self.identity_offset}, pairs {packed}{table})")


@dataclass(frozen=True)
class SlotPolicy:
    """How pair lists are padded into batched-GEMM groups.

    A slot joins the current group when padding it to the group's rows wastes at most
    ``pad_fraction`` of them, or when the group is small anyway (``<= small_rows`` rows); group
    rows are rounded up to ``row_align`` (tensor-core friendly batch strides).
    """

    pad_fraction: float
    row_align: int
    small_rows: int


def slot_policy(device: torch.device) -> SlotPolicy:
    """GPUs trade a little padding for far fewer GEMM launches; CPUs pad nothing."""
    if device.type == "cuda":
        return SlotPolicy(pad_fraction=0.25, row_align=8, small_rows=2048)
    return SlotPolicy(pad_fraction=0.0, row_align=1, small_rows=0)


def _round_up(n: int, multiple: int) -> int:
    return (n + multiple - 1) // multiple * multiple


def plan_slots(counts: Sequence[int], policy: SlotPolicy) -> tuple[list[int], list[int], list[int]]:
    """Group the non-empty offsets (largest first) into padded slots.

    Returns ``(slot_kernels, group_slots, group_rows)``.
    """
    order = sorted((k for k, c in enumerate(counts) if c > 0), key=lambda k: (-counts[k], k))
    slot_kernels: list[int] = []
    group_slots: list[int] = []
    group_rows: list[int] = []
    for k in order:
        c = counts[k]
        if group_rows and (group_rows[-1] - c <= policy.pad_fraction * group_rows[-1] or group_rows[-1] <= policy.small_rows):
            group_slots[-1] += 1
        else:
            group_slots.append(1)
            group_rows.append(_round_up(c, policy.row_align))
        slot_kernels.append(k)
    return slot_kernels, group_slots, group_rows


def pack_pairs(
    kernel_index: Tensor,
    in_rows: Tensor,
    out_rows: Tensor,
    counts: Sequence[int],
    num_in: int,
    num_out: int,
    identity_offset: int = -1,
    policy: SlotPolicy | None = None,
) -> KernelMap:
    """Lay out pairs, already grouped by kernel offset (``kernel_index`` non-decreasing), in slots.

    Args:
        kernel_index, in_rows, out_rows: ``[P]`` integer tensors, one entry per pair.
        counts: pairs per kernel offset (host ints, ``K`` entries, summing to P).
        identity_offset: weight index applied row to row outside the pair lists (or -1).
    """
    device = in_rows.device
    policy = policy or slot_policy(device)
    volume = len(counts)
    slot_kernels, group_slots, group_rows = plan_slots(counts, policy)
    slot_start = [0] * volume
    row = 0
    slot = 0
    for n_slots, rows in zip(group_slots, group_rows):
        for _ in range(n_slots):
            slot_start[slot_kernels[slot]] = row
            row += rows
            slot += 1
    offset_start = [0] * volume
    for k in range(1, volume):
        offset_start[k] = offset_start[k - 1] + counts[k - 1]
    in_idx = torch.full((row,), -1, dtype=torch.int32, device=device)
    out_idx = torch.full((row,), -1, dtype=torch.int32, device=device)
    position = torch.empty(0, dtype=torch.long, device=device)
    if kernel_index.numel() > 0:
        kernel_index = kernel_index.long()
        to_device = lambda values: torch.tensor(values, dtype=torch.long, device=device)  # noqa: E731
        rank = torch.arange(kernel_index.numel(), device=device) - to_device(offset_start)[kernel_index]
        position = to_device(slot_start)[kernel_index] + rank
        in_idx[position] = in_rows.to(torch.int32)
        out_idx[position] = out_rows.to(torch.int32)
    in_ptr, in_pos = _csr(in_rows, position, num_in)
    out_ptr, out_pos = _csr(out_rows, position, num_out)
    pairs = PairLists(
        in_idx=in_idx,
        out_idx=out_idx,
        in_ptr=in_ptr,
        in_pos=in_pos,
        out_ptr=out_ptr,
        out_pos=out_pos,
        slot_kernel=torch.tensor(slot_kernels, dtype=torch.long, device=device),
        slot_kernels=tuple(slot_kernels),
        group_slots=tuple(group_slots),
        group_rows=tuple(group_rows),
        pair_counts=tuple(int(c) for c in counts),
    )
    return KernelMap(num_in, num_out, volume, identity_offset, pairs)


def _csr(target_rows: Tensor, position: Tensor, num_rows: int) -> tuple[Tensor, Tensor]:
    """Pair rows grouped by target row: ``(ptr int64 [num_rows + 1], pos int32 [P])``; a stable
    sort keeps each row's pairs in kernel-offset order, so reductions sum in a fixed order."""
    target_rows = target_rows.long()
    order = torch.sort(target_rows, stable=True).indices
    ptr = torch.zeros(num_rows + 1, dtype=torch.long, device=position.device)
    if target_rows.numel() > 0:
        ptr[1:] = torch.cumsum(torch.bincount(target_rows, minlength=num_rows), 0)
    return ptr, position[order].to(torch.int32)


def identity_map(num_rows: int, device: torch.device) -> KernelMap:
    """The map of a 1x1x1 submanifold convolution: no pairs, only the identity offset."""
    empty = torch.empty(0, dtype=torch.long, device=device)
    return pack_pairs(empty, empty, empty, [0], num_rows, num_rows, identity_offset=0)


def pairs_from_neighbors(nbr: Tensor, exclude: int = -1) -> tuple[Tensor, Tensor, Tensor, list[int]]:
    """``(kernel_index, in_rows, out_rows, counts)`` from a neighbour table ``[M, K]``, grouped by k."""
    valid = nbr >= 0
    if exclude >= 0:
        valid[:, exclude] = False
    counts = valid.sum(0).tolist()
    kernel_index, out_rows = valid.t().nonzero(as_tuple=True)  # row-major: sorted by (k, o)
    in_rows = nbr[out_rows, kernel_index]
    return kernel_index, in_rows, out_rows, counts


def build_submanifold_map(
    coords: Tensor, kernel_size: int = 3, dilation: int = 1, table: HashTable | None = None
) -> KernelMap:
    """Kernel map of a submanifold convolution (stride 1, odd kernel): outputs = input voxels."""
    if kernel_size % 2 != 1 or kernel_size < 1:
        raise ValueError(f"submanifold convolution needs an odd kernel_size, got {kernel_size}")
    num = int(coords.shape[0])
    if kernel_size == 1:
        return identity_map(num, coords.device)
    centre = kernel_size**3 // 2
    with torch.profiler.record_function("m3net::kernel_map"):
        table = table if table is not None else hash_build(coords)
        nbr = kernel_map_neighbors(table, coords, kernel_size, dilation)

        def pack() -> PairLists:
            kernel_index, in_rows, out_rows, counts = pairs_from_neighbors(nbr, exclude=centre)
            return pack_pairs(kernel_index, in_rows, out_rows, counts, num, num, identity_offset=centre).pairs

        # On CUDA the pairs wait for a layer that needs them (the implicit GEMM reads the table
        # only); on the CPU every layer takes the pair GEMM, so the map packs them now.
        return KernelMap(num, num, kernel_size**3, centre, pack if coords.is_cuda else pack(), neighbors=nbr)


def downsample_offsets(coords: Tensor, coarse_of_row: Tensor, stride: int) -> Tensor:
    """Kernel offset ``k`` in ``[0, stride**3)`` of each fine voxel inside its coarse voxel."""
    delta = (coords[:, 1:] - stride * coarse_of_row[:, 1:]).long()
    return (delta[:, 0] * stride + delta[:, 1]) * stride + delta[:, 2]


def build_downsample_map(coords: Tensor, stride: int = 2) -> tuple[Tensor, KernelMap]:
    """Coarse coordinates ``unique(floor(coords / stride))`` and the ``kernel_size == stride`` map.

    Returns ``(coarse_coords [M', 4] int32 sorted by (b, x, y, z), kernel_map)``.
    """
    if stride < 2:
        raise ValueError(f"a strided convolution needs stride >= 2, got {stride}")
    with torch.profiler.record_function("m3net::kernel_map"):
        coarse, out_row, _ = voxelize(coords[:, 1:].float(), coords[:, 0].long(), float(stride))
        offset = downsample_offsets(coords, coarse[out_row], stride)
        kernel_index, in_rows = torch.sort(offset, stable=True)
        counts = torch.bincount(offset, minlength=stride**3).tolist()
        kmap = pack_pairs(kernel_index, in_rows, out_row[in_rows], counts, int(coords.shape[0]), int(coarse.shape[0]))
        return coarse, kmap
