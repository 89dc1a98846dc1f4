"""MinkUNet speed: m3net's sparse engine vs spconv (same architecture) vs a plain-PyTorch reference.

Input: the real SemanticKITTI scan ``tests/data/realdata/spvnas/assets/000000.bin`` voxelized at
0.05 m (features = mean xyz + intensity per voxel); batch 4 = that scan under 4 random rotations
about z. Each timed iteration starts from raw coordinates (a fresh SparseTensor /
SparseConvTensor), so kernel maps are rebuilt every step as in training.

Measured per engine, batch (1, 4) and precision (fp32 with TF32 off, AMP fp16):
- inference: forward under ``torch.inference_mode``;
- train: forward + linear head + cross-entropy + backward + AdamW step (GradScaler for AMP);
- peak GPU memory of the timed iterations;
plus a per-layer-type breakdown of m3net's training step (kernel map / gather / GEMM / scatter)
from the profiler, m3net on the CPU, and an output cross-check m3net vs spconv with copied
weights. Whatever spconv cannot run is caught and reported in the table instead of crashing.

    python benchmarks/bench_minkunet.py --out bench_minkunet.json
"""
from __future__ import annotations

import argparse
import json
import math
import platform
import statistics
import sys
import time
import traceback
from contextlib import nullcontext
from functools import partial
from pathlib import Path
from typing import Callable

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F

import m3net
from m3net.models.minkunet import MINKUNET_PRESETS, MinkUNet, count_parameters
from m3net.ops.sparse_conv import use_conv_algorithm
from m3net.sparse import SparseTensor, use_backend

from common import SPVNAS_SCAN as SCAN  # benchmarks/ is the script directory

NUM_CLASSES = 19
PHASES = ("m3net::kernel_map", "m3net::gather", "m3net::gemm", "m3net::scatter", "m3net::implicit_gemm")


# ---- input ---------------------------------------------------------------------------------


def load_batch(batch_size: int, device: str, voxel_size: float = 0.05, seed: int = 0):
    """(coords int32 [M, 4], feats [M, 4], labels [M]) of the scan under `batch_size` rotations."""
    raw = torch.from_numpy(np.fromfile(SCAN, dtype=np.float32).reshape(-1, 4))
    g = torch.Generator().manual_seed(seed)
    clouds, batch = [], []
    for b in range(batch_size):
        angle = 0.0 if b == 0 else float(torch.rand(1, generator=g)) * 2 * math.pi
        c, s = math.cos(angle), math.sin(angle)
        rot = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
        clouds.append(torch.cat([raw[:, :3] @ rot.T, raw[:, 3:]], dim=1))
        batch.append(torch.full((raw.shape[0],), b, dtype=torch.long))
    points = torch.cat(clouds).to(device)
    coords, point2voxel, _ = m3net.ops.voxelize(points, torch.cat(batch).to(device), voxel_size)
    feats = m3net.ops.pool_to_voxels(points, point2voxel, coords.shape[0], "mean")
    labels = torch.randint(0, NUM_CLASSES, (coords.shape[0],), generator=g).to(device)
    return coords, feats, labels


# ---- the spconv peer (the same architecture, Pointcept's SpUNet-v1m1 code shape) -------------


