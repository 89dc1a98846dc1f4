"""Benchmark m3net.ops.mean_shift against scikit-learn's MeanShift and plain-PyTorch dense mean-shift.

Workload (SYNTHETIC): what panoptic inference clusters -- thing points of a 100 m x 100 m scene
after an imperfect offset head: N / 400 instances (sizes log-uniform in 20 .. 2000 points, centres
uniform, z in [-1, 1]), 85 % of their points within N(0, 0.3 m) of the centre (0.15 m in z), 15 %
spread over a 4 x 2 x 1.6 m box (unshifted stragglers). One scan per size, float64.

Rows, same points and parameters (bandwidth 1.2, bin seeding, min_bin_freq 1, cluster_all):
- m3net mean_shift on --device, with the torch threads (CPU) as set, and on 1 CPU thread;
- scikit-learn MeanShift(bin_seeding=True, n_jobs=--sklearn-jobs, default = torch threads);
  the labels are checked to equal scikit-learn's at every size it ran (exact, and ARI);
- torch dense S x N (m3net.ops.reference_mean_shift.mean_shift_reference, scikit-learn's
  semantics with a dense seeds x points distance matrix per step; skipped above --dense-limit);
- torch dense N x N (DS-Net's way: every point shifted with the N x N flat kernel, shifting only).
A method is skipped at the next size once its projected time (x size ratio, squared for N x N)
exceeds --budget seconds.

The torch S x N reference runs on the CPU (it is an oracle, not a contender); the DS-Net N x N
shift runs on --device. Ends with a markdown table on stdout (device named); --out writes the JSON
after every size, and --resume skips the sizes an existing --out already holds.

Usage:
  python benchmarks/bench_mean_shift.py [--device cpu|cuda] [--sizes 1000,...] [--out result.json] [--resume]
  python benchmarks/bench_mean_shift.py --device cuda --budget 30 --out ms_cuda.json   # ~3 min on an H100 box
"""
from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch

import m3net  # noqa: F401
from m3net.ops import mean_shift
from m3net.ops.reference_mean_shift import dense_flat_kernel_shift, mean_shift_reference

BANDWIDTH = 1.2


