"""Readers on the real fixtures (tests/data/realdata, see tests/data/README.md) and on malformed files."""
from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

import m3net  # noqa: F401
from m3net.data.datasets import DATASET_INFO, DATASETS, build_dataset
from m3net.data.datasets.common import read_points_bin
from m3net.data.datasets.waymo import camera_calibrations_from_tfrecord, waymo_lidar2img
from m3net.data.labels import load_labelmaps
from m3net.data.scan import DataFormatError
from m3net.data.synthetic.writers import matrix_to_quaternion
from m3net.ops.projection import project_points

from conftest import realdata_path


def _link(src: Path, dst: Path) -> None:
    dst.parent.mkdir(parents=True, exist_ok=True)
    os.symlink(src.resolve(), dst)


def test_registry_and_info():
    assert {"semantickitti", "nuscenes", "waymo", "semanticposs", "rellis3d", "semanticstf", "synlidar", "daps3d"} <= set(DATASETS)
    assert DATASET_INFO["semantickitti"].voxel_size == 0.05 and DATASET_INFO["nuscenes"].voxel_size == 0.1
    with pytest.raises(KeyError, match="unknown dataset"):
        build_dataset("kitti360", ".", "train")


def test_semantickitti_tiny_matches_mmdet3d_assertions():
    ds = build_dataset("semantickitti", realdata_path("mmdetection3d/tests/data/semantickitti"), "train")
    assert len(ds) == 1
    scan = ds[0]
    assert scan.points.shape == (50, 3) and scan.features.shape == (50, 1) and scan.points.dtype == np.float32
    # mmdet3d's test asserts this mask (its ignore id is 19; ours is -1, same 0-based ids otherwise).
    mmdet = "12 12 12 14 14 12 19 12 14 12 12 14 15 19 14 12 12 12 12 19 12 12 12 12 12 14 12 15 12 14 14 17 12 14 14 14 15 14 12 12 14 12 17 14 12 14 12 14 14 12"
    expected = np.array([int(x) for x in mmdet.split()])
    expected[expected == 19] = -1
    assert scan.semantic.tolist() == expected.tolist()
    assert (scan.instance == 0).all()
    assert scan.dataset == "semantickitti" and scan.frame_id == "00/000000" and scan.source.endswith("000000.bin")
    assert build_dataset("semantickitti", realdata_path("mmdetection3d/tests/data/semantickitti"), "val").__len__() == 0


def test_semantickitti_full_scan_moving_classes_and_instances(tmp_path):
    seq = tmp_path / "sequences" / "00"
    _link(realdata_path("spvnas/assets/000000.bin"), seq / "velodyne/000000.bin")
    _link(realdata_path("spvnas/assets/000000.label"), seq / "labels/000000.label")
    scan = build_dataset("semantickitti", tmp_path, "train")[0]
    assert scan.points.shape == (123_389, 3)
    assert 0.0 <= scan.features.min() and scan.features.max() <= 1.0
    kitti = load_labelmaps(["semantickitti"])["semantickitti"]
    counts = np.bincount(scan.semantic[scan.semantic >= 0], minlength=19)
    names = kitti.class_names
    # MANIFEST raw histogram: car 544 + moving-car 990; person 23 + moving-person 138.
    assert counts[names.index("car")] == 544 + 990
    assert counts[names.index("person")] == 23 + 138
    assert counts[names.index("road")] == 20975
    assert (scan.semantic == -1).sum() == 4458 + 5 + 809 + 1652  # unlabeled, outlier, other-structure, other-object
    # 14 (semantic, instance) pairs with instance > 0, all things; ids unique per frame.
    assert scan.instance.max() == 14 and (scan.instance > 0).sum() == 1712
    assert len(np.unique(scan.instance[scan.instance > 0])) == 14


def test_kitti_object_reader_projection():
    ds = build_dataset("kitti_object", realdata_path("kitti_object_vis/data/object"), "training", load_images=True)
    assert len(ds) == 3
    scan = ds[0]
    cam = scan.cameras[0]
    assert cam.image.shape == (370, 1224, 3) and cam.image_hw == (370, 1224)
    pairs = project_points(torch.from_numpy(scan.points), torch.from_numpy(scan.lidar2img_stack()), scan.image_hw_stack().tolist())
    assert pairs.point_index.numel() == 20_285
    assert ds[1].cameras[0].image_hw == (375, 1242)