def build_spconv_minkunet(in_channels: int, channels, layers, stem_kernel: int = 5, base_channels: int = 32):
    """MinkUNet on spconv.pytorch with the attribute layout of m3net's (state-dict keys match)."""
    import spconv.pytorch as spconv

    norm = partial(nn.BatchNorm1d, eps=1e-3, momentum=0.01)

    class BasicBlock(spconv.SparseModule):
        def __init__(self, cin: int, cout: int, key: str) -> None:
            super().__init__()
            self.conv1 = spconv.SubMConv3d(cin, cout, 3, padding=1, bias=False, indice_key=key)
            self.norm1 = norm(cout)
            self.relu = nn.ReLU(inplace=True)
            self.conv2 = spconv.SubMConv3d(cout, cout, 3, padding=1, bias=False, indice_key=key)
            self.norm2 = norm(cout)
            self.proj = None if cin == cout else spconv.SparseSequential(
                spconv.SubMConv3d(cin, cout, 1, bias=False), norm(cout))

        def forward(self, x):
            identity = x.features if self.proj is None else self.proj(x).features
            out = self.conv1(x)
            out = out.replace_feature(self.relu(self.norm1(out.features)))
            out = self.conv2(out)
            return out.replace_feature(torch.relu(self.norm2(out.features) + identity))

    def blocks(cin: int, cout: int, n: int, key: str):
        return spconv.SparseSequential(*[BasicBlock(cin if i == 0 else cout, cout, key) for i in range(n)])

    class SpconvMinkUNet(nn.Module):
        def __init__(self) -> None:
            super().__init__()
            stages = len(channels) // 2
            self.stem = spconv.SparseSequential(
                spconv.SubMConv3d(in_channels, base_channels, stem_kernel, padding=1, bias=False, indice_key="stem"),
                norm(base_channels), nn.ReLU(inplace=True))
            self.down, self.enc, self.up, self.dec = nn.ModuleList(), nn.ModuleList(), nn.ModuleList(), nn.ModuleList()
            skips, c = [base_channels], base_channels
            for s in range(stages):
                self.down.append(spconv.SparseSequential(
                    spconv.SparseConv3d(c, channels[s], 2, stride=2, bias=False, indice_key=f"spconv{s + 1}"),
                    norm(channels[s]), nn.ReLU(inplace=True)))
                self.enc.append(blocks(channels[s], channels[s], layers[s], f"subm{s + 1}"))
                c = channels[s]
                skips.append(c)
            skips.pop()
            for i in range(stages):
                level, c_out = stages - 1 - i, channels[stages + i]
                self.up.append(spconv.SparseSequential(
                    spconv.SparseInverseConv3d(c, c_out, 2, bias=False, indice_key=f"spconv{level + 1}"),
                    norm(c_out), nn.ReLU(inplace=True)))
                self.dec.append(blocks(c_out + skips[-1 - i], c_out, layers[stages + i], f"subm{level}"))
                c = c_out
            self.out_channels = c

        def forward(self, x):
            x = self.stem(x)
            skips = [x]
            for down, enc in zip(self.down, self.enc):
                x = enc(down(x))
                skips.append(x)
            skips.pop()
            for up, dec in zip(self.up, self.dec):
                x = up(x)
                x = dec(x.replace_feature(torch.cat([x.features, skips.pop().features], dim=1)))
            return x

    return SpconvMinkUNet()


def spconv_input(coords: torch.Tensor, feats: torch.Tensor, batch_size: int):
    """SparseConvTensor of the same voxels, shifted by a multiple of 16 to be non-negative (a
    shift by a multiple of every level's stride keeps the same coarse voxels)."""
    import spconv.pytorch as spconv

    xyz = coords[:, 1:]
    shift = torch.div(xyz.min(0).values, 16, rounding_mode="floor") * 16
    indices = torch.cat([coords[:, :1], xyz - shift], dim=1).contiguous()
    spatial_shape = (indices[:, 1:].max(0).values + 32).tolist()
    return spconv.SparseConvTensor(feats, indices, spatial_shape, batch_size)