def shifted_thing_points(n: int, seed: int = 0) -> np.ndarray:
    """The SYNTHETIC workload described in the module docstring."""
    rng = np.random.default_rng(seed)
    k = max(1, n // 400)
    sizes = np.exp(rng.uniform(np.log(20), np.log(2000), k))
    counts = np.maximum(1, np.round(sizes / sizes.sum() * n).astype(int))
    counts[-1] += n - counts.sum()
    while counts[-1] < 1:  # rounding took too many from the last instance
        i = int(np.argmax(counts))
        counts[i] -= 1
        counts[-1] += 1
    centres = np.column_stack([rng.uniform(-50, 50, k), rng.uniform(-50, 50, k), rng.uniform(-1, 1, k)])
    parts = []
    for centre, count in zip(centres, counts):
        tight = int(round(0.85 * count))
        parts.append(centre + rng.normal(0, 1, (tight, 3)) * [0.3, 0.3, 0.15])
        parts.append(centre + rng.uniform(-0.5, 0.5, (count - tight, 3)) * [4.0, 2.0, 1.6])
    return rng.permutation(np.concatenate(parts))[:n]


def timed(fn, device: torch.device, repeats: int) -> float:
    """Median seconds of `repeats` calls (after one warm-up when repeats > 1)."""
    if repeats > 1:
        fn()
    samples = []
    for _ in range(repeats):
        if device.type == "cuda":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if device.type == "cuda":
            torch.cuda.synchronize()
        samples.append(time.perf_counter() - t0)
    return float(np.median(samples))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--sizes", default="1000,2000,5000,10000,20000,50000,100000,200000")
    parser.add_argument("--repeats", type=int, default=5, help="timed calls of the m3net op per size")
    parser.add_argument("--sklearn-jobs", type=int, default=None, help="n_jobs of scikit-learn (default: torch threads)")
    parser.add_argument("--budget", type=float, default=90.0, help="skip a method once its projected time exceeds this (s)")
    parser.add_argument("--dense-limit", type=float, default=1.5e9, help="largest S x N x D entries of the S x N reference")
    parser.add_argument("--out", default=None)
    parser.add_argument("--resume", action="store_true", help="keep the rows of an existing --out, run the missing sizes")
    args = parser.parse_args()
    device = torch.device(args.device)
    threads = torch.get_num_threads()
    jobs = args.sklearn_jobs or threads
    try:
        from sklearn import __version__ as sklearn_version
        from sklearn.cluster import MeanShift
        from sklearn.metrics import adjusted_rand_score
    except ImportError:  # e.g. a GPU image without it: time the rest, say so
        print("scikit-learn is not installed: its rows are skipped (pip install scikit-learn)", flush=True)
        sklearn_version, MeanShift = None, None

    sizes = [int(s) for s in args.sizes.split(",")]
    projected: dict[str, float] = {}
    rows = []
    previous = None
    name = torch.cuda.get_device_name(device) if device.type == "cuda" else "cpu"

    def result() -> dict:
        return {
            "workload": "SYNTHETIC shifted thing points (see bench_mean_shift.py)",
            "device": name, "torch": torch.__version__, "sklearn": sklearn_version, "torch_threads": threads,
            "sklearn_jobs": jobs, "bandwidth": BANDWIDTH, "rows": rows,
        }

    if args.resume and args.out:
        try:
            with open(args.out) as f:
                old = json.load(f)
            if old.get("device") == name:
                rows = [r for r in old["rows"] if r["points"] in sizes]
                print(f"resuming: {len(rows)} size(s) from {args.out}", flush=True)
        except FileNotFoundError:
            pass
    for r in rows:  # the budget projections continue from the kept rows
        for key, col in (("sklearn", "sklearn_s"), ("dense_sxn", "torch_dense_sxn_s"), ("dense_nxn", "torch_dense_nxn_s")):
            if col in r:
                projected[key] = r[col]
        previous = r["points"]
    done = {r["points"] for r in rows}
    for n in sizes:
        if n in done:
            continue
        x64 = shifted_thing_points(n)
        points = torch.from_numpy(x64).to(device)
        ratio = n / previous if previous else 1.0
        row: dict = {"points": n}

        def run_op():
            return mean_shift(points, None, BANDWIDTH)

        row["m3net_s"] = timed(run_op, device, args.repeats)
        ours = run_op()
        labels = ours.labels.cpu().numpy()
        row["clusters"] = int(ours.centers.shape[0])
        if device.type == "cpu":
            torch.set_num_threads(1)
            row["m3net_1thread_s"] = timed(run_op, device, args.repeats)
            # Process CPU time of one single-thread call: what the op costs, even on a busy machine.
            cpu0 = time.process_time()
            run_op()
            row["m3net_1thread_cpu_s"] = time.process_time() - cpu0
            torch.set_num_threads(threads)

        def allowed(name: str, power: int = 1) -> bool:
            last = projected.get(name)
            return last is None or last * ratio**power <= args.budget

        if MeanShift is not None and allowed("sklearn"):
            t0 = time.perf_counter()
            sk = MeanShift(bandwidth=BANDWIDTH, bin_seeding=True, n_jobs=jobs).fit(x64)
            row["sklearn_s"] = projected["sklearn"] = time.perf_counter() - t0
            row["labels_equal_sklearn"] = bool(np.array_equal(sk.labels_, labels))
            row["ari_vs_sklearn"] = float(adjusted_rand_score(sk.labels_, labels))
            row["speedup_vs_sklearn"] = row["sklearn_s"] / row["m3net_s"]
            if "m3net_1thread_s" in row:
                row["speedup_1thread_vs_sklearn"] = row["sklearn_s"] / row["m3net_1thread_s"]
        elif MeanShift is not None:
            projected["sklearn"] = projected["sklearn"] * ratio
        seeds = len(np.unique(np.round(x64 / BANDWIDTH), axis=0))
        row["seeds"] = seeds
        if allowed("dense_sxn") and seeds * n * 3 <= args.dense_limit:
            t0 = time.perf_counter()
            ref = mean_shift_reference(points.cpu(), None, BANDWIDTH)
            row["torch_dense_sxn_s"] = projected["dense_sxn"] = time.perf_counter() - t0
            row["labels_equal_dense_sxn"] = bool(np.array_equal(ref[0].numpy(), labels))
        else:
            projected["dense_sxn"] = projected.get("dense_sxn", 0.0) * ratio
        if allowed("dense_nxn", 2):
            pts32 = points.float()
            try:
                row["torch_dense_nxn_s"] = projected["dense_nxn"] = timed(lambda: dense_flat_kernel_shift(pts32, BANDWIDTH), device, 1)
            except torch.OutOfMemoryError:
                row["torch_dense_nxn_s"] = None
                projected["dense_nxn"] = float("inf")
                torch.cuda.empty_cache()
        else:
            projected["dense_nxn"] = projected["dense_nxn"] * ratio**2
        rows.append(row)
        previous = n
        print(json.dumps(row), flush=True)
        if args.out:  # after every size: a cut-off run keeps what it measured (--resume continues)
            with open(args.out, "w") as f:
                json.dump(result(), f, indent=2)

    if args.out:
        with open(args.out, "w") as f:
            json.dump(result(), f, indent=2)
    print(f"\ndevice: {name}   torch {torch.__version__}   torch threads {threads}   scikit-learn {sklearn_version} "
          f"n_jobs={jobs}   bandwidth {BANDWIDTH}   SYNTHETIC workload")
    cpu = device.type == "cpu"
    cols = ["points", "seeds", "clusters", f"m3net {name}"] + (["m3net 1 thr", "1 thr CPU time"] if cpu else []) + \
        ["scikit-learn", "speed-up", "labels == sklearn (ARI)", "torch S x N (CPU)", f"torch N x N (DS-Net, {name})"]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    ms = lambda v: "-" if v is None else f"{1e3 * v:.2f} ms"  # noqa: E731
    sec = lambda v: "skipped" if v is None else f"{v:.2f} s"  # noqa: E731
    for r in rows:
        cells = [f"{r['points']:,}", f"{r['seeds']:,}", str(r["clusters"]), ms(r.get("m3net_s"))]
        if cpu:
            cells += [ms(r.get("m3net_1thread_s")), ms(r.get("m3net_1thread_cpu_s"))]
        equal = "-" if "labels_equal_sklearn" not in r else f"{'yes' if r['labels_equal_sklearn'] else 'no'} ({r['ari_vs_sklearn']:.3f})"
        speed = "-" if "speedup_vs_sklearn" not in r else f"{r['speedup_vs_sklearn']:.0f}x"
        nxn = "OOM" if "torch_dense_nxn_s" in r and r["torch_dense_nxn_s"] is None else sec(r.get("torch_dense_nxn_s"))
        cells += [sec(r.get("sklearn_s")), speed, equal, sec(r.get("torch_dense_sxn_s")), nxn]
        print("| " + " | ".join(cells) + " |")
    first, last = rows[0], rows[-1]
    if len(rows) > 1 and first.get("m3net_s") and last.get("m3net_s"):
        import math

        slope = math.log(last["m3net_s"] / first["m3net_s"]) / math.log(last["points"] / first["points"])
        print(f"\ncost growth {first['points']:,} -> {last['points']:,} points: {ms(first['m3net_s'])} -> "
              f"{ms(last['m3net_s'])} (~N^{slope:.2f})")

if __name__ == "__main__":
    main()