def _write_nuscenes_demo(root: Path, cam_height: int = 900) -> dict:
    """Tables for the real demo sample; the camera's ego pose is solved from the pkl's lidar2cam."""
    calib = json.loads(realdata_path("derived/calibration.json").read_text())["mmdetection3d/demo/data/nuscenes"]
    cam = calib["cameras"]["CAM_FRONT"]
    lidar2ego, ego2global = np.asarray(calib["lidar2ego"]), np.asarray(calib["ego2global"])
    cam2ego, lidar2cam = np.asarray(cam["cam2ego"]), np.asarray(cam["lidar2cam"])
    cam_ego2global = ego2global @ lidar2ego @ np.linalg.inv(lidar2cam) @ np.linalg.inv(cam2ego)
    u, _, vt = np.linalg.svd(cam_ego2global[:3, :3])  # re-orthonormalise the float32 round trip
    cam_ego2global[:3, :3] = u @ vt

    def rigid(token, m, **extra):
        return {"token": token, "rotation": matrix_to_quaternion(m[:3, :3]), "translation": m[:3, 3].tolist(), **extra}

    lidar_file = "samples/LIDAR_TOP/" + calib["lidar_path"]
    cam_file = "samples/CAM_FRONT/" + cam["img_path"]
    _link(realdata_path("mmdetection3d/demo/data/nuscenes/" + calib["lidar_path"]), root / lidar_file)
    _link(realdata_path("mmdetection3d/demo/data/nuscenes/" + cam["img_path"]), root / cam_file)
    tables = {
        "scene": [{"token": "sc", "name": "scene-0061", "log_token": "lg"}],
        "sample": [{"token": "s0", "timestamp": 0, "scene_token": "sc"}],
        "sensor": [{"token": "sl", "channel": "LIDAR_TOP", "modality": "lidar"},
                   {"token": "sf", "channel": "CAM_FRONT", "modality": "camera"}],
        "calibrated_sensor": [rigid("cl", lidar2ego, sensor_token="sl", camera_intrinsic=[]),
                              rigid("cf", cam2ego, sensor_token="sf", camera_intrinsic=cam["cam2img"])],
        "ego_pose": [rigid("el", ego2global), rigid("ef", cam_ego2global)],
        "sample_data": [
            {"token": "lidar0", "sample_token": "s0", "ego_pose_token": "el", "calibrated_sensor_token": "cl",
             "timestamp": 1, "is_key_frame": True, "filename": lidar_file, "height": 0, "width": 0},
            {"token": "cam0", "sample_token": "s0", "ego_pose_token": "ef", "calibrated_sensor_token": "cf",
             "timestamp": 0, "is_key_frame": True, "filename": cam_file, "height": cam_height, "width": 1600},
        ],
    }
    (root / "v1.0-mini").mkdir(parents=True)
    for name, rows in tables.items():
        (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))
    return tables


def test_nuscenes_reader_full_chain_on_demo_sample(tmp_path):
    _write_nuscenes_demo(tmp_path)
    ds = build_dataset("nuscenes", tmp_path, "train", load_images=True)  # v1.0-mini only: mini_train
    assert len(ds) == 1
    scan = ds[0]
    assert scan.points.shape == (34_688, 3) and scan.semantic is None
    assert scan.cameras[0].name == "CAM_FRONT" and scan.cameras[0].image.shape == (900, 1600, 3)
    pairs = project_points(torch.from_numpy(scan.points), torch.from_numpy(scan.lidar2img_stack()), scan.image_hw_stack())
    assert pairs.point_index.numel() == 3_067  # MANIFEST column A: needs the ego-motion chain


def test_nuscenes_lidarseg_and_panoptic(tmp_path):
    _write_nuscenes_demo(tmp_path)
    n = 34_688
    rng = np.random.default_rng(0)
    raw = rng.integers(0, 32, n).astype(np.uint8)
    inst = rng.integers(1, 50, n)  # the reader keeps instance ids of thing classes only
    (tmp_path / "lidarseg/v1.0-mini").mkdir(parents=True)
    raw.tofile(tmp_path / "lidarseg/v1.0-mini/lidar0_lidarseg.bin")
    table = tmp_path / "v1.0-mini"
    (table / "lidarseg.json").write_text(json.dumps([{"token": "l", "sample_data_token": "lidar0",
                                                      "filename": "lidarseg/v1.0-mini/lidar0_lidarseg.bin"}]))
    # category.json with a different order than the shipped table: mapping must follow the names.
    names = load_labelmaps(["nuscenes"])["nuscenes"].raw_classes
    order = list(range(32))[::-1]
    (table / "category.json").write_text(json.dumps([{"token": str(i), "name": names[j], "index": i}
                                                     for i, j in enumerate(order)]))
    nus = load_labelmaps(["nuscenes"])["nuscenes"]
    scan = build_dataset("nuscenes", tmp_path, "mini_train")[0]
    assert scan.semantic.tolist() == nus.lut[np.array(order)[raw]].tolist()
    (tmp_path / "panoptic/v1.0-mini").mkdir(parents=True)
    np.savez(tmp_path / "panoptic/v1.0-mini/lidar0_panoptic.npz", data=(raw.astype(np.uint16) * 1000 + inst).astype(np.uint16))
    (table / "panoptic.json").write_text(json.dumps([{"token": "p", "sample_data_token": "lidar0",
                                                      "filename": "panoptic/v1.0-mini/lidar0_panoptic.npz"}]))
    scan = build_dataset("nuscenes", tmp_path, "mini_train")[0]
    assert scan.semantic.tolist() == nus.lut[np.array(order)[raw]].tolist()
    things = nus.thing_mask[np.clip(scan.semantic, 0, None)] & (scan.semantic >= 0)
    assert (scan.instance[~things] == 0).all() and (scan.instance[things] > 0).all()