def copy_weights_to_spconv(src: nn.Module, dst: nn.Module) -> None:
    """m3net weights [K, Cin, Cout] -> spconv's [Cout, k, k, k, Cin] (or [k, k, k, Cin, Cout]).

    spconv 2.3's 1x1 submanifold path multiplies by ``weight.view(Cin, Cout)`` (the raw memory
    of its KRSC parameter), so a 1x1 weight is copied as that matrix, not transposed.
    """
    dst_state = dst.state_dict()
    for name, value in src.state_dict().items():
        target = dst_state[name]
        if value.dim() == 3:  # a sparse-conv weight
            k3, cin, cout = value.shape
            k = round(k3 ** (1 / 3))
            if k == 1:
                value = value[0].contiguous().view(target.shape)
            elif tuple(target.shape) == (cout, k, k, k, cin):
                value = value.permute(2, 0, 1).reshape(cout, k, k, k, cin)
            elif tuple(target.shape) == (k, k, k, cin, cout):
                value = value.reshape(k, k, k, cin, cout)
            else:
                raise RuntimeError(f"unexpected spconv weight shape {tuple(target.shape)} for {name}")
        target.copy_(value)


# ---- timing --------------------------------------------------------------------------------


def _sync(device: str) -> None:
    if device == "cuda":
        torch.cuda.synchronize()


def time_iterations(step: Callable[[], None], device: str, warmup: int, iters: int) -> dict:
    for _ in range(warmup):
        step()
    _sync(device)
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for _ in range(iters):
        _sync(device)
        start = time.perf_counter()
        step()
        _sync(device)
        times.append((time.perf_counter() - start) * 1e3)
    result = {"median_ms": statistics.median(times), "mean_ms": statistics.fmean(times), "min_ms": min(times)}
    if device == "cuda":
        result["peak_mem_mib"] = torch.cuda.max_memory_allocated() / 2**20
    return result


def make_steps(engine: str, model: nn.Module, head: nn.Module, data, batch_size: int, amp: bool, device: str):
    """(inference_step, train_step) closures for one engine."""
    coords, feats, labels = data
    autocast = (lambda: torch.autocast("cuda", dtype=torch.float16)) if amp else nullcontext
    backend = {"reference": lambda: use_backend("reference"),
               "m3net_pairs": lambda: use_conv_algorithm("pair-gemm"),
               "m3net_implicit": lambda: use_conv_algorithm("implicit-gemm")}.get(engine, nullcontext)

    if engine == "spconv":
        def make_input():
            return spconv_input(coords, feats, batch_size)
    else:
        def make_input():
            return SparseTensor(coords, feats, batch_size=batch_size)

    def infer():
        model.eval()
        with torch.inference_mode(), autocast(), backend():
            model(make_input())

    params = list(model.parameters()) + list(head.parameters())
    optimizer = torch.optim.AdamW(params, lr=1e-3, weight_decay=0.005)
    scaler = torch.amp.GradScaler("cuda", enabled=amp and device == "cuda")

    def train():
        model.train()
        optimizer.zero_grad(set_to_none=True)
        with autocast(), backend():
            out = model(make_input())
            loss = F.cross_entropy(head(out.features if engine == "spconv" else out.feats).float(), labels)
        with backend():
            scaler.scale(loss).backward()
        scaler.step(optimizer)
        scaler.update()

    return infer, train


def build_model(engine: str, device: str, preset: str) -> nn.Module:
    """engine: m3net (default algorithms), m3net_pairs / m3net_implicit (the pair / implicit GEMM for
    every submanifold layer), m3net_atomic
    (float-atomic scatter), spconv, reference."""
    cfg = MINKUNET_PRESETS[preset]
    if engine == "spconv":
        return build_spconv_minkunet(4, cfg["channels"], cfg["layers"]).to(device)
    model = MinkUNet(in_channels=4, **cfg).to(device)
    if engine == "m3net_atomic":
        for module in model.modules():
            if hasattr(module, "deterministic"):
                module.deterministic = False
    return model


