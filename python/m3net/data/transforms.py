"""Per-scan transforms on sample dicts: clipping, ground alignment, augmentations, Mix3D, TTA views.

A *sample* is a plain dict of numpy arrays (what DataLoader workers pass around):

    coord   float32 [N, 3]   point coordinates (metres)
    feat    float32 [N, F]   per-point features from the reader (intensity first, in [0, 1])
    segment int64   [N]      labels in the unified label space (-1 ignore), optional
    segment_local int64 [N]  labels in the dataset's own train ids (-1 ignore), optional
    domain  int              dataset index (position in the run's dataset list)
    name    str              frame id
    cameras dict | None      the frame's cameras (m3net.data.cameras); absent when cameras are off
    camera_group int64 [N]   after Mix3D only: which scan's cameras each point may pair with

Transforms that move points also move the cameras (``m3net.data.cameras.move_cameras`` composes
the motion into ``lidar2img``), so a point keeps its pixel through every augmentation; jitter is
the one exception (sub-centimetre per-point noise, see m3net.data.cameras).

Every random transform draws from the ``rng`` passed to it (a ``numpy.random.Generator``), never
from global state: the sampler derives that generator from (seed, epoch, iteration, slot), so
augmentation is identical across worker counts, ranks and resumed runs.
"""
from __future__ import annotations

import math
from typing import Any, Callable, Mapping, Sequence

import numpy as np

from .cameras import affine_linear, affine_translation, merge_cameras, move_cameras

__all__ = [
    "Compose",
    "GroundAlign",
    "PointClip",
    "RandomFlip",
    "RandomJitter",
    "RandomRotateZ",
    "RandomScale",
    "RandomSubsample",
    "Sample",
    "Transform",
    "build_transforms",
    "fixed_view",
    "mix3d",
    "select_points",
]

Sample = dict[str, Any]
Transform = Callable[[Sample, np.random.Generator], Sample]
POINT_KEYS = ("coord", "feat", "input", "segment", "segment_local", "instance", "camera_group")


def select_points(sample: Sample, keep: np.ndarray) -> Sample:
    """Copy of ``sample`` with only the points selected by the boolean mask / index array ``keep``."""
    out = dict(sample)
    for key in POINT_KEYS:
        if out.get(key) is not None:
            out[key] = out[key][keep]
    return out


class Compose:
    """Apply transforms in order."""

    def __init__(self, transforms: Sequence[Transform]):
        self.transforms = list(transforms)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        for transform in self.transforms:
            sample = transform(sample, rng)
        return sample

    def __repr__(self) -> str:
        return "Compose(" + ", ".join(type(t).__name__ for t in self.transforms) + ")"


class PointClip:
    """Drop points outside ``(x0, y0, z0, x1, y1, z1)`` (in the sensor frame, before alignment)."""

    def __init__(self, point_range: Sequence[float]):
        if len(point_range) != 6:
            raise ValueError(f"point_range needs 6 numbers (x0, y0, z0, x1, y1, z1), got {list(point_range)}")
        self.low = np.asarray(point_range[:3], dtype=np.float32)
        self.high = np.asarray(point_range[3:], dtype=np.float32)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        coord = sample["coord"]
        keep = np.all((coord >= self.low) & (coord < self.high), axis=1)
        return select_points(sample, keep)


class GroundAlign:
    """Add the dataset's offset sigma so that the ground lies at z = 0 (see m3net.data.ground)."""

    def __init__(self, offset: Sequence[float] | None = None, per_scan_method: str | None = None):
        self.offset = np.asarray(offset if offset is not None else (0.0, 0.0, 0.0), dtype=np.float32)
        self.per_scan_method = per_scan_method

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        out = dict(sample)
        offset = self.offset
        if self.per_scan_method is not None and len(sample["coord"]):
            from m3net.data.ground import scan_ground_height

            offset = np.array([0.0, 0.0, -scan_ground_height(sample["coord"], self.per_scan_method)], np.float32)
        out["coord"] = sample["coord"] + offset
        return move_cameras(out, affine_translation(offset))


class RandomRotateZ:
    """Rotate about z by an angle drawn uniformly from ``angle_range`` with probability ``p``."""

    def __init__(self, angle_range: Sequence[float] = (-math.pi, math.pi), p: float = 0.5):
        self.angle_range = (float(angle_range[0]), float(angle_range[1]))
        self.p = float(p)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        if rng.random() >= self.p:
            return sample
        angle = rng.uniform(*self.angle_range)
        c, s = math.cos(angle), math.sin(angle)
        rot = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=np.float32)
        return move_cameras({**sample, "coord": sample["coord"] @ rot.T}, affine_linear(rot))


class RandomScale:
    """Scale all coordinates by one factor drawn uniformly from ``scale_range``."""

    def __init__(self, scale_range: Sequence[float] = (0.9, 1.1)):
        self.scale_range = (float(scale_range[0]), float(scale_range[1]))

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        factor = np.float32(rng.uniform(*self.scale_range))
        return move_cameras({**sample, "coord": sample["coord"] * factor}, affine_linear(np.full(3, factor)))


