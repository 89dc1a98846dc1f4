"""Write corrupted copies of a dataset split in its own on-disk layout: ``<out>/<corruption>/<severity>/``.

The result is a SemanticKITTI-C / nuScenes-C style folder that the dataset's reader loads as it
loads the original: KITTI-style ``.bin`` / ``.label`` pairs (SemanticKITTI, SemanticPOSS, SynLiDAR,
SemanticSTF, RELLIS-3D, DAPS-3D), nuScenes ``samples/LIDAR_TOP`` + ``lidarseg`` / ``panoptic`` with the
JSON tables, or Waymo (Pointcept) ``.npy`` frames. Raw label ids are kept (moving classes, instance
ids); noise points get the id Robo3D writes for them (SemanticKITTI 21 / 22 / 23, nuScenes
41 / 42 / 43 for fog / snow / crosstalk; an ignored raw id elsewhere) and lost points disappear with
their labels. Every other column of the point file (nuScenes' ring, SemanticSTF's fifth column) is
carried over. Camera images are not copied: the corrupted sets are LiDAR-only, as Robo3D's.
"""
from __future__ import annotations

import json
import shutil
import time
from pathlib import Path
from typing import Callable, Optional, Sequence

import numpy as np

from ..datasets.common import read_points_bin
from ..datasets.nuscenes import NuScenesDataset
from ..datasets.semantickitti import SemanticKITTIDataset
from ..datasets.waymo import WaymoDataset
from ..labels import load_labelmaps, load_labelmaps_raw
from ..scan import SYNTHETIC_MARKER, Scan
from . import corrupt_scan, intensity_full_scale
from .params import CORRUPTIONS, SEVERITIES, severity_parameters

__all__ = ["export_corrupted", "noise_raw_id"]

_NOISE_KIND = {"fog": "fog", "snow": "snow", "crosstalk": "crosstalk"}


def noise_raw_id(dataset: str, corruption: str) -> int:
    """Raw label id written for the noise points of ``corruption`` (Robo3D's ids where defined)."""
    entry = load_labelmaps_raw().get(dataset, {})
    kind = _NOISE_KIND.get(corruption)
    for raw, description in (entry.get("robo3d_injected_raw") or {}).items():
        if kind and kind in str(description).lower():
            return int(raw)
    label_map = load_labelmaps([dataset])[dataset]
    return min(raw for raw, train in label_map.learning_map.items() if train < 0)


def _copy_markers(src_root: Path, dest_root: Path) -> None:
    for directory in (src_root, src_root.parent):
        if (directory / SYNTHETIC_MARKER).is_file() and not (dest_root / SYNTHETIC_MARKER).exists():
            dest_root.mkdir(parents=True, exist_ok=True)
            shutil.copy2(directory / SYNTHETIC_MARKER, dest_root / SYNTHETIC_MARKER)


def _write_kitti_style(reader: SemanticKITTIDataset, frame, scan: Scan, out: Scan, dest: Path, corruption: str) -> None:
    bin_path, _ = frame
    layout = reader.layout
    rel = bin_path.relative_to(reader.root)
    index = out.meta["source_index"]
    rows = read_points_bin(bin_path, layout.point_columns)[index]
    rows[:, :3] = out.points
    rows[:, 3] = out.features[:, 0] * np.float32(layout.intensity_divisor)
    target = dest / rel
    target.parent.mkdir(parents=True, exist_ok=True)
    rows.astype(np.float32).tofile(target)
    label_path = reader.label_path(bin_path)
    if label_path.is_file():
        raw = np.fromfile(label_path, dtype=layout.label_dtype)[index]
        raw[out.meta["noise"]] = noise_raw_id(reader.name, corruption)
        label_target = dest / label_path.relative_to(reader.root)
        label_target.parent.mkdir(parents=True, exist_ok=True)
        raw.astype(layout.label_dtype).tofile(label_target)
    for sidecar in ("calib.txt", "poses.txt"):
        src = bin_path.parent.parent / sidecar
        if src.is_file() and not (target.parent.parent / sidecar).exists():
            shutil.copy2(src, target.parent.parent / sidecar)


def _write_nuscenes(reader: NuScenesDataset, frame, scan: Scan, out: Scan, dest: Path, corruption: str) -> None:
    lidar_sd = frame["channels"]["LIDAR_TOP"]
    index = out.meta["source_index"]
    noise = out.meta["noise"]
    rows = read_points_bin(reader.root / lidar_sd["filename"], 5)[index]
    rows[:, :3] = out.points
    rows[:, 3] = np.round(out.features[:, 0] * 255.0)
    target = dest / lidar_sd["filename"]
    target.parent.mkdir(parents=True, exist_ok=True)
    rows.astype(np.float32).tofile(target)
    noise_id = noise_raw_id("nuscenes", corruption)
    token = lidar_sd["token"]
    if token in reader.lidarseg:
        relative = reader.lidarseg[token]["filename"]
        raw = np.fromfile(reader.root / relative, dtype=np.uint8)[index]
        raw[noise] = noise_id
        (dest / relative).parent.mkdir(parents=True, exist_ok=True)
        raw.tofile(dest / relative)
    if token in reader.panoptic:
        with np.load(reader.root / reader.panoptic[token]["filename"], allow_pickle=False) as npz:
            raw = npz["data"].astype(np.int64).reshape(-1)[index]
        raw[noise] = noise_id * 1000
        (dest / reader.panoptic[token]["filename"]).parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(dest / reader.panoptic[token]["filename"], data=raw.astype(np.uint16))