def run_engine(engine: str, device: str, batch_size: int, precision: str, data, args) -> list[dict]:
    amp = precision == "amp_fp16"
    rows = []
    base = {"engine": engine, "device": device, "batch": batch_size, "precision": precision}
    try:
        torch.manual_seed(0)
        model = build_model(engine, device, args.preset)
        head = nn.Linear(model.out_channels, NUM_CLASSES).to(device)
        infer, train = make_steps(engine, model, head, data, batch_size, amp, device)
    except Exception as exc:  # noqa: BLE001 - report, don't crash the benchmark
        return [{**base, "mode": mode, "error": f"{type(exc).__name__}: {exc}"} for mode in ("inference", "train")]
    iters = args.iters if device == "cuda" else args.cpu_iters
    warmup = args.warmup if device == "cuda" else 1
    for mode, step in (("inference", infer), ("train", train)):
        try:
            rows.append({**base, "mode": mode, **time_iterations(step, device, warmup, iters)})
        except Exception as exc:  # noqa: BLE001
            rows.append({**base, "mode": mode, "error": f"{type(exc).__name__}: {str(exc).splitlines()[0][:200]}"})
            if args.verbose:
                traceback.print_exc()
        print(_row_text(rows[-1]), flush=True)
    del model, head
    if device == "cuda":
        torch.cuda.empty_cache()
    return rows


def _row_text(r: dict) -> str:
    head = f"{r['engine']:>9} {r['device']:>4} b{r['batch']} {r['precision']:>8} {r['mode']:>9}"
    if "error" in r:
        return f"{head}  FAILED: {r['error']}"
    mem = f"  peak {r['peak_mem_mib']:8.0f} MiB" if "peak_mem_mib" in r else ""
    return f"{head}  median {r['median_ms']:9.2f} ms  (mean {r['mean_ms']:.2f}, min {r['min_ms']:.2f}){mem}"


# ---- breakdown and cross-check -------------------------------------------------------------


def breakdown(device: str, data, batch_size: int, amp: bool, preset: str) -> dict:
    """Per layer type x phase times (ms) of one m3net training step, from the profiler."""
    torch.manual_seed(0)
    model = build_model("m3net", device, preset)
    head = nn.Linear(model.out_channels, NUM_CLASSES).to(device)
    _, train = make_steps("m3net", model, head, data, batch_size, amp, device)
    train()
    _sync(device)
    activities = [torch.profiler.ProfilerActivity.CPU]
    if device == "cuda":
        activities.append(torch.profiler.ProfilerActivity.CUDA)
    with torch.profiler.profile(activities=activities) as prof:
        train()
        _sync(device)
    table: dict[str, dict[str, float]] = {}
    for event in prof.events():
        if event.name not in PHASES:
            continue
        parent, layer, nested = event.cpu_parent, "(outside layers)", False
        while parent is not None:
            if parent.name in PHASES:
                nested = True
            if parent.name.startswith("m3net::layer/") and layer == "(outside layers)":
                layer = parent.name.split("/", 1)[1]
            parent = parent.cpu_parent
        if nested:
            continue
        us = event.device_time_total if device == "cuda" else event.cpu_time_total
        row = table.setdefault(layer, {p.split("::")[1]: 0.0 for p in PHASES})
        row[event.name.split("::")[1]] += us / 1e3
    return table


def cross_check(device: str, data, batch_size: int, preset: str) -> dict:
    """Max relative difference of m3net's and spconv's outputs with the same weights (fp32, eval)."""
    coords, feats, _ = data
    torch.manual_seed(0)
    ours = build_model("m3net", device, preset).eval()
    theirs = build_model("spconv", device, preset).eval()
    copy_weights_to_spconv(ours, theirs)
    with torch.inference_mode(), torch.autocast("cuda", dtype=torch.float16):
        with use_conv_algorithm("pair-gemm"):
            amp_pairs = ours(SparseTensor(coords, feats, batch_size=batch_size)).feats.float()
        with use_conv_algorithm("implicit-gemm"):
            amp_implicit = ours(SparseTensor(coords, feats, batch_size=batch_size)).feats.float()
    with torch.inference_mode():
        a = ours(SparseTensor(coords, feats, batch_size=batch_size)).feats.float()
        b = theirs(spconv_input(coords, feats, batch_size)).features.float()
        m3_ref = None
        with use_backend("reference"):
            m3_ref = ours(SparseTensor(coords, feats, batch_size=batch_size)).feats.float()
    scale = b.abs().max().clamp(min=1e-12)
    return {
        "m3net_vs_spconv_max_rel": float((a - b).abs().max() / scale),
        "m3net_vs_reference_max_rel": float((a - m3_ref).abs().max() / a.abs().max().clamp(min=1e-12)),
        "amp_implicit_vs_pairs_max_rel": float((amp_implicit - amp_pairs).abs().max() / amp_pairs.abs().max().clamp(min=1e-12)),
    }