def test_waymo_camera_calibration_from_tfrecord():
    cams = camera_calibrations_from_tfrecord(realdata_path("mmdetection3d/tests/data/waymo/waymo_format/validation/val.tfrecord"))
    assert [c["name"] for c in cams] == ["FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT"]
    assert abs(cams[0]["intrinsic"][0] - 2070.548) < 1e-3 and (cams[0]["width"], cams[0]["height"]) == (1920, 1280)
    assert [(c["width"], c["height"]) for c in cams[3:]] == [(1920, 886)] * 2
    # Our vehicle->camera rotation agrees with mmdet3d's CAM_FRONT lidar2cam of another Waymo vehicle.
    calib = json.loads(realdata_path("derived/calibration.json").read_text())
    mmdet = np.asarray(calib["mmdetection3d/tests/data/waymo/kitti_format"]["0000000.bin"]["CAM_FRONT"]["lidar2cam"])
    intr = np.diag([cams[0]["intrinsic"][0], cams[0]["intrinsic"][1], 1.0, 1.0])
    intr[0, 2], intr[1, 2] = cams[0]["intrinsic"][2], cams[0]["intrinsic"][3]
    ours = np.linalg.inv(intr) @ waymo_lidar2img(cams[0]["intrinsic"], cams[0]["extrinsic"])
    assert np.abs(ours[:3, :3] - mmdet[:3, :3]).max() < 0.05


def test_waymo_kitti_format_bin_columns():
    points = read_points_bin(realdata_path("mmdetection3d/tests/data/waymo/kitti_format/training/velodyne/0000000.bin"), 6)
    assert points.shape == (800, 6)


# -- malformed files ------------------------------------------------------------------------------

def _kitti_frame(root: Path, n=100, labels=None, calib=True, image_hw=None):
    seq = root / "sequences" / "00"
    (seq / "velodyne").mkdir(parents=True, exist_ok=True)
    (seq / "labels").mkdir(parents=True, exist_ok=True)
    pts = np.random.default_rng(0).normal(size=(n, 4)).astype(np.float32)
    pts[:, 3] = np.abs(pts[:, 3]) % 1
    pts.tofile(seq / "velodyne" / "000000.bin")
    (np.full(n, 40, np.uint32) if labels is None else labels).tofile(seq / "labels" / "000000.label")
    if image_hw is not None:
        from PIL import Image

        (seq / "image_2").mkdir(exist_ok=True)
        Image.fromarray(np.zeros((*image_hw, 3), np.uint8)).save(seq / "image_2" / "000000.png")
        if calib:
            row = " ".join(["1"] * 12)
            (seq / "calib.txt").write_text(f"P2: {row}\nTr: {row}\n")
    return seq


def _read(root):
    return build_dataset("semantickitti", root, "train")[0]


def test_bad_truncated_bin(tmp_path):
    seq = _kitti_frame(tmp_path)
    path = seq / "velodyne" / "000000.bin"
    path.write_bytes(path.read_bytes()[:-6])
    with pytest.raises(DataFormatError, match=r"000000\.bin.*truncated"):
        _read(tmp_path)


def test_bad_label_count(tmp_path):
    _kitti_frame(tmp_path, labels=np.full(99, 40, np.uint32))
    with pytest.raises(DataFormatError, match=r"000000\.label: 99 labels but the point cloud has 100"):
        _read(tmp_path)


def test_unknown_and_garbage_label_ids(tmp_path):
    labels = np.full(100, 40, np.uint32)
    labels[:3] = [21, 100, 259]  # Robo3D fog id, unlisted id, moving-other-vehicle
    _kitti_frame(tmp_path, labels=labels)
    assert _read(tmp_path).semantic[:4].tolist() == [-1, -1, 4, 8]
    labels[5] = 0xFFFF  # lower 16 bits far outside any SemanticKITTI id
    _kitti_frame(tmp_path, labels=labels)
    with pytest.raises(DataFormatError, match=r"000000\.label.*raw-id range"):
        _read(tmp_path)


def test_nan_points(tmp_path):
    seq = _kitti_frame(tmp_path)
    pts = np.fromfile(seq / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)
    pts[7, 1] = np.nan
    pts.tofile(seq / "velodyne" / "000000.bin")
    with pytest.raises(DataFormatError, match=r"000000\.bin: 1 points have NaN"):
        _read(tmp_path)


def test_missing_calibration(tmp_path):
    _kitti_frame(tmp_path, image_hw=(20, 30), calib=False)
    with pytest.raises(DataFormatError, match=r"calib\.txt: missing calibration"):
        _read(tmp_path)
    _kitti_frame(tmp_path, image_hw=(20, 30))
    (tmp_path / "sequences/00/calib.txt").write_text("P2: 1 2 3\n")
    with pytest.raises(DataFormatError, match="'P2' has 3 numbers"):
        _read(tmp_path)


def test_image_size_mismatch(tmp_path):
    _write_nuscenes_demo(tmp_path, cam_height=901)
    with pytest.raises(DataFormatError, match=r"CAM_FRONT.*900x1600 .* 901x1600"):
        build_dataset("nuscenes", tmp_path, "mini_train")[0]


