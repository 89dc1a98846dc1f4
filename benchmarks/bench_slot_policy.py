"""How the GPU slot policy trades GEMM padding for launches: the MinkUNet training step per policy.

A kernel map's pair lists are padded into batched-GEMM groups (:class:`m3net.ops.kernel_map.SlotPolicy`):
an offset joins the current group when padding it to the group's rows wastes at most
``pad_fraction`` of them, or when the group is at most ``small_rows`` rows anyway. Fewer groups mean
fewer gather / GEMM / scatter launches per convolution (the step is host-bound on an H100) and more
padded rows of GEMM work. This times ``bench_backbones.py``'s MinkUNet step (preset ``m3net-data``,
the real scan x batch, maps rebuilt every step) under each policy, side by side in one process, and
counts the groups and padded rows of one step's maps.

    python benchmarks/bench_slot_policy.py --pad-fractions 0,0.25,0.5,1 --small-rows 2048
"""
from __future__ import annotations

import argparse

import torch

import m3net.ops.kernel_map as kernel_map
from bench_backbones import bench_one, make_batch
from common import environment, print_table, write_json


def count_groups(step_maps: list) -> dict:
    groups = sum(len(m.group_rows) for m in step_maps)
    rows = sum(m.num_rows for m in step_maps)
    pairs = sum(sum(m.pair_counts) for m in step_maps)  # the identity offset runs outside the groups
    return {"maps": len(step_maps), "gemm_groups": groups, "padded_rows_fraction": 1 - pairs / rows if rows else 0.0}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--pad-fractions", default="0,0.25,0.5,1.0")
    parser.add_argument("--small-rows", default="2048", help="comma list, crossed with --pad-fractions")
    parser.add_argument("--batch-size", type=int, default=4)
    parser.add_argument("--voxel", type=float, default=0.05)
    parser.add_argument("--domains", default="0,0,1,2")
    parser.add_argument("--precision", default="amp", choices=["amp", "fp32"])
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--out", help="write the results as JSON here")
    args = parser.parse_args()

    device = torch.device(args.device)
    domains = [int(d) for d in args.domains.split(",")]
    batch = make_batch(args.batch_size, args.voxel, device, [domains[i % len(domains)] for i in range(args.batch_size)])
    default_policy = kernel_map.slot_policy
    made: list = []
    real_pack = kernel_map.pack_pairs

    def recording_pack(*a, **k):
        m = real_pack(*a, **k)
        made.append(m)
        return m

    rows = []
    for small in [int(s) for s in args.small_rows.split(",")]:
        for pad in [float(p) for p in args.pad_fractions.split(",")]:
            policy = kernel_map.SlotPolicy(pad_fraction=pad, row_align=8 if device.type == "cuda" else 1, small_rows=small)
            kernel_map.slot_policy = lambda _device, policy=policy: policy
            made.clear()
            kernel_map.pack_pairs = recording_pack  # every step builds the same maps: count the last step's
            try:
                row = bench_one("minkunet", batch, device, args.precision == "amp", args.iters, args.warmup)
            finally:
                kernel_map.pack_pairs = real_pack
                kernel_map.slot_policy = default_policy
            step_maps = made[-(len(made) // (args.iters + args.warmup)):]
            row = {"pad_fraction": pad, "small_rows": small, **count_groups(step_maps), **row}
            rows.append(row)
            print(row, flush=True)
    env = environment()
    print(f"\ndevice {args.device}, torch {env['torch']}, GPU: {env.get('gpu', '-')}, default policy: "
          f"{default_policy(device)}")
    print_table(f"MinkUNet (m3net-data) training step b{args.batch_size} {args.precision}, voxel {args.voxel} m (median ms)",
                rows, ["pad_fraction", "small_rows", "maps", "gemm_groups", "padded_rows_fraction", "voxels",
                       "median_step_ms", "peak_gpu_mib"])
    write_json(args.out, {"environment": env, "rows": rows})


if __name__ == "__main__":
    main()