# ---- report --------------------------------------------------------------------------------


def summary_table(rows: list[dict]) -> str:
    def find(engine, device, batch, precision, mode):
        for r in rows:
            if (r["engine"], r["device"], r["batch"], r["precision"], r["mode"]) == (engine, device, batch, precision, mode):
                return r
        return None

    def cell(r):
        if r is None:
            return "-"
        if "error" in r:
            return "FAILED"
        return f"{r['median_ms']:.1f}"

    def mem(r):
        return f"{r['peak_mem_mib']:.0f}" if r and "peak_mem_mib" in r else "-"

    lines = ["", "mode       batch precision  | m3net ms  spconv ms  reference ms | m3net/spconv | peak MiB m3net/spconv/ref"
             " | m3net_atomic ms | m3net_implicit ms", "-" * 150]
    for mode in ("inference", "train"):
        for batch in (1, 4):
            for precision in ("fp32", "amp_fp16"):
                m, s, r, a, p = (find(e, "cuda", batch, precision, mode)
                                 for e in ("m3net", "spconv", "reference", "m3net_atomic", "m3net_implicit"))
                if m is None and s is None and r is None:
                    continue
                ratio = "-"
                if m and s and "error" not in m and "error" not in s:
                    ratio = f"{m['median_ms'] / s['median_ms']:.2f}x"
                lines.append(f"{mode:<10} {batch:>5} {precision:<9}  | {cell(m):>8} {cell(s):>10} {cell(r):>13} | "
                             f"{ratio:>12} | {mem(m)}/{mem(s)}/{mem(r)} | {cell(a):>15} | {cell(p)}")
    cpu = [r for r in rows if r["device"] == "cpu"]
    for r in cpu:
        lines.append(f"{r['mode']:<10} {r['batch']:>5} {r['precision']:<9}  | {cell(r):>8} (m3net on CPU, "
                     f"{torch.get_num_threads()} threads)")
    failures = [r for r in rows if "error" in r]
    if failures:
        lines.append("failures:")
        lines.extend(f"  {r['engine']} b{r['batch']} {r['precision']} {r['mode']}: {r['error']}" for r in failures)
    return "\n".join(lines)