def _waymo_frame(root: Path, n=50):
    frame = root / "training" / "segment-x" / "123"
    frame.mkdir(parents=True)
    np.save(frame / "coord.npy", np.random.default_rng(0).normal(size=(n, 3)).astype(np.float32))
    np.save(frame / "strength.npy", np.full((n, 1), 0.5, np.float32))
    np.save(frame / "segment.npy", np.arange(n, dtype=np.int32) % 23 - 1)
    np.save(frame / "pose.npy", np.eye(4, dtype=np.float32))
    return frame


def test_waymo_reader_and_untrusted_pickles(tmp_path):
    frame = _waymo_frame(tmp_path)
    scan = build_dataset("waymo", tmp_path, "train")[0]
    assert scan.semantic.tolist() == (np.arange(50) % 23 - 1).tolist()  # segment.npy is already raw-1
    np.save(frame / "segment.npy", np.array([object()] * 50, dtype=object), allow_pickle=True)
    with pytest.raises(DataFormatError, match=r"segment\.npy: cannot load without unpickling"):
        build_dataset("waymo", tmp_path, "train")[0]
    np.save(frame / "segment.npy", np.full(50, 30, np.int32))
    with pytest.raises(DataFormatError, match="raw-id range"):
        build_dataset("waymo", tmp_path, "train")[0]


def test_transfer_datasets_read(tmp_path):
    rng = np.random.default_rng(0)
    n = 64
    pts = rng.normal(size=(n, 5)).astype(np.float32)
    pts[:, 3] = 200.0
    stf = tmp_path / "stf" / "val"
    (stf / "velodyne").mkdir(parents=True)
    (stf / "labels").mkdir(parents=True)
    pts.tofile(stf / "velodyne" / "a.bin")
    np.arange(n, dtype=np.int32).__mod__(21).astype(np.int32).tofile(stf / "labels" / "a.label")
    scan = build_dataset("semanticstf", tmp_path / "stf", "val")[0]
    assert scan.semantic.max() == 18 and (scan.semantic[np.arange(n) % 21 == 20] == -1).all()
    assert np.allclose(scan.features, 200.0 / 255.0)

    for name, seq_dir, split in (("semanticposs", "sequences/02", "val"), ("synlidar", "sequences/05", "train"),
                                 ("daps3d", "s1", "all")):
        root = tmp_path / name
        velodyne = "clouds" if name == "daps3d" else "velodyne"
        (root / seq_dir / velodyne).mkdir(parents=True)
        (root / seq_dir / "labels").mkdir(parents=True)
        pts[:, :4].copy().tofile(root / seq_dir / velodyne / "000000.bin")
        raw = sorted(load_labelmaps([name])[name].learning_map)
        np.resize(np.array(raw, np.uint32), n).tofile(root / seq_dir / "labels" / "000000.label")
        scan = build_dataset(name, root, split)[0]
        assert scan.dataset == name and scan.semantic.shape == (n,) and scan.cameras == []

    rellis = tmp_path / "rellis"
    (rellis / "00000/os1_cloud_node_kitti_bin").mkdir(parents=True)
    (rellis / "00000/os1_cloud_node_semantickitti_label_id").mkdir(parents=True)
    pts[:, :4].copy().tofile(rellis / "00000/os1_cloud_node_kitti_bin/000000.bin")
    np.full(n, 3, np.uint32).tofile(rellis / "00000/os1_cloud_node_semantickitti_label_id/000000.label")
    (rellis / "pt_train.lst").write_text("00000/os1_cloud_node_kitti_bin/000000.bin 00000/os1_cloud_node_semantickitti_label_id/000000.label\n")
    assert (build_dataset("rellis3d", rellis, "train")[0].semantic == 0).all()  # grass


def test_nuscenes_without_camera_files_uses_table_sizes(tmp_path):
    """LiDAR-only download: camera blobs absent, sizes come from sample_data.json."""
    _write_nuscenes_demo(tmp_path)
    jpgs = list(tmp_path.rglob("*.jpg"))
    assert jpgs
    for jpg in jpgs:
        jpg.unlink()
    scan = build_dataset("nuscenes", tmp_path, "mini_train")[0]
    assert scan.cameras and all(cam.image is None and cam.image_hw == (900, 1600) for cam in scan.cameras)
    with pytest.raises(DataFormatError, match=r"CAM_FRONT__\d+\.jpg: missing camera image"):
        build_dataset("nuscenes", tmp_path, "mini_train", load_images=True)[0]


# -- empty scans ----------------------------------------------------------------------------------

def test_empty_scan_is_an_error_naming_the_file(tmp_path):
    """A 0-byte .bin + .label (an interrupted download) stops the run with the file's name.

    Training and m3net-predict both read through the reader / Scan.validate, so neither gets a
    nameless reshape error later; a frame is never dropped silently (the split stays complete)."""
    seq = _kitti_frame(tmp_path)
    (seq / "velodyne" / "000000.bin").write_bytes(b"")
    (seq / "labels" / "000000.label").write_bytes(b"")
    dataset = build_dataset("semantickitti", tmp_path, "train")
    with pytest.raises(DataFormatError, match=r"velodyne/000000\.bin: empty scan: the file holds 0 points"):
        dataset[0]
    # A training run reads in DataLoader workers: the error keeps its type and the file name.
    loader = torch.utils.data.DataLoader(dataset, batch_size=1, num_workers=1, collate_fn=list)
    with pytest.raises(DataFormatError, match=r"velodyne/000000\.bin: empty scan"):
        next(iter(loader))


