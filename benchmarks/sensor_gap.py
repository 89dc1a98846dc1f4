"""Real vs SYNTHETIC sensors: the statistics behind RESULTS.md "Why data alignment did not help the
32-beam sensor" (points per scan, range, elevation, intensity as the readers return it, the
nuScenes ego-roof losses of the lowest beams).

Real scans: tests/data/realdata (SemanticKITTI spvnas 000000, KITTI object 000000-000002, the
nuScenes demo sweep, the 800-point Waymo sample). Synthetic: frames of seed 0 of the current
generator; the "v1 formula" column applies the previous generator's intensity encoding (KITTI x,
nuScenes round(255 x), Waymo tanh(2 x)) to the same sweeps.

    python benchmarks/sensor_gap.py [--frames 3]
"""
from __future__ import annotations

import argparse
from pathlib import Path

import numpy as np

REAL = Path(__file__).resolve().parents[1] / "tests" / "data" / "realdata"
NUSCENES_SWEEP = REAL / "mmdetection3d/demo/data/nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin"


def _q(values: np.ndarray) -> str:
    return "mean %.3f, median %.3f, p99 %.3f" % (values.mean(), np.median(values), np.percentile(values, 99))


def real_rows() -> list[tuple[str, str]]:
    rows = []
    kitti = np.fromfile(REAL / "spvnas/assets/000000.bin", np.float32).reshape(-1, 4)
    rows.append(("real SemanticKITTI (labelled scan)", f"{len(kitti)} points; remission {_q(kitti[:, 3])}"))
    for f in ("000000", "000001", "000002"):
        k = np.fromfile(REAL / f"kitti_object_vis/data/object/training/velodyne/{f}.bin", np.float32).reshape(-1, 4)
        rows.append((f"real KITTI object {f}", f"{len(k)} points; remission {_q(k[:, 3])}"))
    nus = np.fromfile(NUSCENES_SWEEP, np.float32).reshape(-1, 5)
    r = np.linalg.norm(nus[:, :3], axis=1)
    ring = nus[:, 4].astype(int)
    lost = [float(np.mean(r[ring == k] < 1.0)) for k in range(9)]
    rows.append(("real nuScenes demo sweep", f"{len(nus)} points ({int((r >= 1).sum())} beyond 1 m); intensity/255 "
                 f"{_q(nus[:, 3] / 255)}; returns < 1 m on rings 0-8: " + " / ".join(f"{100 * v:.0f}%" for v in lost)))
    for path in sorted((REAL / "mmdetection3d/tests/data/waymo/kitti_format/training/velodyne").glob("*.bin")):
        w = np.fromfile(path, np.float32).reshape(-1, 6)
        rows.append((f"real Waymo {path.stem} (800 top-row points)", f"tanh(intensity) {_q(np.tanh(w[:, 3]))}"))
    return rows


def synthetic_rows(frames: int) -> list[tuple[str, str]]:
    from m3net.data.synthetic.frame import synthesize_frame
    from m3net.data.synthetic.sensors import LIDARS, velodyne_reflectivity
    from m3net.data.synthetic.writers import KittiWriter

    rows = []
    for d_index, name in enumerate(("semantickitti", "nuscenes", "waymo")):
        counts, now, old, ego, rings = [], [], [], [], []
        for i in range(frames):
            sweep = synthesize_frame(name, np.random.default_rng([0, d_index, 0, i]), None, with_images=False).sweep
            counts.append(len(sweep.cls))
            ego.append(sweep.ego)
            rings.append(len(LIDARS[name].inclinations_deg) - 1 - sweep.ring)  # 0 = lowest beam
            now.append({"semantickitti": np.clip(KittiWriter.remission_gain * sweep.intensity, 0, 1),
                        "nuscenes": velodyne_reflectivity(sweep) / 255.0, "waymo": np.tanh(sweep.intensity)}[name])
            old.append({"semantickitti": sweep.intensity, "nuscenes": np.round(255 * sweep.intensity) / 255,
                        "waymo": np.tanh(2 * sweep.intensity)}[name][~sweep.ego])
        text = f"median {int(np.median(counts))} points; intensity as read {_q(np.concatenate(now))}; " \
               f"v1 formula {_q(np.concatenate(old))}"
        if name == "nuscenes":
            e, ring = np.concatenate(ego), np.concatenate(rings)
            text += f"; ego returns {100 * e.mean():.0f}%, on rings 0-8: " + \
                    " / ".join(f"{100 * e[ring == k].mean():.0f}%" for k in range(9))
        rows.append((f"synthetic {name}", text))
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=3)
    args = parser.parse_args()
    print("| scan | statistics |\n|---|---|")
    for name, text in real_rows() + synthetic_rows(args.frames):
        print(f"| {name} | {text} |")


if __name__ == "__main__":
    main()
