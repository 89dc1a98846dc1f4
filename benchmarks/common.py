"""Timing and reporting helpers shared by the benchmark scripts (not part of the package)."""
from __future__ import annotations

import datetime
import json
import platform
import statistics
import time
from pathlib import Path
from typing import Callable

import numpy as np
import torch

# The real SemanticKITTI scan shipped with the test fixtures (provenance: tests/data/README.md).
SPVNAS_SCAN = Path(__file__).resolve().parents[1] / "tests" / "data" / "realdata" / "spvnas" / "assets" / "000000.bin"


def environment() -> dict:
    import m3net

    info = {
        "date": datetime.date.today().isoformat(),
        "torch": torch.__version__,
        "python": platform.python_version(),
        "cpu_threads": torch.get_num_threads(),
        "m3net_cuda": m3net.WITH_CUDA,
    }
    if torch.cuda.is_available():
        info["gpu"] = torch.cuda.get_device_name()
        info["cuda"] = torch.version.cuda
    return info


def time_cpu(fn: Callable[[], object], warmup: int = 2, repeat: int = 10) -> float:
    """Median wall time in milliseconds."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        samples.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(samples)


def time_cuda(fn: Callable[[], object], warmup: int = 5, repeat: int = 30) -> float:
    """Median time in milliseconds measured with CUDA events around each call."""
    for _ in range(warmup):
        fn()
    torch.cuda.synchronize()
    samples = []
    for _ in range(repeat):
        start, end = torch.cuda.Event(enable_timing=True), torch.cuda.Event(enable_timing=True)
        start.record()
        fn()
        end.record()
        end.synchronize()
        samples.append(start.elapsed_time(end))
    return statistics.median(samples)


def load_scan(path: Path = SPVNAS_SCAN) -> np.ndarray:
    if not path.exists():
        raise SystemExit(f"benchmark input {path} is missing (a test fixture of the repository: see tests/data/README.md)")
    return np.fromfile(path, dtype=np.float32).reshape(-1, 4)


def rotated_copies(scan: np.ndarray, copies: int, seed: int = 0) -> list[np.ndarray]:
    """The scan under `copies` random rotations about z (a batch of distinct-looking scans)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(copies):
        angle = 0.0 if i == 0 else rng.uniform(0, 2 * np.pi)
        c, s = np.cos(angle), np.sin(angle)
        rotated = scan.copy()
        rotated[:, 0], rotated[:, 1] = c * scan[:, 0] - s * scan[:, 1], s * scan[:, 0] + c * scan[:, 1]
        out.append(rotated)
    return out


def print_table(title: str, rows: list[dict], columns: list[str]) -> None:
    widths = {c: max(len(c), *(len(_fmt(r.get(c))) for r in rows)) for c in columns}
    print(f"\n{title}")
    print("  ".join(c.ljust(widths[c]) for c in columns))
    for r in rows:
        print("  ".join(_fmt(r.get(c)).ljust(widths[c]) for c in columns))


def _fmt(v) -> str:
    if v is None:
        return "-"
    if isinstance(v, float):
        return f"{v:.3f}"
    return str(v)


def write_json(path: str | None, payload: dict) -> None:
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(payload, indent=2))


def add_step_timing_args(parser) -> None:
    """``--iters`` / ``--warmup`` of the trainer-step benchmarks (defaults: 20 + 5 on CUDA, 3 + 1 on CPU)."""
    parser.add_argument("--iters", type=int, default=None, help="timed iterations (default 20 on CUDA, 3 on CPU)")
    parser.add_argument("--warmup", type=int, default=None, help="untimed iterations (default 5 on CUDA, 1 on CPU)")


def step_counts(args, device: torch.device) -> tuple[int, int]:
    """(timed, warm-up) iterations for ``device`` from the ``add_step_timing_args`` options."""
    iters = args.iters or (20 if device.type == "cuda" else 3)
    warmup = args.warmup if args.warmup is not None else (5 if device.type == "cuda" else 1)
    return iters, warmup