def test_empty_scan_in_other_layouts(tmp_path):
    frame = _waymo_frame(tmp_path / "waymo")
    np.save(frame / "coord.npy", np.zeros((0, 3), np.float32))  # a valid .npy header with no rows
    with pytest.raises(DataFormatError, match=r"coord\.npy: empty scan"):
        build_dataset("waymo", tmp_path / "waymo", "train")[0]
    _write_nuscenes_demo(tmp_path / "nus")
    lidar = next((tmp_path / "nus/samples/LIDAR_TOP").iterdir())
    lidar.unlink()
    lidar.write_bytes(b"")
    with pytest.raises(DataFormatError, match=r"LIDAR_TOP__\d+\.pcd\.bin: empty scan"):
        build_dataset("nuscenes", tmp_path / "nus", "mini_train")[0]
    # Scan.validate is the last line for every reader (and for m3net-predict's single files).
    from m3net.data.scan import Scan

    scan = Scan(np.zeros((0, 3), np.float32), np.zeros((0, 1), np.float32), None, None, "semantickitti", source="x.bin")
    with pytest.raises(DataFormatError, match=r"^x\.bin: empty scan"):
        scan.validate()


# -- every reader error names the file --------------------------------------------------------------

def _nuscenes_tables(root: Path) -> dict:
    return {p.stem: json.loads(p.read_text()) for p in (root / "v1.0-mini").glob("*.json")}


def _rewrite_tables(root: Path, tables: dict) -> None:
    for name, rows in tables.items():
        (root / "v1.0-mini" / f"{name}.json").write_text(json.dumps(rows))


# Fields the reader does not need: deleting them leaves a readable frame.
NUSCENES_UNUSED_FIELDS = {
    ("scene", "log_token"),  # logs are not read
    ("sensor", "modality"),  # the channel name decides
    ("sample_data", "height"),  # no table size: the image header gives it
}


def _nuscenes_field_cases():
    tables = {
        "scene": ["token", "name", "log_token"], "sample": ["token", "timestamp", "scene_token"],
        "sensor": ["token", "channel", "modality"],
        "calibrated_sensor": ["token", "rotation", "translation", "sensor_token", "camera_intrinsic"],
        "ego_pose": ["token", "rotation", "translation"],
        "sample_data": ["token", "sample_token", "ego_pose_token", "calibrated_sensor_token", "timestamp",
                        "filename", "height", "width"],
    }
    return [(table, field) for table, fields in tables.items() for field in fields]


@pytest.mark.parametrize("table,field", _nuscenes_field_cases())
def test_nuscenes_missing_field_names_the_table(tmp_path, table, field):
    _write_nuscenes_demo(tmp_path)
    tables = _nuscenes_tables(tmp_path)
    # Remove the field from every record of the table (camera_intrinsic: from the camera's; the LiDAR has none).
    for row in tables[table]:
        if not (field == "camera_intrinsic" and row["token"] == "cl"):
            row.pop(field)
    _rewrite_tables(tmp_path, tables)

    def read():
        return build_dataset("nuscenes", tmp_path, "mini_train", load_images=True)[0]

    if (table, field) in NUSCENES_UNUSED_FIELDS:
        assert read().points.shape == (34_688, 3)
        return
    with pytest.raises(DataFormatError, match=rf"v1\.0-mini/{table}\.json: .*{field}"):
        read()


@pytest.mark.parametrize("table,field,target", [
    ("sample_data", "calibrated_sensor_token", "calibrated_sensor"), ("sample_data", "ego_pose_token", "ego_pose"),
    ("sample_data", "sample_token", "sample"), ("calibrated_sensor", "sensor_token", "sensor"),
    ("sample", "scene_token", "scene"),
])
def test_nuscenes_dangling_token_names_both_tables(tmp_path, table, field, target):
    _write_nuscenes_demo(tmp_path)
    tables = _nuscenes_tables(tmp_path)
    tables[table][0][field] = "no-such-token"
    _rewrite_tables(tmp_path, tables)
    with pytest.raises(DataFormatError, match=rf"{table}\.json: record .*: {field} 'no-such-token' matches no record of {target}\.json"):
        build_dataset("nuscenes", tmp_path, "mini_train")[0]


@pytest.mark.parametrize("mutation,match", [
    (lambda t: t["ego_pose"][0].update(rotation=[0, 0, 0, 0]), r"ego_pose\.json: record 'el': rotation must be a non-zero quaternion"),
    (lambda t: t["calibrated_sensor"][0].update(translation=[1, 2]), r"calibrated_sensor\.json: record 'cl': rotation .* translation 3 numbers"),
    (lambda t: t["calibrated_sensor"][1].update(camera_intrinsic=[[1, 0], [0, 1]]), r"calibrated_sensor\.json: record 'cf' \(camera .*CAM_FRONT.*\): camera_intrinsic must be 3x3 numbers"),
    (lambda t: t["sample_data"][1].update(width="wide"), r"sample_data\.json: record 'cam0': height/width must be integers"),
    (lambda t: t.update(sample={"token": "s0"}), r"sample\.json: a nuScenes table is a JSON list of records, got dict"),
    (lambda t: t.update(category=[{"token": "c", "name": "noise", "index": "zero"}]), r"category\.json: category 'index' must be an integer"),
])
def test_nuscenes_malformed_records(tmp_path, mutation, match):
    assert_nuscenes_tables_refused(tmp_path, mutation, match)


