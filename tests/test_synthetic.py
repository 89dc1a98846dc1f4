"""SYNTHETIC benchmark: round trips through the real readers, taxonomy conflicts, calibration, determinism."""
from __future__ import annotations

import hashlib
import json
from pathlib import Path

import numpy as np
import pytest
import torch

import m3net  # noqa: F401
from m3net.cli.synth import main as synth_main
from m3net.data.datasets import build_dataset
from m3net.data.labels import load_labelmaps
from m3net.data.synthetic import FINE_CLASSES, generate
from m3net.data.synthetic.taxonomy import raw_id_table
from m3net.ops.projection import project_points

DATASETS = ("semantickitti", "nuscenes", "waymo")


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    generate(root, datasets=DATASETS, num_train=2, num_val=1, seed=3)
    return root


@pytest.mark.parametrize("dataset", DATASETS)
def test_round_trip_through_readers(synth_root, dataset):
    train = build_dataset(dataset, synth_root / dataset, "train", load_images=True)
    val = build_dataset(dataset, synth_root / dataset, "val", load_images=True)
    assert (len(train), len(val)) == (2, 1)
    label_map = load_labelmaps([dataset])[dataset]
    # Waymo: a 64 x 2650 range image like the real top LiDAR's (up to 169,600 returns).
    expected_points = {"semantickitti": (90_000, 135_000), "nuscenes": (24_000, 40_000), "waymo": (90_000, 169_600)}
    expected_cameras = {"semantickitti": 1, "nuscenes": 6, "waymo": 5}
    for scan in (train[0], train[1], val[0]):
        lo, hi = expected_points[dataset]
        assert lo <= scan.num_points <= hi
        assert scan.meta["synthetic"] is True
        assert scan.semantic.min() >= -1 and scan.semantic.max() < label_map.num_classes
        assert (scan.semantic >= 0).mean() > 0.8
        assert len(np.unique(scan.semantic[scan.semantic >= 0])) >= 8
        assert scan.instance.max() > 0
        assert len(scan.cameras) == expected_cameras[dataset]
        for cam in scan.cameras:
            assert cam.image.shape[:2] == cam.image_hw
        assert 0.0 <= scan.features.min() and scan.features.max() <= 1.0
    readme = (synth_root / "SYNTHETIC_README.md").read_text()
    assert "SYNTHETIC" in readme and json.loads((synth_root / "synthetic_meta.json").read_text())["synthetic"] is True


def test_each_dataset_in_its_own_taxonomy():
    kitti, nus, waymo = (raw_id_table(d) for d in DATASETS)
    fine = {name: i for i, name in enumerate(FINE_CLASSES)}
    manmade = {nus[fine[n]] for n in ("building", "pole", "traffic_sign", "fence")}
    assert len(manmade) == 1  # nuScenes: one `static.manmade`
    assert len({kitti[fine[n]] for n in ("building", "pole", "traffic_sign", "fence")}) == 4
    assert len({waymo[fine[n]] for n in ("building", "pole", "traffic_sign", "traffic_light")}) == 4
    assert kitti[fine["lane_marking"]] != kitti[fine["road"]]  # raw differs, train id merges
    kitti_map = load_labelmaps(["semantickitti"])["semantickitti"]
    assert kitti_map.lut[kitti[fine["lane_marking"]]] == kitti_map.lut[kitti[fine["road"]]]


def test_moving_objects_use_moving_raw_ids(synth_root):
    labels = np.concatenate([np.fromfile(p, np.uint32) & 0xFFFF
                             for p in (synth_root / "semantickitti/sequences").glob("*/labels/*.label")])
    assert (labels >= 252).any()  # moving-* ids on disk, merged into the static classes by the reader


def _fraction_matching_colour(scan, class_ids, predicate) -> float:
    points = torch.from_numpy(scan.points)
    pairs = project_points(points, torch.from_numpy(scan.lidar2img_stack()), scan.image_hw_stack())
    hits, total = 0, 0
    for k, cam in enumerate(scan.cameras):
        sel = (pairs.camera_index == k).numpy()
        idx = pairs.point_index.numpy()[sel]
        keep = np.isin(scan.semantic[idx], class_ids)
        uv = pairs.uv.numpy()[sel][keep].astype(int)
        rgb = cam.image[uv[:, 1], uv[:, 0]].astype(int)
        hits += int(predicate(rgb).sum())
        total += len(uv)
    assert total > 100
    return hits / total