def breakdown_table(name: str, table: dict) -> str:
    lines = [f"", f"m3net per-layer-type breakdown, one training step ({name}), ms",
             f"{'layer type':<28} {'kernel map':>10} {'gather':>8} {'GEMM':>8} {'scatter':>8} {'implicit':>8} {'total':>8}"]
    for layer, row in sorted(table.items()):
        total = sum(row.values())
        lines.append(f"{layer:<28} {row.get('kernel_map', 0):>10.2f} {row.get('gather', 0):>8.2f} {row.get('gemm', 0):>8.2f} "
                     f"{row.get('scatter', 0):>8.2f} {row.get('implicit_gemm', 0):>8.2f} {total:>8.2f}")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    parser.add_argument("--iters", type=int, default=20, help="timed iterations per GPU configuration")
    parser.add_argument("--warmup", type=int, default=5, help="warm-up iterations per GPU configuration")
    parser.add_argument("--cpu-iters", type=int, default=2, help="timed iterations on the CPU (0: skip the CPU)")
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 4])
    parser.add_argument("--engines", nargs="+", default=["m3net", "m3net_implicit", "m3net_atomic", "spconv", "reference"])
    parser.add_argument("--preset", default="spunet", choices=sorted(MINKUNET_PRESETS))
    parser.add_argument("--verbose", action="store_true")
    args = parser.parse_args(argv)

    if not SCAN.exists():
        print(f"missing {SCAN} (a test fixture of the repository: see tests/data/README.md)", file=sys.stderr)
        return 2
    has_cuda = torch.cuda.is_available()
    env = {
        "torch": torch.__version__,
        "python": platform.python_version(),
        "gpu": torch.cuda.get_device_name() if has_cuda else None,
        "cuda": torch.version.cuda,
        "m3net_with_cuda": m3net.WITH_CUDA,
        "cpu_threads": torch.get_num_threads(),
        "preset": args.preset,
    }
    try:
        import spconv

        env["spconv"] = getattr(spconv, "__version__", "unknown")
    except Exception as exc:  # noqa: BLE001
        env["spconv"] = f"not importable ({type(exc).__name__}: {exc})"
    print(f"GPU: {env['gpu']}  torch {env['torch']}  CUDA {env['cuda']}  spconv {env['spconv']}")
    torch.backends.cuda.matmul.allow_tf32 = False  # fp32 means fp32 (spconv's tuner also fails with TF32)
    torch.backends.cudnn.allow_tf32 = False

    params = {"m3net": count_parameters(MinkUNet(in_channels=4, **MINKUNET_PRESETS[args.preset]))}
    if "spconv" in args.engines and not env["spconv"].startswith("not importable"):
        try:
            params["spconv"] = count_parameters(build_spconv_minkunet(4, **{k: MINKUNET_PRESETS[args.preset][k] for k in ("channels", "layers")}))
        except Exception as exc:  # noqa: BLE001
            params["spconv"] = f"failed: {exc}"
    print(f"MinkUNet[{args.preset}] parameters: {params}")

    results: list[dict] = []
    voxels: dict[int, int] = {}
    breakdowns: dict[str, dict] = {}
    agreement: dict = {}
    if has_cuda:
        engines = [e for e in args.engines if e != "spconv" or not env["spconv"].startswith("not importable")]
        for batch in args.batches:
            data = load_batch(batch, "cuda")
            voxels[batch] = int(data[0].shape[0])
            print(f"batch {batch}: {voxels[batch]} voxels")
            for precision in ("fp32", "amp_fp16"):
                for engine in engines:
                    results.extend(run_engine(engine, "cuda", batch, precision, data, args))
            for precision, amp in (("fp32", False), ("amp_fp16", True)):
                try:
                    breakdowns[f"cuda b{batch} {precision}"] = breakdown("cuda", data, batch, amp, args.preset)
                except Exception as exc:  # noqa: BLE001
                    breakdowns[f"cuda b{batch} {precision}"] = {"error": {"kernel_map": 0, "gather": 0, "gemm": 0, "scatter": 0}}
                    print(f"breakdown failed: {exc}")
            if "spconv" in engines:
                try:
                    agreement[f"b{batch}"] = cross_check("cuda", data, batch, args.preset)
                except Exception as exc:  # noqa: BLE001
                    agreement[f"b{batch}"] = {"error": f"{type(exc).__name__}: {exc}"}
                print(f"cross-check b{batch}: {agreement[f'b{batch}']}")
    if args.cpu_iters > 0:
        data = load_batch(1, "cpu")
        voxels.setdefault(1, int(data[0].shape[0]))
        results.extend(run_engine("m3net", "cpu", 1, "fp32", data, args))
        breakdowns["cpu b1 fp32"] = breakdown("cpu", data, 1, False, args.preset)

    for name, table in breakdowns.items():
        print(breakdown_table(name, table))
    print(f"\nvoxels per batch: {voxels}; cross-check (relative max |diff|): {agreement}")
    print(summary_table(results))
    if args.out:
        args.out.write_text(json.dumps({"env": env, "params": params, "voxels": voxels, "results": results,
                                        "breakdown": breakdowns, "agreement": agreement}, indent=2))
        print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