def assert_nuscenes_tables_refused(root, mutation, match):
    """The demo nuScenes tables with ``mutation`` applied fail to read with ``match``."""
    _write_nuscenes_demo(root)
    tables = _nuscenes_tables(root)
    mutation(tables)
    _rewrite_tables(root, tables)
    with pytest.raises(DataFormatError, match=match):
        build_dataset("nuscenes", root, "mini_train")[0]


class _Tripwire:
    """Unpickling this touches a file: proof that a reader unpickled data."""

    def __init__(self, sentinel: Path):
        self.sentinel = sentinel

    def __reduce__(self):
        return (Path.touch, (self.sentinel,))


def test_pickled_panoptic_npz_is_refused_without_unpickling(tmp_path):
    _write_nuscenes_demo(tmp_path)
    sentinel = tmp_path / "unpickled"
    (tmp_path / "panoptic/v1.0-mini").mkdir(parents=True)
    np.savez(tmp_path / "panoptic/v1.0-mini/lidar0_panoptic.npz", data=np.array([_Tripwire(sentinel)] * 3, dtype=object))
    (tmp_path / "v1.0-mini/panoptic.json").write_text(json.dumps([{"token": "p", "sample_data_token": "lidar0",
                                                                    "filename": "panoptic/v1.0-mini/lidar0_panoptic.npz"}]))
    with pytest.raises(DataFormatError, match=r"lidar0_panoptic\.npz: array 'data': cannot load without unpickling"):
        build_dataset("nuscenes", tmp_path, "mini_train")[0]
    assert not sentinel.exists()
    np.savez(tmp_path / "panoptic/v1.0-mini/lidar0_panoptic.npz", labels=np.zeros(34_688, np.uint16))
    with pytest.raises(DataFormatError, match=r"lidar0_panoptic\.npz: \.npz has no 'data' array \(it has \['labels'\]\)"):
        build_dataset("nuscenes", tmp_path, "mini_train")[0]


def _npy_with_header(path: Path, shape) -> None:
    """A .npy whose header claims ``shape`` (a hostile size) over a few bytes of data."""
    with open(path, "wb") as handle:
        np.lib.format.write_array_header_1_0(handle, {"descr": "<f4", "fortran_order": False, "shape": shape})
        handle.write(bytes(64))


@pytest.mark.parametrize("name,write,match", [
    ("coord.npy", lambda p: p.write_bytes(b""), r"coord\.npy: not a \.npy file \(no NumPy header\); the file is empty"),
    ("strength.npy", lambda p: p.write_bytes(b""), r"strength\.npy: not a \.npy file"),
    ("strength.npy", lambda p: np.save(p, np.full((49, 1), 0.5, np.float32)), r"strength\.npy: shape \(49, 1\) but coord\.npy has 50 points"),
    ("strength.npy", lambda p: np.save(p, np.full((50, 3), 0.5, np.float32)), r"strength\.npy: shape \(50, 3\)"),
    ("strength.npy", lambda p: np.save(p, np.full((50, 1), np.nan, np.float32)), r"strength\.npy: intensity contains NaN"),
    ("pose.npy", lambda p: np.save(p, np.eye(3, dtype=np.float32)), r"pose\.npy: expected a finite 4x4 .* got shape \(3, 3\)"),
    ("segment.npy", lambda p: np.save(p, np.zeros(50, np.float32)), r"segment\.npy: expected a numeric array \(dtype kind in 'iu'\), got dtype float32"),
    ("segment.npy", lambda p: np.save(p, np.zeros(49, np.int32)), r"segment\.npy: shape \(49,\) but coord\.npy has 50 points"),
    ("instance.npy", lambda p: np.save(p, np.zeros((50, 2), np.int32)), r"instance\.npy: shape \(50, 2\) but coord\.npy has 50 points"),
    ("coord.npy", lambda p: np.save(p, np.array(["a"] * 50)), r"coord\.npy: expected a numeric array \(dtype kind in 'f'\), got dtype <U1"),
    ("coord.npy", lambda p: p.write_bytes(p.read_bytes()[:-100]), r"coord\.npy: truncated: the header says shape \(50, 3\) \(600 B\) but 500 B follow"),
    ("coord.npy", lambda p: _npy_with_header(p, (10**12, 3)), r"coord\.npy: truncated: the header says shape \(1000000000000, 3\)"),
])
def test_waymo_malformed_arrays(tmp_path, name, write, match):
    frame = _waymo_frame(tmp_path)
    np.save(frame / "instance.npy", np.zeros(50, np.int32))
    write(frame / name)
    with pytest.raises(DataFormatError, match=match):
        build_dataset("waymo", tmp_path, "train")[0]


# -- table-driven fuzzing: every file of every reader, missing / empty / truncated / garbage --------