@pytest.mark.parametrize("dataset", DATASETS)
def test_images_agree_with_points(synth_root, dataset):
    """Projected road points land on grey asphalt, grass / vegetation points on green pixels.

    For nuScenes this only holds with the full ego-motion chain (cameras fire before the LiDAR).
    """
    names = load_labelmaps([dataset])[dataset].class_names
    road = {"semantickitti": ["road"], "nuscenes": ["driveable_surface"], "waymo": ["Road"]}[dataset]
    # Green classes (nuScenes' `vegetation` also covers brown trunks, so its `terrain` is used).
    veg = {"semantickitti": ["vegetation", "terrain"], "nuscenes": ["terrain"], "waymo": ["Vegetation"]}[dataset]
    scan = build_dataset(dataset, synth_root / dataset, "train", load_images=True)[0]
    grey = lambda rgb: (np.abs(rgb[:, 0] - rgb[:, 2]) < 30) & (rgb[:, 1] < 140) & (rgb[:, 1] > 20)  # noqa: E731
    green = lambda rgb: (rgb[:, 1] > rgb[:, 0]) & (rgb[:, 1] > rgb[:, 2])  # noqa: E731
    assert _fraction_matching_colour(scan, [names.index(c) for c in road], grey) > 0.8
    assert _fraction_matching_colour(scan, [names.index(c) for c in veg], green) > 0.7


def test_deterministic(tmp_path):
    for name in ("a", "b"):
        generate(tmp_path / name, datasets=("nuscenes",), num_train=1, num_val=0, seed=11, with_images=False)
    digest = lambda root: hashlib.sha256(b"".join(p.read_bytes() for p in sorted(root.rglob("*.bin")))).hexdigest()  # noqa: E731
    assert digest(tmp_path / "a") == digest(tmp_path / "b")
    generate(tmp_path / "c", datasets=("nuscenes",), num_train=1, num_val=0, seed=12, with_images=False)
    assert digest(tmp_path / "a") != digest(tmp_path / "c")


def test_class_statistics_are_learnable(synth_root):
    """A nearest-class-mean rule on (height, intensity) fit on train frames beats chance on val."""
    train = build_dataset("semantickitti", synth_root / "semantickitti", "train")
    val = build_dataset("semantickitti", synth_root / "semantickitti", "val")[0]
    feats = lambda s: np.stack([s.points[:, 2], 4 * s.features[:, 0]], 1)  # noqa: E731
    x = np.concatenate([feats(s) for s in train])
    y = np.concatenate([s.semantic for s in train])
    classes = [c for c in np.unique(y) if c >= 0 and (y == c).sum() > 50]
    means = np.stack([x[y == c].mean(0) for c in classes])
    xv, yv = feats(val), val.semantic
    pred = np.asarray(classes)[np.argmin(((xv[:, None] - means[None]) ** 2).sum(-1), 1)]
    mask = np.isin(yv, classes)
    per_class = [np.mean(pred[mask & (yv == c)] == c) for c in classes if (mask & (yv == c)).any()]
    assert np.mean(per_class) > 2.0 / len(classes)


def test_cli(tmp_path, capsys):
    assert synth_main([str(tmp_path), "--datasets", "waymo", "--num-train", "1", "--num-val", "0", "--no-images", "--quiet"]) == 0
    out = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["synthetic"] is True and out["frames"]["waymo"]["train"] == 1
    assert len(build_dataset("waymo", tmp_path / "waymo", "train")) == 1


# -- transfer sensors (SemanticPOSS Pandora, SynLiDAR) ------------------------------------------

TRANSFER = {"semanticposs": (40, "val", ["02"]), "synlidar": (64, "all", ["00", "12"])}


