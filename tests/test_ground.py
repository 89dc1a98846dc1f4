"""Ground-plane offsets (M3Net's cross-sensor alignment): RANSAC on synthetic and real scans;
the percentile estimator is refused."""
from __future__ import annotations

import numpy as np
import pytest

from conftest import realdata_path
from m3net.config import ConfigError, load_config
from m3net.data.datasets import dataset_info
from m3net.data.ground import estimate_dataset_offset, ground_height_ransac, scan_ground_height


def _ground_scene(height, tilt=0.0, seed=0):
    rng = np.random.default_rng(seed)
    xy = rng.uniform(-25, 25, (4000, 2))
    ground = np.column_stack([xy, -height + tilt * xy[:, 0] + rng.normal(0, 0.02, 4000)])
    objects = np.column_stack([rng.uniform(-25, 25, (1500, 2)), rng.uniform(-height, 3, 1500)])
    pits = np.column_stack([rng.uniform(-25, 25, (20, 2)), np.full(20, -height - 3.0)])  # below-road noise
    return np.concatenate([ground, objects, pits]).astype(np.float32)


def test_ransac_on_flat_and_tilted_ground():
    assert ground_height_ransac(_ground_scene(1.73)) == pytest.approx(-1.73, abs=0.05)
    assert ground_height_ransac(_ground_scene(1.84, tilt=0.04, seed=1)) == pytest.approx(-1.84, abs=0.05)
    offset = estimate_dataset_offset([_ground_scene(1.84, seed=s) for s in range(3)], "ransac")
    assert offset[:2] == [0.0, 0.0] and offset[2] == pytest.approx(1.84, abs=0.05)
    with pytest.raises(ValueError, match="no scans"):
        estimate_dataset_offset([], "ransac")


def _kitti_points(relative: str, columns: int = 4) -> np.ndarray:
    return np.fromfile(realdata_path(relative), dtype=np.float32).reshape(-1, columns)


def test_ransac_finds_the_road_of_real_scans():
    points = _kitti_points("spvnas/assets/000000.bin")
    raw = np.fromfile(realdata_path("spvnas/assets/000000.label"), dtype=np.uint32) & 0xFFFF
    road = np.median(points[raw == 40, 2])  # SemanticKITTI raw id 40 = road
    assert road == pytest.approx(-1.77, abs=0.01)
    assert ground_height_ransac(points) == pytest.approx(road, abs=0.05)
    # Unlabelled real scans: the ground lies at the sensor's mounting height below it.
    for frame in ("000000", "000001", "000002"):
        kitti = _kitti_points(f"kitti_object_vis/data/object/training/velodyne/{frame}.bin")
        assert ground_height_ransac(kitti) == pytest.approx(-dataset_info("semantickitti").origin_height, abs=0.1), frame
    nus = _kitti_points("mmdetection3d/demo/data/nuscenes/n015-2018-07-24-11-22-45+0800__LIDAR_TOP__1532402927647951.pcd.bin", 5)
    assert ground_height_ransac(nus) == pytest.approx(-dataset_info("nuscenes").origin_height, abs=0.1)


def test_percentile_estimator_is_refused():
    points = _kitti_points("spvnas/assets/000000.bin")
    with pytest.raises(ValueError, match="'percentile' ground estimator was removed.*use 'ransac'"):
        scan_ground_height(points, "percentile")
    with pytest.raises(ValueError, match="removed"):
        estimate_dataset_offset([points], "percentile")
    with pytest.raises(ConfigError, match="data.ground_alignment.mode' expects one of none, sensor_height, ransac"):
        load_config("m3net-data", ["data.ground_alignment.mode=percentile"])
    with pytest.raises(ConfigError, match="unknown config key 'data.ground_alignment.percentile'"):
        load_config("m3net-data", ["data.ground_alignment.percentile=2"])


def test_a_dataset_without_training_statistics_is_aligned_on_its_own():
    """What open-vocabulary prediction of a held-out sensor uses: its own height for sensor_height, a
    per-scan estimate for the estimated modes (there are no training scans of it to average)."""
    from m3net.engine.data_setup import scan_ground_alignment

    def ground(**section):
        return {"ground_alignment": section}

    assert scan_ground_alignment(ground(mode="none"), "semanticposs") == (None, None)
    assert scan_ground_alignment({}, "semanticposs") == (None, None)
    height = dataset_info("semanticposs").origin_height
    assert scan_ground_alignment(ground(mode="sensor_height"), "semanticposs") == ([0.0, 0.0, height], None)
    assert scan_ground_alignment(ground(mode="sensor_height", sensor_height={"semanticposs": 2.5}), "semanticposs") \
        == ([0.0, 0.0, 2.5], None)
    assert scan_ground_alignment(ground(mode="ransac", scope="dataset"), "waymo") == (None, "ransac")
    with pytest.raises(ValueError, match="'percentile' ground estimator was removed"):
        scan_ground_alignment(ground(mode="percentile"), "waymo")