def _replace(path: Path, data: bytes) -> None:
    path.unlink()  # never write through a symlink into the shipped fixtures
    path.write_bytes(data)


def _truncate(path: Path) -> None:
    data = path.read_bytes()
    _replace(path, data[: len(data) * 2 // 3])


CORRUPTIONS = {
    "missing": Path.unlink,
    "empty": lambda p: _replace(p, b""),
    "truncated": _truncate,
    "html": lambda p: _replace(p, b"<html><body><h1>404 Not Found</h1></body></html>\n"),  # a saved error page
    "random": lambda p: _replace(p, np.random.default_rng(0).bytes(1001)),
}
UNLISTED = "unlisted"  # the file is how frames are found: without it there is no frame to read
OK = "ok"  # a legitimate layout (no labels / no camera): the frame reads


def _noise_png(path: Path, hw=(24, 32)) -> None:
    from PIL import Image

    path.parent.mkdir(parents=True, exist_ok=True)
    Image.fromarray(np.random.default_rng(1).integers(0, 255, (*hw, 3), dtype=np.uint8)).save(path)


def _fuzz_semantickitti(root: Path):
    seq = _kitti_frame(root, image_hw=(24, 32))
    _noise_png(seq / "image_2" / "000000.png")
    # a missing .label beside a labels/ folder is an error (its points would count as unlabelled)
    files = {"velodyne/000000.bin": {"missing": UNLISTED}, "labels/000000.label": {},
             "image_2/000000.png": {}, "calib.txt": {}}
    return (lambda: build_dataset("semantickitti", root, "train", load_images=True)[0]), \
        {seq / rel: outcome for rel, outcome in files.items()}


def _fuzz_kitti_object(root: Path):
    split = root / "training"
    (split / "velodyne").mkdir(parents=True)
    (split / "calib").mkdir()
    np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32).tofile(split / "velodyne/000000.bin")
    shutil.copyfile(realdata_path("kitti_object_vis/data/object/training/calib/000000.txt"), split / "calib/000000.txt")
    _noise_png(split / "image_2/000000.png")
    return (lambda: build_dataset("kitti_object", root, "training", load_images=True)[0]), \
        {split / "velodyne/000000.bin": {"missing": UNLISTED}, split / "calib/000000.txt": {}, split / "image_2/000000.png": {}}


def _fuzz_semanticstf(root: Path):
    for sub in ("velodyne", "labels"):
        (root / "val" / sub).mkdir(parents=True)
    np.random.default_rng(0).normal(size=(100, 5)).astype(np.float32).tofile(root / "val/velodyne/a.bin")
    (np.arange(100, dtype=np.int32) % 20).tofile(root / "val/labels/a.label")
    return (lambda: build_dataset("semanticstf", root, "val")[0]), \
        {root / "val/velodyne/a.bin": {"missing": UNLISTED}, root / "val/labels/a.label": {}}


def _fuzz_rellis3d(root: Path):
    bin_path = root / "00000/os1_cloud_node_kitti_bin/000000.bin"
    label_path = root / "00000/os1_cloud_node_semantickitti_label_id/000000.label"
    bin_path.parent.mkdir(parents=True)
    label_path.parent.mkdir(parents=True)
    np.random.default_rng(0).normal(size=(100, 4)).astype(np.float32).tofile(bin_path)
    np.full(100, 3, np.uint32).tofile(label_path)
    (root / "pt_train.lst").write_text(f"{bin_path.relative_to(root)} {label_path.relative_to(root)}\n")
    # A missing split list is a missing layout piece (FileNotFoundError, as a missing root), an empty one
    # lists no frame; cut at 2/3 the line loses only the label column, which the reader does not use.
    split_list = {"missing": FileNotFoundError, "empty": UNLISTED, "truncated": OK}
    return (lambda: build_dataset("rellis3d", root, "train")[0]), \
        {root / "pt_train.lst": split_list, bin_path: {}, label_path: {}}


def _fuzz_nuscenes(root: Path, labels: str):
    _write_nuscenes_demo(root)
    table = root / "v1.0-mini"
    files = {table / f"{name}.json": {} for name in ("scene", "sample", "sensor", "calibrated_sensor", "ego_pose", "sample_data")}
    files[next((root / "samples/LIDAR_TOP").iterdir())] = {}
    files[next((root / "samples/CAM_FRONT").iterdir())] = {}
    files[table / "category.json"] = {"missing": OK}  # optional: the shipped category order is used
    names = load_labelmaps(["nuscenes"])["nuscenes"].raw_classes
    (table / "category.json").write_text(json.dumps([{"token": str(i), "name": names[i], "index": i} for i in range(32)]))
    raw = np.random.default_rng(0).integers(0, 32, 34_688)
    if labels == "lidarseg":
        label_file = root / "lidarseg/v1.0-mini/lidar0_lidarseg.bin"
        label_file.parent.mkdir(parents=True)
        raw.astype(np.uint8).tofile(label_file)
    else:
        label_file = root / "panoptic/v1.0-mini/lidar0_panoptic.npz"
        label_file.parent.mkdir(parents=True)
        np.savez_compressed(label_file, data=(raw * 1000 + 1).astype(np.uint16))
    (table / f"{labels}.json").write_text(json.dumps([{"token": "l", "sample_data_token": "lidar0",
                                                      "filename": str(label_file.relative_to(root))}]))
    files[table / f"{labels}.json"] = {"missing": OK}  # no labels: an unlabelled (test-like) frame
    files[label_file] = {}
    return (lambda: build_dataset("nuscenes", root, "mini_train", load_images=True)[0]), files


def _fuzz_waymo(root: Path):
    frame = _waymo_frame(root)
    np.save(frame / "instance.npy", np.arange(50, dtype=np.int32))
    (frame.parent / "calib.json").write_text(json.dumps({"cameras": [{
        "name": "FRONT", "intrinsic": [20.0, 20.0, 16.0, 12.0, 0, 0, 0, 0, 0], "extrinsic": np.eye(4).tolist(),
        "width": 32, "height": 24}]}))
    _noise_png(frame / "images" / "FRONT.png")
    files = {frame / "coord.npy": {"missing": UNLISTED}, frame / "strength.npy": {}, frame / "segment.npy": {"missing": OK},
             frame / "instance.npy": {"missing": OK}, frame / "pose.npy": {"missing": OK}, frame.parent / "calib.json": {},
             frame / "images" / "FRONT.png": {}}
    return (lambda: build_dataset("waymo", root, "train", load_images=True)[0]), files


def _fuzz_waymo_tfrecord(root: Path):
    path = root / "val.tfrecord"
    root.mkdir(parents=True, exist_ok=True)
    shutil.copyfile(realdata_path("mmdetection3d/tests/data/waymo/waymo_format/validation/val.tfrecord"), path)
    return (lambda: camera_calibrations_from_tfrecord(path)), {path: {}}


FUZZ_READERS = {
    "semantickitti": _fuzz_semantickitti, "kitti_object": _fuzz_kitti_object, "semanticstf": _fuzz_semanticstf,
    "rellis3d": _fuzz_rellis3d, "nuscenes-lidarseg": lambda root: _fuzz_nuscenes(root, "lidarseg"),
    "nuscenes-panoptic": lambda root: _fuzz_nuscenes(root, "panoptic"), "waymo": _fuzz_waymo,
    "waymo-tfrecord": _fuzz_waymo_tfrecord,
}


@pytest.mark.parametrize("corruption", list(CORRUPTIONS))
@pytest.mark.parametrize("reader", list(FUZZ_READERS))
def test_fuzz_reader_files(tmp_path, reader, corruption):
    """Each file of a valid frame, corrupted alone: a DataFormatError naming that file, or a documented outcome."""
    read, files = FUZZ_READERS[reader](tmp_path / "clean")
    read()  # the clean frame reads
    problems = []
    for index in range(len(files)):
        root = tmp_path / f"case{index}"
        read, case_files = FUZZ_READERS[reader](root)
        path = list(case_files)[index]
        expected = case_files[path].get(corruption, DataFormatError)
        CORRUPTIONS[corruption](path)
        try:
            read()
        except IndexError:
            outcome = UNLISTED
        except Exception as err:  # noqa: BLE001 - the point is to see every kind of failure
            if isinstance(expected, type) and isinstance(err, expected) and path.name in str(err):
                continue
            outcome = f"{type(err).__name__}: {str(err)[:160]}"
        else:
            outcome = OK
        if outcome != expected:
            problems.append(f"{path.relative_to(root)} {corruption}: got {outcome}, expected {getattr(expected, '__name__', expected)}")
    assert not problems, "\n".join(problems)


# -- the shipped fixtures ---------------------------------------------------------------------------

def test_realdata_fixtures_match_their_provenance_table():
    """Every file under tests/data/realdata has a row in tests/data/README.md with its size and
    sha256 (and every row a file): no fixture without provenance, no silently edited fixture."""
    import hashlib
    import re

    from conftest import REALDATA

    readme = (REALDATA.parent / "README.md").read_text()
    rows = {m[0]: (int(m[1].replace(",", "")), m[2])
            for m in re.findall(r"^\| `([^`]+)` \| ([\d,]+) \| `([0-9a-f]{16})` \|", readme, flags=re.M)}
    shipped = {p.relative_to(REALDATA).as_posix(): p for p in REALDATA.rglob("*") if p.is_file()}
    assert sorted(rows) == sorted(shipped)
    for rel, path in shipped.items():
        data = path.read_bytes()
        assert (len(data), hashlib.sha256(data).hexdigest()[:16]) == rows[rel], rel
    assert not [rel for rel in shipped if rel.endswith((".pkl", ".pickle"))], "no pickles among the fixtures"


def test_missing_fixture_fails_instead_of_skipping():
    try:  # a skip would escape pytest.raises and turn this test into a skip: catch every outcome
        realdata_path("spvnas/assets/nope.bin")
    except BaseException as outcome:  # noqa: B036
        assert isinstance(outcome, pytest.fail.Exception), type(outcome)
        assert "real-data fixture 'spvnas/assets/nope.bin' is missing" in str(outcome)
    else:
        raise AssertionError("realdata_path returned a path for a missing fixture")
    with pytest.raises(ValueError, match="inside tests/data/realdata"):
        realdata_path("../../README.md")
