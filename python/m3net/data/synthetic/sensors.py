"""Sensor models of the SYNTHETIC benchmark: LiDARs and camera rigs that emulate each dataset.

All poses are in the scene frame (ego frame at the LiDAR timestamp, origin on the ground).

How close the sensors are to the real ones (checked against the real scans in tests/data/realdata;
generator version 2, see ``GENERATOR_VERSION``):

- emulated: beam count and vertical FOV (HDL-64E two blocks +2 ... -24.8 deg; HDL-32E +10.67 ...
  -30.67 deg; Waymo top +2.4 ... -17.6 deg), columns per ring (2048 / 1084 / 2650), mounting
  heights (``DatasetInfo.lidar_height``) and frames (Waymo: vehicle frame, origin on the ground),
  ranges, the nuScenes ego roof that hides most of the lowest HDL-32E beams (``vehicle.ego``
  returns < 1 m away, as in the real sweep), each dataset's intensity encoding and level (KITTI
  remission 0..1, nuScenes Velodyne reflectivity bytes with a median near 12/255, Waymo
  tanh(raw)), and each dataset's own taxonomy (``taxonomy.py``).
- not emulated: nuScenes' no-return points (the real sweep stores every missing return as a point
  near the origin, ~24 % of its 34,688 points), Waymo's four short-range LiDARs and second returns,
  per-laser intensity calibration, and any difference in the scenes themselves (every sensor sees
  the same procedural urban / suburban / highway mix, while the real datasets were recorded in
  different cities).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..datasets.info import dataset_info
from .raycast import RayGrid, cast
from .scene import FINE, Scene

__all__ = ["CAMERA_RIGS", "LIDARS", "CameraModel", "LidarModel", "LidarSweep", "camera_grid", "scan_lidar"]


def yaw_matrix(yaw: float) -> np.ndarray:
    c, s = np.cos(yaw), np.sin(yaw)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


# Optical camera axes (x right, y down, z forward) expressed in a forward-looking body frame.
_OPTICAL_IN_BODY = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


@dataclass(frozen=True)
class LidarModel:
    name: str
    inclinations_deg: tuple[float, ...]  # beam elevations, top to bottom
    columns: int  # azimuth steps per revolution
    mount: tuple[float, float, float]  # position in the scene frame
    max_range: float
    range_noise: float = 0.015  # m, 1 sigma
    dropout: float = 0.03  # random return loss
    # The ego vehicle's roof around the sensor, an axis-aligned box (x0, x1, y0, y1, z0, z1) in the
    # scene frame: rays that hit it return there and are labelled as the ego vehicle. None: the
    # sensor sees none of its own car (KITTI's and Waymo's lowest beams clear the roof).
    ego_box: tuple[float, float, float, float, float, float] | None = None


def _two_block_hdl64() -> tuple[float, ...]:
    # HDL-64E: an upper block of 32 lasers +2 ... -8.33 deg and a sparser lower block down to -24.8.
    return tuple(np.concatenate([np.linspace(2.0, -8.33, 32), np.linspace(-8.83, -24.8, 32)]).tolist())


def _waymo_top() -> tuple[float, ...]:
    # Non-uniform: dense near the horizon, sparse towards -17.6 deg.
    frac = np.linspace(0.0, 1.0, 64) ** 1.5
    return tuple((2.4 - 20.0 * frac).tolist())


def _height(dataset: str) -> float:
    # Each LiDAR sits at its dataset's mounting height (one fact, in DatasetInfo).
    return dataset_info(dataset).lidar_height


def _hdl32e() -> tuple[float, ...]:
    # HDL-32E datasheet: 32 lasers +10.67 ... -30.67 deg, 1.33 deg apart (the real nuScenes sweep in
    # tests/data/realdata has its rings' far-return elevations at -21.4, -20.1, ... +10.7 deg).
    return tuple(np.linspace(10.67, -30.67, 32).tolist())


def _nuscenes_roof(mount: tuple[float, float, float]) -> tuple[float, float, float, float, float, float]:
    # The real nuScenes sweep loses 82 / 71 / 60 / 52 / 47 / 26 / 12 / 4 % of the returns of its
    # lowest eight beams (-30.7 ... -21.3 deg) to the ego car (returns < 1 m from the sensor). A roof
    # 0.40 m below the sensor, +-0.63 m along x and +-0.84 m across, blocks 77 / 69 / 63 / 58 / 47 /
    # 26 / 14 / 3 % of those beams' azimuths (least-squares fit of these three numbers).
    x, y, z = mount
    return (x - 0.63, x + 0.63, y - 0.84, y + 0.84, 0.3, z - 0.40)


_NUSCENES_MOUNT = (0.94, 0.0, _height("nuscenes"))

LIDARS: dict[str, LidarModel] = {
    "semantickitti": LidarModel("HDL-64E", _two_block_hdl64(), 2048, (0.0, 0.0, _height("semantickitti")), 120.0),
    # 1084 columns: every ring of the real nuScenes sweep holds 1084 points (20 Hz).
    "nuscenes": LidarModel("HDL-32E", _hdl32e(), 1084, _NUSCENES_MOUNT, 70.0, range_noise=0.02,
                           ego_box=_nuscenes_roof(_NUSCENES_MOUNT)),
    # 2650 columns per revolution (Waymo Open's top-LiDAR range image is 64 x 2650).
    "waymo": LidarModel("Waymo top LiDAR", _waymo_top(), 2650, (1.43, 0.0, _height("waymo")), 75.0, range_noise=0.01),
}


@dataclass(frozen=True)
class CameraModel:
    """A pinhole camera. ``body_to_scene`` rotation/translation places its forward-looking body."""

    name: str
    width: int
    height: int
    fx: float
    fy: float
    cx: float
    cy: float
    yaw_deg: float
    position: tuple[float, float, float]

    @property
    def intrinsic(self) -> np.ndarray:
        return np.array([[self.fx, 0, self.cx], [0, self.fy, self.cy], [0, 0, 1.0]])

    def cam_to_scene(self, ego_offset: np.ndarray | None = None) -> np.ndarray:
        """4x4 optical camera -> scene frame (``ego_offset``: where the ego is at the camera time)."""
        out = np.eye(4)
        out[:3, :3] = yaw_matrix(np.deg2rad(self.yaw_deg)) @ _OPTICAL_IN_BODY
        out[:3, 3] = np.asarray(self.position) + (0 if ego_offset is None else ego_offset)
        return out


def _rig(specs, width: int, height: int, fx: float, scale: float) -> tuple[CameraModel, ...]:
    """Cameras from (name, yaw, position, height or None, fx or None) at full resolution, scaled."""
    cameras = []
    for name, yaw, position, own_height, own_fx in specs:
        h, f = own_height or height, own_fx or fx
        cameras.append(CameraModel(name, round(width * scale), round(h * scale), f * scale, f * scale,
                                   width * scale / 2, h * scale / 2, yaw, position))
    return tuple(cameras)


# Images are stored at reduced resolution (calibration scaled to match) to keep generation cheap.
CAMERA_RIGS: dict[str, tuple[CameraModel, ...]] = {
    "semantickitti": _rig([("image_2", 0.0, (0.27, 0.06, 1.65), None, None)], 1242, 375, 721.5, 0.5),
    "nuscenes": _rig([
        ("CAM_FRONT", 0.0, (1.70, 0.0, 1.51), None, 1266.0),
        ("CAM_FRONT_RIGHT", -55.0, (1.55, -0.49, 1.50), None, 1260.0),
        ("CAM_FRONT_LEFT", 55.0, (1.52, 0.49, 1.51), None, 1272.0),
        ("CAM_BACK", 180.0, (0.03, 0.0, 1.58), None, 809.0),
        ("CAM_BACK_LEFT", 110.0, (1.04, 0.48, 1.56), None, 1256.0),
        ("CAM_BACK_RIGHT", -110.0, (1.01, -0.48, 1.56), None, 1259.0),
    ], 1600, 900, 1266.0, 0.25),
    "waymo": _rig([
        ("FRONT", 0.0, (1.54, -0.02, 2.12), None, None),
        ("FRONT_LEFT", 45.0, (1.50, 0.10, 2.12), None, None),
        ("FRONT_RIGHT", -45.0, (1.49, -0.10, 2.12), None, None),
        ("SIDE_LEFT", 90.0, (1.43, 0.12, 2.12), 886, None),
        ("SIDE_RIGHT", -90.0, (1.43, -0.12, 2.12), 886, None),
    ], 1920, 1280, 2070.0, 0.2),
}


def _lidar_grid(model: LidarModel) -> RayGrid:
    origin = np.asarray(model.mount, dtype=np.float64)
    elev = np.deg2rad(np.asarray(model.inclinations_deg))[:, None]
    azim = (-np.pi + 2 * np.pi * (np.arange(model.columns) + 0.5) / model.columns)[None, :]
    dirs = np.stack(np.broadcast_arrays(np.cos(elev) * np.cos(azim), np.cos(elev) * np.sin(azim),
                                        np.sin(elev) * np.ones_like(azim)), axis=-1)
    all_rows = slice(None)
    columns = model.columns

    def window(corners: np.ndarray):
        rel = corners - origin
        lo_xy, hi_xy = rel[:, :2].min(axis=0), rel[:, :2].max(axis=0)
        if np.hypot(*np.clip(0.0, lo_xy, hi_xy)) > model.max_range:  # nearest footprint point too far
            return None
        if (lo_xy < 0.3).all() and (hi_xy > -0.3).all():  # the sensor is inside the footprint
            return all_rows, np.arange(columns)
        center = np.arctan2(rel[:, 1].mean(), rel[:, 0].mean())
        diff = np.angle(np.exp(1j * (np.arctan2(rel[:, 1], rel[:, 0]) - center)))
        lo = (center + diff.min() + np.pi) / (2 * np.pi) * columns - 0.5
        hi = (center + diff.max() + np.pi) / (2 * np.pi) * columns - 0.5
        return all_rows, np.arange(int(np.floor(lo)), int(np.ceil(hi)) + 1) % columns

    return RayGrid(origin=origin, dirs=dirs, window=window)


@dataclass
class LidarSweep:
    """Returns of one revolution: scene-frame points, fine class, instance, reflectivity, ring, and
    whether the return is from the ego vehicle (its ``cls`` is then meaningless: writers label it as
    the dataset's ego / ignore class)."""

    points: np.ndarray
    cls: np.ndarray
    inst: np.ndarray
    intensity: np.ndarray
    ring: np.ndarray
    ego: np.ndarray | None = None

    def __post_init__(self) -> None:
        if self.ego is None:
            self.ego = np.zeros(self.cls.shape[0], dtype=bool)


# Reflectivity per fine class (retro-reflective signs and markings bright, dark asphalt low).
_REFLECTIVITY = np.zeros(len(FINE))
for _name, _value in {
    "road": 0.12, "lane_marking": 0.75, "sidewalk": 0.25, "parking": 0.16, "curb": 0.3, "other_ground": 0.22,
    "terrain": 0.35, "building": 0.3, "fence": 0.2, "vegetation": 0.45, "trunk": 0.28, "pole": 0.4,
    "traffic_sign": 0.95, "traffic_light": 0.5, "cone": 0.85, "barrier": 0.55, "car": 0.32, "truck": 0.38,
    "bus": 0.4, "trailer": 0.36, "construction_vehicle": 0.6, "bicycle": 0.3, "motorcycle": 0.33,
    "bicycle_ridden": 0.27, "motorcycle_ridden": 0.3, "pedestrian": 0.22,
}.items():
    _REFLECTIVITY[FINE[_name]] = _value


def scan_lidar(model: LidarModel, scene: Scene, rng: np.random.Generator, grid_cache: dict | None = None) -> LidarSweep:
    """Ray-cast one revolution with range noise, dropouts and material-dependent intensity."""
    if grid_cache is not None and model.name in grid_cache:
        grid = grid_cache[model.name]
    else:
        grid = _lidar_grid(model)
        if grid_cache is not None:
            grid_cache[model.name] = grid
    hits = cast(grid, scene, model.max_range)
    t = hits.t.reshape(-1).copy()
    all_dirs = grid.dirs.reshape(-1, 3)
    normal = hits.normal.reshape(-1, 3).copy()
    cls_all = hits.cls.reshape(-1).copy()
    inst_all = hits.inst.reshape(-1).copy()
    ego_all = np.zeros(t.shape[0], dtype=bool)
    if model.ego_box is not None:  # the ego car's roof occludes the beams that reach it first
        t_ego = _ray_box_entry(grid.origin, all_dirs, model.ego_box)
        ego_all = t_ego < t
        t[ego_all] = t_ego[ego_all]
        normal[ego_all] = (0.0, 0.0, 1.0)
        cls_all[ego_all] = FINE["car"]  # reflectivity of a car body; writers relabel ego returns
        inst_all[ego_all] = 0
    keep = np.isfinite(t)
    keep &= rng.random(t.shape[0]) > model.dropout
    dirs = all_dirs[keep]
    normal = normal[keep]
    cls = cls_all[keep]
    rng_t = t[keep] + rng.normal(0.0, model.range_noise, keep.sum())
    cos_inc = np.abs(np.einsum("ij,ij->i", dirs, normal))
    reflect = _REFLECTIVITY[cls]
    intensity = reflect * (0.45 + 0.55 * cos_inc) * np.exp(-rng_t / 250.0) + rng.normal(0, 0.02, cls.shape[0])
    # Dark, grazing, far returns fall below the detection threshold.
    weak = intensity < 0.04 * (rng_t / 40.0) ** 2
    ring = np.repeat(np.arange(grid.dirs.shape[0]), grid.dirs.shape[1])[keep]
    sel = ~weak
    return LidarSweep(
        points=(grid.origin + rng_t[:, None] * dirs)[sel],
        cls=cls[sel],
        inst=inst_all[keep][sel],
        intensity=np.clip(intensity[sel], 0.0, 1.0),
        ring=ring[sel],
        ego=ego_all[keep][sel],
    )


def _ray_box_entry(origin: np.ndarray, dirs: np.ndarray, box) -> np.ndarray:
    """Distance along each unit ray to where it enters the axis-aligned ``box`` (inf: misses it)."""
    lo, hi = np.asarray(box[0::2], dtype=np.float64), np.asarray(box[1::2], dtype=np.float64)
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / dirs
        t0, t1 = (lo - origin) * inv, (hi - origin) * inv
    t_near = np.nanmax(np.minimum(t0, t1), axis=1)
    t_far = np.nanmin(np.maximum(t0, t1), axis=1)
    return np.where((t_far >= np.maximum(t_near, 0.0)) & (t_near > 0.0), t_near, np.inf)


def velodyne_reflectivity(sweep: LidarSweep) -> np.ndarray:
    """Velodyne's calibrated reflectivity byte (HDL-32E / nuScenes ``.pcd.bin`` intensity, 0..255):
    diffuse surfaces 0..100 (percent), retro-reflectors (signs, lane paint, cones) 101..255. The real
    nuScenes sweep in tests/data/realdata has a median of 12 and 99 % of its points below 101."""
    retro = _REFLECTIVITY[sweep.cls] > 0.7
    value = np.where(retro & ~sweep.ego, 101.0 + 154.0 * sweep.intensity, 100.0 * np.minimum(sweep.intensity, 1.0))
    return np.clip(np.round(value), 0, 255)


def camera_grid(camera: CameraModel, cam_to_scene: np.ndarray, subsample: int) -> RayGrid:
    """Rays through every ``subsample``-th pixel centre (in stored-image pixel units)."""
    h, w = camera.height // subsample, camera.width // subsample
    u = (np.arange(w) + 0.5) * subsample - 0.5
    v = (np.arange(h) + 0.5) * subsample - 0.5
    uu, vv = np.meshgrid(u, v)
    local = np.stack([(uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy, np.ones_like(uu)], axis=-1)
    local /= np.linalg.norm(local, axis=-1, keepdims=True)
    rot, origin = cam_to_scene[:3, :3], cam_to_scene[:3, 3].copy()
    dirs = local @ rot.T
    scene_to_cam = np.linalg.inv(cam_to_scene)

    def window(corners: np.ndarray):
        cam = corners @ scene_to_cam[:3, :3].T + scene_to_cam[:3, 3]
        z = cam[:, 2]
        if (z < 0.1).all():
            return None
        if (z < 0.1).any():
            return slice(None), np.arange(w)
        px = (camera.fx * cam[:, 0] / z + camera.cx + 0.5) / subsample - 0.5
        py = (camera.fy * cam[:, 1] / z + camera.cy + 0.5) / subsample - 0.5
        c0, c1 = max(int(np.floor(px.min())), 0), min(int(np.ceil(px.max())) + 1, w)
        r0, r1 = max(int(np.floor(py.min())), 0), min(int(np.ceil(py.max())) + 1, h)
        if c0 >= c1 or r0 >= r1:
            return None
        return slice(r0, r1), np.arange(c0, c1)

    return RayGrid(origin=origin, dirs=dirs, window=window)


# -- Sensors of the knowledge-transfer datasets (LiDAR only: their readers use no camera) ---------


def _pandora40() -> tuple[float, ...]:
    # Hesai Pandora (a Pandar40 inside): 40 beams from +7 to -16 deg, 1 deg apart above +2 and below
    # -6 deg, 1/3 deg apart in between (datasheet).
    upper = np.arange(7.0, 2.5, -1.0)
    middle = 2.0 - np.arange(25) / 3.0
    lower = np.arange(-7.0, -16.5, -1.0)
    return tuple(np.concatenate([upper, middle, lower]).tolist())


def _transfer_lidars() -> dict[str, LidarModel]:
    from ..datasets import DATASET_INFO

    return {
        # SemanticPOSS: Pandora, 10 Hz at 0.2 deg (1800 columns), 200 m range, +-2 cm.
        "semanticposs": LidarModel("Pandora (Pandar40)", _pandora40(), 1800,
                                   (0.0, 0.0, DATASET_INFO["semanticposs"].lidar_height), 200.0, range_noise=0.02),
        # SynLiDAR: a simulated HDL-64E-like sensor (64 evenly spaced beams over the HDL-64E's
        # +2 ... -24.9 deg), noise- and dropout-free as a simulator is.
        "synlidar": LidarModel("simulated 64-beam (SynLiDAR)", tuple(np.linspace(2.0, -24.9, 64).tolist()), 1800,
                               (0.0, 0.0, DATASET_INFO["synlidar"].lidar_height), 120.0, range_noise=0.0,
                               dropout=0.0),
    }


LIDARS.update(_transfer_lidars())