def _nuscenes_tables(reader: NuScenesDataset, dest: Path) -> None:
    """Copy the JSON tables; category.json also names the injected noise ids (they map to ignore)."""
    src_dir, dest_dir = reader.root / reader.version, dest / reader.version
    dest_dir.mkdir(parents=True, exist_ok=True)
    for table in src_dir.glob("*.json"):
        if table.name != "category.json":
            shutil.copy2(table, dest_dir / table.name)
    categories = json.loads((src_dir / "category.json").read_text()) if (src_dir / "category.json").is_file() else []
    if categories and all("index" in c for c in categories):
        known = {int(c["index"]) for c in categories}
        injected = load_labelmaps_raw()["nuscenes"].get("robo3d_injected_raw") or {}
        for raw, description in injected.items():
            if int(raw) not in known:
                categories.append({"token": f"robo3d-noise-{raw}", "name": f"noise.robo3d_{str(description).split()[0]}",
                                   "description": str(description), "index": int(raw)})
    (dest_dir / "category.json").write_text(json.dumps(categories))


def _write_waymo(reader: WaymoDataset, frame_dir: Path, scan: Scan, out: Scan, dest: Path, corruption: str) -> None:
    index = out.meta["source_index"]
    noise = out.meta["noise"]
    target = dest / frame_dir.relative_to(reader.root)
    target.mkdir(parents=True, exist_ok=True)
    np.save(target / "coord.npy", out.points.astype(np.float32))
    strength = np.load(frame_dir / "strength.npy", allow_pickle=False)
    strength = strength.reshape(strength.shape[0], -1)[index].astype(np.float32)
    strength[:, 0] = out.features[:, 0]
    np.save(target / "strength.npy", strength)
    for name, fill in (("segment.npy", -1), ("instance.npy", 0)):
        if (frame_dir / name).is_file():
            values = np.load(frame_dir / name, allow_pickle=False).reshape(-1)[index]
            values[noise] = fill
            np.save(target / name, values)
    if (frame_dir / "pose.npy").is_file():
        shutil.copy2(frame_dir / "pose.npy", target / "pose.npy")
    calib = frame_dir.parent / "calib.json"
    if calib.is_file() and not (target.parent / "calib.json").exists():
        shutil.copy2(calib, target.parent / "calib.json")


def _writer(reader) -> Callable:
    if isinstance(reader, SemanticKITTIDataset):
        return _write_kitti_style
    if isinstance(reader, NuScenesDataset):
        return _write_nuscenes
    if isinstance(reader, WaymoDataset):
        return _write_waymo
    raise ValueError(f"m3net-corrupt cannot write the {type(reader).__name__} layout "
                     f"(supported: SemanticKITTI-style, nuScenes, Waymo)")


def export_corrupted(reader, out_root, corruptions: Sequence[str] = CORRUPTIONS, severities: Sequence[str] = SEVERITIES,
                     seed: int = 0, max_scans: Optional[int] = None, log: Callable[[str], None] = print) -> dict:
    """Corrupt every scan of ``reader`` (a dataset reader of one split) with every (corruption,
    severity) and write ``out_root/<corruption>/<severity>/`` in the reader's layout.

    Returns the manifest also written to ``out_root/corruption_manifest.json``.
    """
    out_root = Path(out_root)
    write = _writer(reader)
    for corruption in corruptions:
        for severity in severities:
            severity_parameters(corruption, severity)
    count = len(reader) if max_scans is None else min(len(reader), int(max_scans))
    manifest = {"generator": "m3net.data.corruptions (m3net-corrupt)", "dataset": reader.name, "source": str(reader.root),
                "split": reader.split, "seed": int(seed), "frames": count, "synthetic": bool(reader.synthetic),
                "intensity_full_scale": intensity_full_scale(reader.name),
                "parameters": {c: {s: severity_parameters(c, s) for s in severities} for c in corruptions},
                "noise_raw_ids": {c: noise_raw_id(reader.name, c) for c in corruptions if c in _NOISE_KIND}, "outputs": {}}
    started = time.perf_counter()
    for corruption in corruptions:
        for severity in severities:
            dest = out_root / corruption / severity
            dest.mkdir(parents=True, exist_ok=True)
            _copy_markers(reader.root, dest)
            if isinstance(reader, NuScenesDataset):
                _nuscenes_tables(reader, dest)
            if type(reader).__name__ == "RELLIS3DDataset":
                shutil.copy2(reader.root / f"pt_{reader.split}.lst", dest / f"pt_{reader.split}.lst")
            kept = total = 0
            for i in range(count):
                scan = reader[i]
                out = corrupt_scan(scan, corruption, severity, seed)
                write(reader, reader.frames[i], scan, out, dest, corruption)
                kept += out.num_points
                total += scan.num_points
            manifest["outputs"][f"{corruption}/{severity}"] = {"points_in": total, "points_out": kept}
            log(f"[m3net-corrupt] {corruption}/{severity}: {count} scans, {kept}/{total} points kept "
                f"({time.perf_counter() - started:.1f} s)")
    (out_root / "corruption_manifest.json").write_text(json.dumps(manifest, indent=2))
    return manifest