@pytest.fixture(scope="module")
def transfer_root(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("synth_transfer")
    generate(root, datasets=tuple(TRANSFER), num_train=1, num_val=1, seed=4)
    return root


@pytest.mark.parametrize("dataset", list(TRANSFER))
def test_transfer_datasets_round_trip_in_their_own_layout_and_taxonomy(transfer_root, dataset):
    from m3net.data.corruptions import scan_rings
    from m3net.data.synthetic.sensors import LIDARS

    beams, split, sequences = TRANSFER[dataset]
    assert sorted(p.name for p in (transfer_root / dataset / "sequences").iterdir()) == sorted({"00", *sequences})
    reader = build_dataset(dataset, transfer_root / dataset, split)
    label_map = load_labelmaps([dataset])[dataset]
    assert len(reader) == (1 if split == "val" else 2)
    scan = reader[0]
    assert scan.meta["synthetic"] is True and scan.cameras == []
    assert scan.semantic.max() < label_map.num_classes and (scan.semantic >= 0).mean() > 0.8
    assert len(np.unique(scan.semantic[scan.semantic >= 0])) >= 6
    # One laser ring per beam of the sensor, recovered from the file's scan order.
    ring, count = scan_rings(scan.points, dataset, scan.source, scan.meta)
    assert count == beams == len(LIDARS[dataset].inclinations_deg) and ring.max() + 1 == beams
    elevation = np.degrees(np.arctan2(scan.points[:, 2], np.hypot(scan.points[:, 0], scan.points[:, 1])))
    far = np.hypot(scan.points[:, 0], scan.points[:, 1]) > 5
    median = [np.median(elevation[far & (ring == k)]) for k in range(beams) if (far & (ring == k)).sum() > 20]
    assert np.all(np.diff(median) < 0)


@pytest.mark.parametrize("dataset", ["semantickitti", "semanticposs"])
def test_ring_recovery_matches_the_simulated_rings(dataset):
    """The generator knows each return's beam: scan-order recovery on the written points must agree."""
    from m3net.data.corruptions import scan_rings
    from m3net.data.synthetic import synthesize_frame
    from m3net.data.synthetic.sensors import LIDARS

    frame = synthesize_frame(dataset, np.random.default_rng([7, 1]), None, with_images=False)
    points = (frame.sweep.points - np.asarray(LIDARS[dataset].mount)).astype(np.float32)
    ring, count = scan_rings(points, dataset, meta={"synthetic": True})
    assert count == len(LIDARS[dataset].inclinations_deg)
    assert np.mean(ring == frame.sweep.ring) >= 0.999


def test_transfer_taxonomies_merge_what_the_datasets_merge():
    poss, syn = raw_id_table("semanticposs"), raw_id_table("synlidar")
    fine = {name: i for i, name in enumerate(FINE_CLASSES)}
    assert len({poss[fine[n]] for n in ("road", "sidewalk", "parking", "curb")}) == 1  # POSS: one `ground`
    assert len({poss[fine[n]] for n in ("car", "truck", "bus")}) == 1  # POSS: every vehicle is `car`
    syn_map = load_labelmaps(["synlidar"])["synlidar"]
    assert syn_map.lut[syn[fine["bus"]]] == syn_map.lut[syn[fine["trailer"]]]  # both other-vehicle in the 19-class map
    assert syn[fine["bus"]] != syn[fine["trailer"]]  # ... but distinct native classes


def test_pandora_beam_table():
    from m3net.data.synthetic.sensors import LIDARS

    inclinations = np.asarray(LIDARS["semanticposs"].inclinations_deg)
    steps = -np.diff(inclinations)
    assert inclinations[0] == 7.0 and inclinations[-1] == -16.0 and inclinations.size == 40
    dense = (inclinations[1:] <= 2.0 + 1e-9) & (inclinations[:-1] >= -6.0 + 1e-9) & (inclinations[:-1] <= 2.0 + 1e-9)
    np.testing.assert_allclose(steps[dense], 1.0 / 3.0)
    np.testing.assert_allclose(steps[(inclinations[:-1] > 2.0 + 1e-9) | (inclinations[1:] < -6.0 - 1e-9)], 1.0)


def test_raycast_emits_no_runtime_warning():
    """The frame (seed [0, 0, 0, 16]) whose camera rays with an exactly-zero direction component
    used to hit `inf * 0` in the cylinder test."""
    import warnings

    from m3net.data.synthetic import synthesize_frame

    with warnings.catch_warnings():
        warnings.simplefilter("error", RuntimeWarning)
        synthesize_frame("semantickitti", np.random.default_rng([0, 0, 0, 16]), None, True)


def test_nuscenes_sensor_follows_the_real_hdl32e(synth_root):
    """Beam table, ego-roof occlusion, ring order and intensity bytes like the real nuScenes sweep."""
    from m3net.data.synthetic.sensors import LIDARS

    model = LIDARS["nuscenes"]
    inclinations = np.asarray(model.inclinations_deg)
    np.testing.assert_allclose(inclinations[[0, -1]], [10.67, -30.67], atol=1e-6)
    assert model.columns == 1084
    reader = build_dataset("nuscenes", synth_root / "nuscenes", "train")
    scan = reader[0]
    raw = np.fromfile(scan.source, dtype=np.float32).reshape(-1, 5)
    ring, intensity = raw[:, 4].astype(int), raw[:, 3]
    elevation = np.degrees(np.arctan2(raw[:, 2], np.hypot(raw[:, 0], raw[:, 1])))
    far = np.hypot(raw[:, 0], raw[:, 1]) > 5
    assert np.median(elevation[far & (ring == 31)]) > np.median(elevation[far & (ring == 20)])  # 0 = lowest beam
    near = np.linalg.norm(raw[:, :3], axis=1) < 1.0  # the real sweep: the ego car's returns lie < 1 m away
    assert 0.03 < near.mean() < 0.3 and np.all(ring[near] <= 8)  # only the lowest beams see the roof
    assert np.all(scan.semantic[near] == -1)  # vehicle.ego: ignored by the label map
    assert np.all(intensity == np.round(intensity)) and 0 <= intensity.min() and intensity.max() <= 255
    assert np.median(intensity) < 40 and np.mean(intensity > 100) < 0.05  # diffuse 0..100, retro-reflectors above


def test_synthetic_cache_folder_names_the_generator_version(tmp_path):
    from m3net.config import load_config
    from m3net.data.synthetic import GENERATOR_VERSION
    from m3net.engine.data_roots import synthetic_root

    cfg = load_config("quickstart", [f"data.synthetic.root={tmp_path}"])
    assert synthetic_root(cfg.data).name.endswith(f"-g{GENERATOR_VERSION}")
