"""Procedural driving scenes (SYNTHETIC): ground regions and simple primitives with fine classes.

The scene frame is the ego vehicle's frame at the LiDAR timestamp: origin on the ground, x forward,
y left, z up; the ego drives along +x in the right-hand lane of a road parallel to x. Every solid
is a yaw-rotated box, a vertical cylinder or a sphere carrying a *fine* class (the synthetic
taxonomy, mapped to each dataset's own raw ids in ``taxonomy.py``) and an instance id (0 = stuff).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

__all__ = ["FINE_CLASSES", "LAYOUTS", "Scene", "make_scene"]

FINE_CLASSES = (
    "road", "lane_marking", "sidewalk", "parking", "curb", "other_ground", "terrain",
    "building", "fence", "vegetation", "trunk", "pole", "traffic_sign", "traffic_light", "cone", "barrier",
    "car", "truck", "bus", "trailer", "construction_vehicle", "bicycle", "motorcycle",
    "bicycle_ridden", "motorcycle_ridden", "pedestrian",
)
FINE = {name: i for i, name in enumerate(FINE_CLASSES)}
LAYOUTS = ("urban", "suburban", "highway")


@dataclass
class Scene:
    """Primitives in the scene frame. Arrays are float64; ``*_cls`` are fine-class indices."""

    layout: str
    # Ground: axis-aligned rectangles (x0, x1, y0, y1, height); later rows take precedence.
    ground_rects: np.ndarray = field(default_factory=lambda: np.zeros((0, 5)))
    ground_cls: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))
    lane_lines_y: np.ndarray = field(default_factory=lambda: np.zeros(0))  # dashed markings along x
    cross_x: float | None = None  # x centre of a cross street (its markings run along y)
    # Boxes: (cx, cy, cz, half_x, half_y, half_z, yaw).
    boxes: list = field(default_factory=list)
    box_cls: list = field(default_factory=list)
    box_inst: list = field(default_factory=list)
    # Vertical cylinders: (cx, cy, z0, z1, radius).
    cylinders: list = field(default_factory=list)
    cyl_cls: list = field(default_factory=list)
    cyl_inst: list = field(default_factory=list)
    # Spheres: (cx, cy, cz, radius).
    spheres: list = field(default_factory=list)
    sph_cls: list = field(default_factory=list)
    sph_inst: list = field(default_factory=list)
    moving: set = field(default_factory=set)  # instance ids of moving objects
    _next_instance: int = 1

    def new_instance(self) -> int:
        self._next_instance += 1
        return self._next_instance - 1

    def box(self, center, half, yaw, cls: str, inst: int = 0) -> None:
        self.boxes.append((*center, *half, yaw))
        self.box_cls.append(FINE[cls])
        self.box_inst.append(inst)

    def cylinder(self, cx, cy, z0, z1, radius, cls: str, inst: int = 0) -> None:
        self.cylinders.append((cx, cy, z0, z1, radius))
        self.cyl_cls.append(FINE[cls])
        self.cyl_inst.append(inst)

    def sphere(self, center, radius, cls: str, inst: int = 0) -> None:
        self.spheres.append((*center, radius))
        self.sph_cls.append(FINE[cls])
        self.sph_inst.append(inst)

    def finalize(self) -> "Scene":
        self.boxes_arr = np.asarray(self.boxes, dtype=np.float64).reshape(-1, 7)
        self.cyl_arr = np.asarray(self.cylinders, dtype=np.float64).reshape(-1, 5)
        self.sph_arr = np.asarray(self.spheres, dtype=np.float64).reshape(-1, 4)
        return self


# -- objects ------------------------------------------------------------------------------------

def _vehicle(scene: Scene, rng, x, y, yaw, kind: str, moving: bool) -> None:
    inst = scene.new_instance()
    if moving:
        scene.moving.add(inst)
    c, s = np.cos(yaw), np.sin(yaw)
    fwd = lambda d: (x + c * d, y + s * d)  # noqa: E731 - a point d metres ahead along the heading
    if kind == "car":
        length, width = rng.uniform(3.9, 4.9), rng.uniform(1.7, 1.95)
        scene.box((x, y, 0.55), (length / 2, width / 2, 0.4), yaw, "car", inst)  # body 0.15..0.95
        cx, cy = fwd(-0.2)
        scene.box((cx, cy, 1.2), (length * 0.28, width / 2 - 0.08, 0.28), yaw, "car", inst)  # cabin
    elif kind == "truck":
        length, width = rng.uniform(6.5, 9.0), 2.4
        cx, cy = fwd(length / 2 - 1.0)
        scene.box((cx, cy, 1.5), (1.0, width / 2, 1.25), yaw, "truck", inst)  # cab
        cx, cy = fwd(-0.6)
        scene.box((cx, cy, 1.85), (length / 2 - 1.2, width / 2, 1.45), yaw, "truck", inst)  # cargo
    elif kind == "bus":
        length = rng.uniform(10.0, 12.5)
        scene.box((x, y, 1.75), (length / 2, 1.27, 1.45), yaw, "bus", inst)
    elif kind == "trailer":
        length = rng.uniform(7.0, 11.0)
        scene.box((x, y, 2.2), (length / 2, 1.25, 1.3), yaw, "trailer", inst)
        cx, cy = fwd(length / 2 + 1.2)  # the tractor pulling it is a truck
        tractor = scene.new_instance()
        scene.box((cx, cy, 1.6), (1.2, 1.2, 1.3), yaw, "truck", tractor)
    elif kind == "construction_vehicle":
        scene.box((x, y, 1.3), (2.6, 1.35, 1.0), yaw, "construction_vehicle", inst)
        cx, cy = fwd(2.0)
        scene.box((cx, cy, 2.6), (2.2, 0.25, 0.25), yaw + 0.3, "construction_vehicle", inst)  # arm
    elif kind in ("bicycle", "motorcycle", "bicycle_ridden", "motorcycle_ridden"):
        base = kind.split("_")[0]
        length = 1.75 if base == "bicycle" else 2.1
        height = 0.55 if base == "bicycle" else 0.6
        scene.box((x, y, height), (length / 2, 0.3 if base == "bicycle" else 0.4, height - 0.05), yaw, kind, inst)
        if kind.endswith("ridden"):  # the rider belongs to the same instance (labelled with the vehicle)
            scene.cylinder(x, y, 2 * height - 0.2, 2 * height + 0.55, 0.22, kind, inst)
            scene.sphere((x, y, 2 * height + 0.7), 0.14, kind, inst)


def _pedestrian(scene: Scene, rng, x, y) -> None:
    inst = scene.new_instance()
    height = rng.uniform(1.55, 1.9)
    scene.cylinder(x, y, 0.15, height - 0.25, rng.uniform(0.18, 0.25), "pedestrian", inst)
    scene.sphere((x, y, height - 0.12), 0.12, "pedestrian", inst)
    if rng.random() < 0.5:
        scene.moving.add(inst)


def _tree(scene: Scene, rng, x, y) -> None:
    trunk_h = rng.uniform(1.8, 3.2)
    scene.cylinder(x, y, 0.0, trunk_h + 0.5, rng.uniform(0.12, 0.25), "trunk")
    radius = rng.uniform(1.3, 2.6)
    scene.sphere((x, y, trunk_h + radius * 0.8), radius, "vegetation")


def _pole(scene: Scene, rng, x, y, with_sign: bool, with_light: bool, side: float) -> None:
    height = rng.uniform(3.5, 7.5)
    scene.cylinder(x, y, 0.0, height, 0.08, "pole")
    if with_sign:
        z = rng.uniform(2.0, 2.8)
        scene.box((x, y - side * 0.1, z), (0.04, 0.4, 0.35), 0.0, "traffic_sign")
    if with_light:
        scene.box((x, y - side * 0.9, height - 0.4), (0.2, 0.2, 0.45), 0.0, "traffic_light")
        scene.box((x, y - side * 0.45, height - 0.05), (0.05, 0.45, 0.05), 0.0, "pole")


# -- layouts ------------------------------------------------------------------------------------

def _strip(scene: Scene, y0, y1, cls: str, height: float = 0.0, x0=-200.0, x1=200.0) -> None:
    scene.ground_rects = np.vstack([scene.ground_rects, [x0, x1, min(y0, y1), max(y0, y1), height]])
    scene.ground_cls = np.append(scene.ground_cls, FINE[cls])


def _curb_line(scene: Scene, y: float, gap: tuple[float, float] | None = None) -> None:
    """A 15 cm curb along x at ``y``, interrupted over ``gap`` = (x0, x1) (a cross street)."""
    spans = [(-200.0, 200.0)] if gap is None else [(-200.0, gap[0]), (gap[1], 200.0)]
    for x0, x1 in spans:
        scene.box(((x0 + x1) / 2, y, 0.075), ((x1 - x0) / 2, 0.08, 0.075), 0.0, "curb")


def _fence_segments(scene: Scene, rng, y: float, height: float) -> None:
    """Fence runs of 8-30 m along x with gaps (gates, driveways) between them."""
    x = -120.0 + rng.uniform(0, 10)
    while x < 120.0:
        length = rng.uniform(8.0, 30.0)
        scene.box((x + length / 2, y, height / 2), (length / 2, 0.05, height / 2), 0.0, "fence")
        x += length + rng.uniform(3.0, 12.0)


def _scatter_x(rng, count, lo=-75.0, hi=75.0, gap=0.0):
    xs = np.sort(rng.uniform(lo, hi, count))
    if gap > 0 and count > 1:
        keep = np.concatenate([[True], np.diff(xs) > gap])
        xs = xs[keep]
    return xs


def _road_users(scene: Scene, rng, lanes_y, parked_y, heavy_share: float, count: int) -> None:
    kinds = ["car", "truck", "bus", "trailer", "construction_vehicle", "motorcycle_ridden", "bicycle_ridden"]
    weights = np.array([1.0 - heavy_share, heavy_share * 0.35, heavy_share * 0.25, heavy_share * 0.2,
                        heavy_share * 0.2, 0.05, 0.05])
    weights /= weights.sum()
    for lane_y in lanes_y:
        for x in _scatter_x(rng, count, gap=13.0):
            if abs(x) < 12 and abs(lane_y) < 2:
                continue  # leave room around the ego vehicle
            kind = kinds[rng.choice(len(kinds), p=weights)]
            yaw = 0.0 if lane_y <= lanes_y[0] + 4 or rng.random() < 0.5 else np.pi
            _vehicle(scene, rng, x, lane_y + rng.normal(0, 0.2), yaw + rng.normal(0, 0.03), kind, moving=True)
    for side_y in parked_y:
        for x in _scatter_x(rng, max(1, count), gap=6.0):
            if rng.random() < 0.6:
                kind = rng.choice(["car", "car", "car", "bicycle", "motorcycle"])
                _vehicle(scene, rng, x, side_y, rng.normal(0, 0.05) + (np.pi if rng.random() < 0.3 else 0.0),
                         str(kind), moving=False)


def _urban(scene: Scene, rng, suburban: bool) -> None:
    lane = rng.uniform(3.0, 3.6)
    lanes = 2 if suburban else int(rng.choice([2, 4]))
    y_right, y_left = -lane / 2, -lane / 2 + lanes * lane  # ego in the rightmost lane (y = 0)
    parking = 0.0 if suburban else rng.uniform(2.2, 2.6) * (rng.random() < 0.6)
    walk = rng.uniform(1.8, 2.5) if suburban else rng.uniform(3.0, 4.5)
    _strip(scene, -200, 200, "terrain")
    _strip(scene, y_right - parking, y_left + parking, "road")
    if parking:
        _strip(scene, y_right - parking, y_right, "parking")
        _strip(scene, y_left, y_left + parking, "parking")
    edge_r, edge_l = y_right - parking, y_left + parking
    lawn = rng.uniform(2.0, 5.0) if suburban else 0.0
    for sign, edge in ((-1, edge_r), (1, edge_l)):
        _strip(scene, edge, edge + sign * walk, "sidewalk", 0.15)
    scene.lane_lines_y = np.array([y_right + i * lane for i in range(1, lanes)])
    gap = None
    if not suburban and rng.random() < 0.5:  # a cross street
        scene.cross_x = float(rng.uniform(15, 45) * rng.choice([-1, 1]))
        half = rng.uniform(4.0, 6.0)
        gap = (scene.cross_x - half, scene.cross_x + half)
        _strip(scene, -200, 200, "road", 0.0, *gap)
    for edge in (edge_r, edge_l):
        _curb_line(scene, edge, gap)
    parked_y = [edge_r + 1.1, edge_l - 1.1] if parking else ([edge_r + 1.0] if suburban else [])
    _road_users(scene, rng, [y_right + (i + 0.5) * lane for i in range(lanes)], parked_y,
                heavy_share=0.15 if suburban else 0.3, count=3 if suburban else 5)
    for sign, edge in ((-1, edge_r), (1, edge_l)):
        walk_mid = edge + sign * walk / 2
        for x in _scatter_x(rng, rng.integers(3, 9) if not suburban else rng.integers(1, 4)):
            _pedestrian(scene, rng, x, walk_mid + rng.uniform(-walk / 3, walk / 3))
        for i, x in enumerate(_scatter_x(rng, rng.integers(4, 9), gap=6.0)):
            _pole(scene, rng, x, edge + sign * 0.4, with_sign=rng.random() < 0.4,
                  with_light=(not suburban) and rng.random() < 0.25, side=sign)
        for x in _scatter_x(rng, rng.integers(3, 8), gap=7.0):
            _tree(scene, rng, x, edge + sign * (walk - 0.8 if not suburban else walk + lawn / 2))
        for x in _scatter_x(rng, rng.integers(0, 4), gap=3.0):
            if rng.random() < 0.5:
                scene.cylinder(x, edge - sign * 0.5, 0.0, 0.7, 0.18, "cone", scene.new_instance())
            else:
                scene.box((x, edge + sign * 0.3, 0.2 + 0.5), (0.9, 0.25, 0.5), 0.0, "barrier", scene.new_instance())
        if suburban:
            _strip(scene, edge + sign * walk, edge + sign * (walk + lawn), "terrain", 0.1)
            fence_y = edge + sign * (walk + lawn)
            _fence_segments(scene, rng, fence_y, height=rng.uniform(0.8, 1.6))
            for x in _scatter_x(rng, rng.integers(3, 7), gap=14.0):
                depth, width = rng.uniform(8, 12), rng.uniform(9, 14)
                scene.box((x, fence_y + sign * (4 + depth / 2), rng.uniform(2.5, 4.0)),
                          (width / 2, depth / 2, rng.uniform(2.5, 4.0)), 0.0, "building")
        else:
            front = edge + sign * (walk + rng.uniform(0.0, 1.0))
            x = -90.0
            while x < 90.0:
                width = rng.uniform(8, 25)
                if scene.cross_x is None or abs(x + width / 2 - scene.cross_x) > width / 2 + 7:
                    height = rng.uniform(6, 20)
                    scene.box((x + width / 2, front + sign * 6.0, height / 2), (width / 2, 6.0, height / 2),
                              0.0, "building")
                x += width + rng.uniform(0.0, 2.0)
            if rng.random() < 0.5:
                scene.box((rng.uniform(-40, 40), edge + sign * (walk - 0.2), 0.55), (rng.uniform(3, 10), 0.04, 0.55),
                          0.0, "fence")


def _highway(scene: Scene, rng) -> None:
    lane = rng.uniform(3.5, 3.8)
    lanes = int(rng.choice([2, 3]))
    y_right = -lane / 2
    median = rng.uniform(1.0, 3.0)
    y_med0 = y_right + lanes * lane
    y_med1 = y_med0 + median
    y_left = y_med1 + lanes * lane
    _strip(scene, -200, 200, "terrain")
    _strip(scene, y_right - 1.0, y_left + 1.0, "road")
    _strip(scene, y_med0, y_med1, "other_ground", 0.1)
    scene.lane_lines_y = np.array([y_right + i * lane for i in range(1, lanes)] + [y_med1 + i * lane for i in range(1, lanes)])
    for y in (y_med0 + 0.3, y_med1 - 0.3):
        scene.box((0.0, y, 0.45), (200.0, 0.2, 0.45), 0.0, "barrier")
    lanes_y = [y_right + (i + 0.5) * lane for i in range(lanes)] + [y_med1 + (i + 0.5) * lane for i in range(lanes)]
    _road_users(scene, rng, lanes_y, [], heavy_share=0.5, count=4)
    for sign, edge in ((-1, y_right - 1.0), (1, y_left + 1.0)):
        scene.box((0.0, edge + sign * 0.8, 0.4), (200.0, 0.06, 0.4), 0.0, "fence")
        for x in _scatter_x(rng, rng.integers(3, 7), gap=20.0):
            _pole(scene, rng, x, edge + sign * 1.5, with_sign=rng.random() < 0.5, with_light=False, side=sign)
        for x in _scatter_x(rng, rng.integers(8, 20), gap=3.0):
            _tree(scene, rng, x, edge + sign * rng.uniform(5.0, 14.0))
        for x in _scatter_x(rng, rng.integers(4, 10), gap=4.0):
            scene.sphere((x, edge + sign * rng.uniform(3.0, 6.0), 0.3), rng.uniform(0.6, 1.2), "vegetation")
        for x in _scatter_x(rng, rng.integers(0, 3), gap=30.0):
            scene.box((x, edge + sign * rng.uniform(25, 35), 5.0), (rng.uniform(8, 20), 6.0, 5.0), 0.0, "building")
    for x in _scatter_x(rng, rng.integers(0, 5), gap=3.0):
        scene.cylinder(x, y_right - 0.7, 0.0, 0.7, 0.18, "cone", scene.new_instance())


def make_scene(rng: np.random.Generator, layout: str | None = None) -> Scene:
    """A random scene of ``layout`` (urban / suburban / highway; random if None)."""
    layout = layout or str(rng.choice(LAYOUTS, p=[0.45, 0.35, 0.2]))
    scene = Scene(layout=layout)
    if layout == "highway":
        _highway(scene, rng)
    else:
        _urban(scene, rng, suburban=(layout == "suburban"))
    return scene.finalize()
