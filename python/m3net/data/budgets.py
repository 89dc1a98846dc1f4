"""Label budgets for transfer fine-tuning: deterministic, seeded, sequence-stratified frame lists.

``data.label_budget`` (``full`` | ``half`` | ``10%`` | ``1%`` | any ``P%`` or fraction in (0, 1])
keeps that share of the training frames of every dataset of a run, chosen like this:

1. the frames are grouped by sequence (SemanticKITTI-style readers: the ``sequences/XX`` folder;
   other readers: one group);
2. the total ``k = max(1, round(f * N))`` is shared out over the sequences in proportion to their
   sizes (largest remainder, ties to the sequence first in sorted order), so every sequence keeps
   its share of the budget -- the list is stratified by sequence;
3. in each sequence the frames kept are the first ``k_s`` of a permutation drawn from
   ``numpy.random.default_rng([seed, crc32(dataset), crc32(sequence)])`` (``data.label_budget_seed``),
   returned in reading order.

The list depends only on (dataset, the split's frame names, budget, seed): the same on every
machine and every run. The trainer writes it to ``<run>/label_budget/<dataset>-<split>.txt``; print
it without training with::

    python -m m3net.data.budgets semanticposs /data/semanticposs --budget 10% [--split train --seed 0]
"""
from __future__ import annotations

import argparse
import math
import re
import zlib
from pathlib import Path
from typing import Any, Sequence

import numpy as np

__all__ = ["BUDGET_NAMES", "budget_fraction", "budget_indices", "budget_label", "frame_names_and_groups",
           "reader_budget", "write_budget_list"]

BUDGET_NAMES = {"full": 1.0, "half": 0.5}


def budget_fraction(spec: Any) -> float:
    """``full`` -> 1, ``half`` -> 0.5, ``"10%"`` -> 0.1, ``0.25`` -> 0.25; anything else is a ValueError."""
    if isinstance(spec, (int, float)) and not isinstance(spec, bool):
        value = float(spec)
    else:
        text = str(spec).strip().lower()
        if text in BUDGET_NAMES:
            return BUDGET_NAMES[text]
        match = re.fullmatch(r"(\d+(?:\.\d*)?|\.\d+)\s*%", text)
        try:
            value = float(match.group(1)) / 100.0 if match else float(text)
        except ValueError:
            value = math.nan
    if not (0.0 < value <= 1.0):
        raise ValueError(f"label budget must be full, half, a percentage in (0, 100]% or a fraction in (0, 1]; got {spec!r}")
    return value


def budget_label(spec: Any) -> str:
    """A file-name friendly name of a budget (``full``, ``half``, ``10pct``)."""
    f = budget_fraction(spec)
    for name, value in BUDGET_NAMES.items():
        if f == value:
            return name
    return f"{100 * f:g}pct".replace(".", "p")


def frame_names_and_groups(reader: Any) -> tuple[list[str], list[str]]:
    """Frame names and sequence (group) of every frame of a reader, in reading order."""
    frames = getattr(reader, "frames", None)
    if frames is None:
        raise ValueError(f"{reader!r}: a label budget needs a reader with a frame list (.frames)")
    names, groups = [], []
    for frame in frames:
        if isinstance(frame, tuple) and len(frame) == 2 and isinstance(frame[0], Path):
            path, seq = frame
            names.append(f"{seq}/{path.stem}")
            groups.append(str(seq))
        else:
            names.append(str(frame))
            groups.append("")
    return names, groups


def _allocate(sizes: Sequence[int], total: int) -> list[int]:
    """Largest-remainder shares of ``total`` proportional to ``sizes`` (each <= its size)."""
    n = sum(sizes)
    quotas = [total * s / n for s in sizes]
    alloc = [int(math.floor(q)) for q in quotas]
    order = sorted(range(len(sizes)), key=lambda i: (-(quotas[i] - alloc[i]), i))
    for i in order[: total - sum(alloc)]:
        alloc[i] += 1
    return [min(a, s) for a, s in zip(alloc, sizes)]


def budget_indices(dataset: str, names: Sequence[str], groups: Sequence[str], budget: Any, seed: int = 0) -> list[int]:
    """Indices (sorted) of the frames a budget keeps (see the module docstring for the rule)."""
    if len(names) != len(groups):
        raise ValueError("names and groups differ in length")
    f = budget_fraction(budget)
    n = len(names)
    if n == 0:
        return []
    if f >= 1.0:
        return list(range(n))
    total = max(1, int(round(f * n)))
    keys = sorted(set(groups))
    members = {g: [i for i in range(n) if groups[i] == g] for g in keys}
    alloc = _allocate([len(members[g]) for g in keys], total)
    chosen: list[int] = []
    for g, k in zip(keys, alloc):
        if k == 0:
            continue
        idx = members[g]
        # Order within a sequence by frame name, so the list does not depend on listing order.
        idx = sorted(idx, key=lambda i: names[i])
        rng = np.random.default_rng([int(seed), zlib.crc32(dataset.encode()), zlib.crc32(g.encode())])
        perm = rng.permutation(len(idx))[:k]
        chosen.extend(idx[int(p)] for p in perm)
    return sorted(chosen)


def reader_budget(dataset: str, reader: Any, budget: Any, seed: int = 0) -> tuple[list[int], list[str]]:
    """``(indices, frame names)`` a budget keeps of a reader's frames."""
    names, groups = frame_names_and_groups(reader)
    idx = budget_indices(dataset, names, groups, budget, seed)
    return idx, [names[i] for i in idx]


def write_budget_list(path: Path, dataset: str, split: str, budget: Any, seed: int, kept: Sequence[str], total: int) -> Path:
    """The kept frame names, one a line, under a comment header saying how they were chosen."""
    from m3net._io import atomic_write_text

    header = (f"# label budget {budget} ({budget_fraction(budget):g}) of {dataset} split {split}: {len(kept)} of {total} "
              f"frames, seed {seed}, stratified by sequence (m3net.data.budgets)\n")
    return atomic_write_text(path, header + "".join(f"{n}\n" for n in kept))


def main(argv: Sequence[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m m3net.data.budgets", description="Print a label-budget frame list.")
    parser.add_argument("dataset")
    parser.add_argument("root")
    parser.add_argument("--budget", default="10%")
    parser.add_argument("--split", default="train")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from m3net.data.datasets import build_dataset

    reader = build_dataset(args.dataset, args.root, args.split)
    _, kept = reader_budget(args.dataset, reader, args.budget, args.seed)
    print(f"# {len(kept)} of {len(reader)} frames")
    print("\n".join(kept))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