class RandomFlip:
    """Flip x and y independently, each with probability ``p`` (so x, y and xy flips all occur)."""

    def __init__(self, p: float = 0.5):
        self.p = float(p)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        sign = np.ones(3, dtype=np.float32)
        sign[0] = -1.0 if rng.random() < self.p else 1.0
        sign[1] = -1.0 if rng.random() < self.p else 1.0
        return move_cameras({**sample, "coord": sample["coord"] * sign}, affine_linear(sign))


class RandomJitter:
    """Add per-point Gaussian noise N(0, sigma) clipped to [-clip, clip] metres.

    Not composed into the cameras: a point's pixel moves by at most ``f · sqrt(3) · clip / depth``
    (sub-pixel at encoder input sizes except for the nearest points; see m3net.data.cameras).
    """

    def __init__(self, sigma: float = 0.005, clip: float = 0.02):
        self.sigma, self.clip = float(sigma), float(clip)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        noise = np.clip(rng.normal(0.0, self.sigma, sample["coord"].shape), -self.clip, self.clip)
        return {**sample, "coord": (sample["coord"] + noise).astype(np.float32)}


class RandomSubsample:
    """Keep at most ``max_points`` points (uniformly at random), bounding memory per scan."""

    def __init__(self, max_points: int):
        self.max_points = int(max_points)

    def __call__(self, sample: Sample, rng: np.random.Generator) -> Sample:
        n = len(sample["coord"])
        if n <= self.max_points:
            return sample
        return select_points(sample, np.sort(rng.choice(n, self.max_points, replace=False)))


def mix3d(first: Sample, second: Sample) -> Sample:
    """Mix3D (Nekrasov et al. 2021): the union of two (separately augmented) scans of one dataset.

    Both scans keep their cameras; each point may only pair with its own scan's cameras
    (``camera_group``, see m3net.data.cameras).
    """
    if first["domain"] != second["domain"]:
        raise ValueError("Mix3D mixes scans of one dataset (their voxel size and labels must agree)")
    out = dict(first)
    cameras, camera_group = merge_cameras(first, second, len(first["coord"]), len(second["coord"]))
    if cameras is not None:
        out["cameras"], out["camera_group"] = cameras, camera_group
    for key in POINT_KEYS:
        if key == "camera_group":
            continue
        if first.get(key) is not None and second.get(key) is not None:
            other = second[key]
            if key == "instance":  # keep instance ids unique in the union
                other = np.where(other > 0, other + (int(first[key].max()) if len(first[key]) else 0), 0)
            out[key] = np.concatenate([first[key], other], axis=0)
        else:  # labels known for only one of the scans cannot label the union
            out[key] = None
    out["name"] = f"{first['name']}+{second['name']}"
    return out


def fixed_view(sample: Sample, scale: float = 1.0, flip: str = "none") -> Sample:
    """A deterministic test-time-augmentation view: scale, then flip ``none | x | y | xy``."""
    sign = np.array([-1.0 if "x" in flip else 1.0, -1.0 if "y" in flip else 1.0, 1.0], dtype=np.float32)
    if flip not in ("none", "x", "y", "xy"):
        raise ValueError(f"flip must be one of none, x, y, xy; got {flip!r}")
    linear = np.float32(scale) * sign
    return move_cameras({**sample, "coord": sample["coord"] * linear}, affine_linear(linear))


def build_transforms(
    aug_cfg: Mapping[str, Any] | None,
    point_range: Sequence[float] | None,
    ground_offset: Sequence[float] | None,
    ground_per_scan: str | None = None,
    max_points: int | None = None,
    train: bool = True,
) -> Compose:
    """The pipeline of one dataset: clip (train) -> ground alignment -> augmentations (train) -> cap.

    Evaluation keeps every point (scores are computed on all points), so no clip or subsample.
    """
    transforms: list[Transform] = []
    if train and point_range is not None:
        transforms.append(PointClip(point_range))
    if ground_offset is not None or ground_per_scan is not None:
        transforms.append(GroundAlign(ground_offset, ground_per_scan))
    if train and aug_cfg:
        if aug_cfg.get("rotate_z", {}).get("enabled", False):
            rot = aug_cfg["rotate_z"]
            transforms.append(RandomRotateZ(rot.get("range", (-math.pi, math.pi)), rot.get("p", 0.5)))
        if aug_cfg.get("scale", {}).get("enabled", False):
            transforms.append(RandomScale(aug_cfg["scale"].get("range", (0.9, 1.1))))
        if aug_cfg.get("flip", {}).get("enabled", False):
            transforms.append(RandomFlip(aug_cfg["flip"].get("p", 0.5)))
        if aug_cfg.get("jitter", {}).get("enabled", False):
            jit = aug_cfg["jitter"]
            transforms.append(RandomJitter(jit.get("sigma", 0.005), jit.get("clip", 0.02)))
    if train and max_points:
        transforms.append(RandomSubsample(max_points))
    return Compose(transforms)
