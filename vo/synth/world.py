"""The synthetic street world: static layout and moving or movable objects.

Everything is built in the map frame ``m`` (x east, y down, z north, road at
y = 0; see :mod:`vo.synth.trajectory`). The static world is a grid of city
blocks: each block is a 15 cm raised sidewalk slab (its sides are the curbs)
carrying building boxes along its four sides and a lower courtyard building
inside; street lamps and trees stand on the sidewalks. Objects (cars, trucks,
buses, people) are made of parts (boxes, cylinders, spheres) in their own
frame ``o``: origin at the centre of the object's bounding box, x to the
object's right, y down, z along its heading (the camera convention applied
to the object). ``T_m_o`` per frame places them in the map.

A primitive table (:class:`Primitives`) holds the static geometry and all
object parts with their material and colour parameters; the renderer ray
casts it.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .trajectory import (
    BLOCK_PITCH,
    CURB_HEIGHT,
    LANE,
    PARK_LANE,
    ROAD_HALF,
    SIDEWALK,
    Drive,
    Route,
    heading,
    right_of,
    rot_y,
)

# primitive kinds
BOX, CYL, SPHERE = 0, 1, 2

# materials
MAT_SKY = 0
MAT_ROAD = 1
MAT_SIDEWALK = 2
MAT_BUILDING = 3
MAT_POLE = 4
MAT_TRUNK = 5
MAT_FOLIAGE = 6
MAT_BODY = 7
MAT_GLASS = 8
MAT_WHEEL = 9
MAT_CLOTH = 10
MAT_SKIN = 11
MAT_BUS = 12

PARK_REACH = 40.0  #: parked cars line streets within this distance of the route (m)

CLASSES = ("car", "truck", "bus", "person", "bicycle", "motorcycle")

_FACADE_COLOURS = np.array(
    [
        [0.86, 0.80, 0.68],
        [0.80, 0.70, 0.58],
        [0.70, 0.42, 0.32],
        [0.62, 0.62, 0.60],
        [0.78, 0.80, 0.82],
        [0.90, 0.84, 0.60],
        [0.60, 0.50, 0.42],
        [0.74, 0.78, 0.70],
        [0.56, 0.32, 0.26],
        [0.92, 0.90, 0.86],
    ]
)
_CAR_COLOURS = np.array(
    [
        [0.85, 0.85, 0.86],
        [0.62, 0.63, 0.66],
        [0.12, 0.12, 0.13],
        [0.60, 0.08, 0.07],
        [0.10, 0.20, 0.50],
        [0.30, 0.32, 0.35],
        [0.85, 0.75, 0.20],
        [0.15, 0.35, 0.22],
        [0.45, 0.30, 0.20],
    ]
)
_CLOTH_COLOURS = np.array(
    [
        [0.15, 0.15, 0.18],
        [0.20, 0.25, 0.45],
        [0.55, 0.15, 0.12],
        [0.75, 0.72, 0.65],
        [0.30, 0.40, 0.30],
        [0.85, 0.55, 0.20],
        [0.40, 0.40, 0.42],
    ]
)


@dataclass
class Primitives:
    """Flat table of primitives. N rows; parameters depend on the kind.

    ``geom`` (N, 8): BOX ``[xmin, ymin, zmin, xmax, ymax, zmax, 0, 0]``;
    CYL ``[cx, cy, cz, radius, half_length, axis, 0, 0]`` (axis 0 = x,
    1 = y, 2 = z); SPHERE ``[cx, cy, cz, radius, 0, 0, 0, 0]``, all in the
    primitive's own frame (map for static, object frame for parts).
    ``obj``: index of the owning object (-1 static).
    """

    kind: list = field(default_factory=list)
    geom: list = field(default_factory=list)
    material: list = field(default_factory=list)
    colour: list = field(default_factory=list)
    colour2: list = field(default_factory=list)
    param: list = field(default_factory=list)
    obj: list = field(default_factory=list)

    def add(self, kind, geom, material, colour=(0.5, 0.5, 0.5), colour2=(0.5, 0.5, 0.5), param=(0, 0, 0, 0), obj=-1):
        g = list(geom) + [0.0] * (8 - len(geom))
        self.kind.append(kind)
        self.geom.append(g)
        self.material.append(material)
        self.colour.append(list(colour))
        self.colour2.append(list(colour2))
        self.param.append(list(param))
        self.obj.append(obj)

    def __len__(self) -> int:
        return len(self.kind)

    def arrays(self) -> dict[str, np.ndarray]:
        return {
            "kind": np.asarray(self.kind, np.int32).reshape(-1),
            "geom": np.asarray(self.geom, np.float64).reshape(-1, 8),
            "material": np.asarray(self.material, np.int32).reshape(-1),
            "colour": np.asarray(self.colour, np.float32).reshape(-1, 3),
            "colour2": np.asarray(self.colour2, np.float32).reshape(-1, 3),
            "param": np.asarray(self.param, np.float32).reshape(-1, 4),
            "obj": np.asarray(self.obj, np.int32).reshape(-1),
        }


@dataclass
class SceneObject:
    """A moving or movable object with its ground-truth trajectory."""

    id: int  #: instance id (> 0) in instances_2/ and objects.txt
    cls: str  #: one of :data:`CLASSES`
    size: tuple[float, float, float]  #: bounding box (width x, height y, length z) in metres
    poses: np.ndarray  #: T_m_o per frame, (F, 4, 4)
    role: str  #: parked, oncoming, crossing, lead, pedestrian
    speed: float = 0.0  #: nominal speed (m/s)


@dataclass
class World:
    """Static primitives, objects with their parts, and the camera trajectory."""

    static: Primitives
    parts: Primitives
    objects: list[SceneObject]
    T_m_c: np.ndarray  #: camera poses in the map, (F, 4, 4)


def _block_rng(seed: int, i: int, j: int, what: int) -> np.random.Generator:
    # content of a block depends only on (seed, block), not on the route, so
    # that sequences of one seed share a city
    return np.random.default_rng([seed, i + 50000, j + 50000, what])


def _add_block(prims: Primitives, seed: int, i: int, j: int) -> None:
    rng = _block_rng(seed, i, j, 0)
    x0, x1 = i * BLOCK_PITCH + ROAD_HALF, (i + 1) * BLOCK_PITCH - ROAD_HALF
    z0, z1 = j * BLOCK_PITCH + ROAD_HALF, (j + 1) * BLOCK_PITCH - ROAD_HALF
    prims.add(BOX, [x0, -CURB_HEIGHT, z0, x1, 0.0, z1], MAT_SIDEWALK, colour=(0.62, 0.61, 0.59))
    fx0, fx1, fz0, fz1 = x0 + SIDEWALK, x1 - SIDEWALK, z0 + SIDEWALK, z1 - SIDEWALK
    # inner courtyard building, so gaps between facades show a wall, not a void
    inset = 14.0
    prims.add(
        BOX,
        [fx0 + inset, -rng.uniform(9, 16), fz0 + inset, fx1 - inset, 0.0, fz1 - inset],
        MAT_BUILDING,
        colour=_FACADE_COLOURS[rng.integers(len(_FACADE_COLOURS))] * 0.9,
        param=(3.2, 3.0, 0, 0),
    )
    side_len = fx1 - fx0
    # rows along the south and north sides span the whole side; the west and
    # east rows fit between their corner buildings, so that no two facades are
    # coplanar and overlapping (they would z-fight from frame to frame)
    corner = {}  # (row side, 0 = west end / 1 = east end) -> depth taken at that corner
    for side in range(4):
        if side < 2:
            a, end = 0.0, side_len
        else:
            k = side - 2
            a = corner.get((0, k), 0.0) + 0.05
            end = side_len - corner.get((1, k), 0.0) - 0.05
        while a < end - 3.0:
            width = min(rng.uniform(8.0, 19.0), end - a)
            if end - a - width < 5.0:
                width = end - a
            if rng.random() < 0.12:
                a += rng.uniform(2.0, 5.0)  # an alley
                continue
            depth = rng.uniform(9.0, 15.0)
            setback = 0.0 if rng.random() < 0.7 else rng.uniform(0.3, 1.5)
            floor_h = rng.uniform(3.0, 3.6)
            floors = int(rng.integers(2, 8))
            height = floors * floor_h + rng.uniform(0.4, 1.5)
            style = int(rng.choice(3, p=[0.55, 0.25, 0.2]))
            colour = _FACADE_COLOURS[rng.integers(len(_FACADE_COLOURS))] * rng.uniform(0.9, 1.05)
            if style == 2:
                colour = np.array([0.55, 0.58, 0.62]) * rng.uniform(0.8, 1.1)
            spacing = rng.uniform(2.3, 3.6)
            shop = float(rng.random() < 0.5)
            param = (floor_h, spacing, style, shop)
            lo, hi = a, a + width
            d0, d1 = setback, setback + depth
            if side == 0:  # south side, facade faces -z
                box = [fx0 + lo, -height, fz0 + d0, fx0 + hi, 0.0, fz0 + d1]
            elif side == 1:  # north side, facade faces +z
                box = [fx0 + lo, -height, fz1 - d1, fx0 + hi, 0.0, fz1 - d0]
            elif side == 2:  # west side, facade faces -x
                box = [fx0 + d0, -height, fz0 + lo, fx0 + d1, 0.0, fz0 + hi]
            else:  # east side, facade faces +x
                box = [fx1 - d1, -height, fz0 + lo, fx1 - d0, 0.0, fz0 + hi]
            prims.add(BOX, box, MAT_BUILDING, colour=np.clip(colour, 0, 1), colour2=rng.uniform(0, 1, 3), param=param)
            if side < 2 and lo == 0.0:
                corner[(side, 0)] = d1
            if side < 2 and hi >= side_len - 1e-9:
                corner[(side, 1)] = d1
            a = hi
    # street furniture on the sidewalk: lamps on some sides, trees on others
    for side in range(4):
        srng = _block_rng(seed, i, j, 1 + side)
        kind = srng.choice(3, p=[0.35, 0.45, 0.2])  # 0 lamps, 1 trees, 2 both
        offset = 0.7  # from the curb
        spacing = srng.uniform(11.0, 18.0)
        a = srng.uniform(2.0, spacing)
        length = x1 - x0
        k = 0
        while a < length - 2.0:
            if side == 0:
                px, pz = x0 + a, z0 + offset
            elif side == 1:
                px, pz = x0 + a, z1 - offset
            elif side == 2:
                px, pz = x0 + offset, z0 + a
            else:
                px, pz = x1 - offset, z0 + a
            tree = kind == 1 or (kind == 2 and k % 2 == 1)
            if tree:
                trunk_h = srng.uniform(2.6, 3.4)
                prims.add(CYL, [px, -CURB_HEIGHT - trunk_h / 2, pz, 0.14, trunk_h / 2, 1], MAT_TRUNK, colour=(0.36, 0.27, 0.19))
                r = srng.uniform(1.5, 2.2)
                green = np.array([0.22, 0.40, 0.16]) * srng.uniform(0.75, 1.2)
                prims.add(SPHERE, [px, -CURB_HEIGHT - trunk_h - r * 0.7, pz, r], MAT_FOLIAGE, colour=green)
            else:
                h = srng.uniform(6.0, 7.5)
                prims.add(CYL, [px, -CURB_HEIGHT - h / 2, pz, 0.09, h / 2, 1], MAT_POLE, colour=(0.35, 0.37, 0.38))
            a += spacing
            k += 1


def _car_parts(prims: Primitives, obj: int, size, colour) -> None:
    w, h, length = size
    y_ground = h / 2
    body_top = y_ground - min(0.95, 0.62 * h)
    prims.add(BOX, [-w / 2, body_top, -length / 2, w / 2, y_ground - 0.22, length / 2], MAT_BODY, colour=colour, obj=obj, param=(w, h, length, 0))
    prims.add(
        BOX,
        [-w / 2 + 0.12, -h / 2, -length / 2 + 0.15 * length + 0.1, w / 2 - 0.12, body_top, length / 2 - 0.3 * length],
        MAT_GLASS,
        colour=colour,
        obj=obj,
    )
    r = 0.32
    for sx in (-1, 1):
        for sz in (-1, 1):
            prims.add(CYL, [sx * (w / 2 - 0.12), y_ground - r, sz * (length / 2 - 0.85), r, 0.13, 0], MAT_WHEEL, colour=(0.06, 0.06, 0.06), obj=obj)


def _bus_parts(prims: Primitives, obj: int, size, colour) -> None:
    w, h, length = size
    prims.add(BOX, [-w / 2, -h / 2, -length / 2, w / 2, h / 2 - 0.3, length / 2], MAT_BUS, colour=colour, obj=obj, param=(w, h, length, 0))
    r = 0.48
    for sx in (-1, 1):
        for sz in (-1, 1):
            prims.add(CYL, [sx * (w / 2 - 0.2), h / 2 - r, sz * (length / 2 - 2.2), r, 0.2, 0], MAT_WHEEL, colour=(0.06, 0.06, 0.06), obj=obj)


def _truck_parts(prims: Primitives, obj: int, size, colour) -> None:
    w, h, length = size
    cab = 2.3
    prims.add(BOX, [-w / 2, -h / 2 + 0.8, length / 2 - cab, w / 2, h / 2 - 0.35, length / 2], MAT_BUS, colour=colour, obj=obj, param=(w, h, length, 1))
    prims.add(BOX, [-w / 2, -h / 2, -length / 2, w / 2, h / 2 - 0.5, length / 2 - cab - 0.15], MAT_BODY, colour=(0.82, 0.82, 0.80), obj=obj, param=(w, h, length, 1))
    r = 0.5
    for sx in (-1, 1):
        for z in (length / 2 - 1.2, -length / 2 + 1.5):
            prims.add(CYL, [sx * (w / 2 - 0.2), h / 2 - r, z, r, 0.2, 0], MAT_WHEEL, colour=(0.06, 0.06, 0.06), obj=obj)


def _person_parts(prims: Primitives, obj: int, size, colour, colour2) -> None:
    h = size[1]
    body_h = h - 0.3
    prims.add(CYL, [0.0, h / 2 - body_h / 2, 0.0, 0.2, body_h / 2, 1], MAT_CLOTH, colour=colour, colour2=colour2, obj=obj, param=(h, 0, 0, 0))
    prims.add(SPHERE, [0.0, -h / 2 + 0.14, 0.0, 0.13], MAT_SKIN, colour=(0.80, 0.62, 0.50), obj=obj)


def _vehicle(rng: np.random.Generator, two_wheelers: bool = False) -> tuple[str, tuple[float, float, float]]:
    """A random vehicle class and bounding-box size (x width, y height, z length) in metres."""
    u = rng.random()
    if u < 0.06:
        return "bus", (2.5, 3.1, rng.uniform(10.5, 12.0))
    if u < 0.13:
        return "truck", (2.3, rng.uniform(2.8, 3.3), rng.uniform(6.5, 8.0))
    if two_wheelers and u < 0.21:
        return "motorcycle", (0.8, rng.uniform(1.55, 1.7), 2.1)
    if two_wheelers and u < 0.27:
        return "bicycle", (0.6, rng.uniform(1.7, 1.85), 1.8)
    return "car", (rng.uniform(1.72, 1.86), rng.uniform(1.42, 1.6), rng.uniform(3.9, 4.8))


def _two_wheeler_parts(prims: Primitives, obj: int, size, colour, colour2, motor: bool) -> None:
    """Motorcycle or bicycle with its rider, one rigid instance."""
    _, h, length = size
    ground = h / 2
    r = 0.31 if motor else 0.34
    half = 0.06 if motor else 0.025
    for z in (length / 2 - r - 0.02, -length / 2 + r + 0.02):
        prims.add(CYL, [0.0, ground - r, z, r, half, 0], MAT_WHEEL, colour=(0.06, 0.06, 0.06), obj=obj)
    if motor:
        prims.add(BOX, [-0.2, ground - 0.95, -0.55, 0.2, ground - 0.35, 0.6], MAT_BODY, colour=colour, obj=obj, param=(0.4, h, length, 0))
    else:
        # top tube and seat tube: thin, so the bicycle does not read as a scooter
        prims.add(BOX, [-0.03, ground - 0.86, -0.35, 0.03, ground - 0.78, 0.5], MAT_BODY, colour=colour, obj=obj, param=(0.06, h, length, 0))
        prims.add(BOX, [-0.03, ground - 0.86, -0.16, 0.03, ground - 0.33, -0.08], MAT_BODY, colour=colour, obj=obj, param=(0.06, h, length, 0))
    seat = 0.8 if motor else 0.95
    torso_top = h - 0.28
    prims.add(CYL, [0.0, ground - (seat + torso_top) / 2, -0.1, 0.19, (torso_top - seat) / 2, 1], MAT_CLOTH, colour=colour2, colour2=(0.15, 0.15, 0.18), obj=obj, param=(h, 0, 0, 0))
    prims.add(SPHERE, [0.0, -h / 2 + 0.14, -0.05, 0.14], MAT_SKIN if not motor else MAT_BODY, colour=(0.80, 0.62, 0.50) if not motor else (0.1, 0.1, 0.12), obj=obj, param=(0.28, 0.28, 0.28, 0))


def _pose(x, y, z, psi) -> np.ndarray:
    x, y, z, psi = np.broadcast_arrays(*(np.asarray(a, np.float64) for a in (x, y, z, psi)))
    T = np.tile(np.eye(4), x.shape + (1, 1))
    T[..., :3, :3] = rot_y(psi)
    T[..., 0, 3], T[..., 1, 3], T[..., 2, 3] = x, y, z
    return T


def _snap_to_street(xz: np.ndarray, psi: float) -> np.ndarray:
    """The point on the centre line of the street running along ``psi`` nearest to ``xz``."""
    out = np.array(xz, np.float64)
    k = 0 if abs(np.sin(psi)) < 0.5 else 1  # a street along z has its centre line at x = i*P
    out[k] = np.round(out[k] / BLOCK_PITCH) * BLOCK_PITCH
    return out


def _street_edges_near(points: np.ndarray, radius: float) -> tuple[set, set]:
    """Grid blocks (i, j) and street edges within ``radius`` of route points (x, z)."""
    blocks, edges = set(), set()
    reach = int(np.ceil(radius / BLOCK_PITCH)) + 1
    cells = set(map(tuple, np.floor(points / BLOCK_PITCH).astype(int)))
    for ci, cj in cells:
        for i in range(ci - reach, ci + reach + 1):
            for j in range(cj - reach, cj + reach + 1):
                cx, cz = (i + 0.5) * BLOCK_PITCH, (j + 0.5) * BLOCK_PITCH
                d = np.min(np.hypot(points[:, 0] - cx, points[:, 1] - cz))
                if d < radius + BLOCK_PITCH * 0.71:
                    blocks.add((i, j))
    for i, j in blocks:
        # the four street edges bounding block (i, j): (axis, street index, cell index)
        edges.update({("ns", i, j), ("ns", i + 1, j), ("ew", j, i), ("ew", j + 1, i)})
    return blocks, edges


def _edge_geometry(edge) -> tuple[np.ndarray, np.ndarray, float, float]:
    """Start point (x, z), unit direction, length and yaw of a street edge's centre line."""
    axis, street, cell = edge
    if axis == "ns":
        return np.array([street * BLOCK_PITCH, cell * BLOCK_PITCH]), np.array([0.0, 1.0]), BLOCK_PITCH, 0.0
    return np.array([cell * BLOCK_PITCH, street * BLOCK_PITCH]), np.array([1.0, 0.0]), BLOCK_PITCH, np.pi / 2


def build_world(
    seed: int,
    route: Route,
    drive: Drive,
    T_m_c: np.ndarray,
    scenario: str,
    lead_gap: float,
) -> World:
    """Assemble the static city around the route and the scenario's objects.

    Objects get instance ids in a fixed order (lead, crossing, oncoming,
    pedestrians, parked), so ids are stable and deterministic.
    """
    rng = np.random.default_rng([seed, 7])
    frames = len(drive.s)
    t = np.arange(frames) * 0.1
    cam_xz = T_m_c[:, [0, 2], 3]
    s_max = drive.s[-1] + 80.0
    ss = np.arange(0.0, s_max, 5.0)
    px, pz, _ = route.path.at(ss)
    route_pts = np.stack([px, pz], -1)
    blocks, edges = _street_edges_near(route_pts, 110.0)

    static = Primitives()
    for i, j in sorted(blocks):
        _add_block(static, seed, i, j)

    objects: list[SceneObject] = []
    specs = []  # (cls, size, poses, role, speed, colour, colour2)

    def moving_xz(poses):
        return poses[:, [0, 2], 3]

    def clear_of_others(xz: np.ndarray, min_dist: float, include_camera: bool = True) -> bool:
        for sp in specs:
            if sp[3] in ("parked",):
                continue
            if np.min(np.linalg.norm(moving_xz(sp[2]) - xz, axis=1)) < min_dist:
                return False
        return not (include_camera and np.min(np.linalg.norm(cam_xz - xz, axis=1)) < min_dist)

    if scenario in ("lead", "mixed"):
        cls, size = "car", (1.8, 1.5, 4.4)
        lx, lz, lpsi = route.path.at(drive.s + lead_gap)
        poses = _pose(lx, -size[1] / 2, lz, lpsi)
        specs.append((cls, size, poses, "lead", float(np.mean(drive.v)), _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))], None))

    if scenario in ("traffic", "mixed"):
        # crossing traffic at the intersections where the camera waits
        for inter in route.intersections:
            if not inter.stop:
                continue
            s_line = inter.s_stop_line
            wait = [f for f in range(frames) if abs(drive.s[f] - drive.s[min(f + 1, frames - 1)]) < 1e-6 and drive.s[f] > s_line - 40.0]
            if not wait:
                continue
            t_mid = 0.1 * wait[len(wait) // 2]
            cross_psi = inter.psi_in + np.pi / 2
            centre = np.asarray(inter.centre)
            for k, direction in enumerate((1.0, -1.0)):
                psi = cross_psi if direction > 0 else cross_psi + np.pi
                cls, size = _vehicle(rng, two_wheelers=True)
                v = rng.uniform(4.0, 6.0) if cls == "bicycle" else rng.uniform(7.0, 10.0)
                lane_pt = centre + right_of(psi) * LANE
                t_pass = t_mid - 0.9 * k + rng.uniform(-0.3, 0.3)
                along = v * (t - t_pass)
                xz = lane_pt + along[:, None] * heading(psi)
                if not clear_of_others(xz, 6.0, include_camera=False):
                    continue
                specs.append((cls, size, _pose(xz[:, 0], -size[1] / 2, xz[:, 1], psi), "crossing", v, _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))], None))
        # oncoming traffic on the streets the camera drives
        n_oncoming = max(2, frames // 25)
        for _ in range(n_oncoming * 3):
            if sum(1 for sp in specs if sp[3] == "oncoming") >= n_oncoming:
                break
            f_meet = int(rng.integers(0, frames))
            _, _, psi_c = route.path.at(drive.s[f_meet])
            psi_c = np.round(psi_c / (np.pi / 2)) * (np.pi / 2)
            psi = psi_c + np.pi
            cls, size = _vehicle(rng, two_wheelers=True)
            v = rng.uniform(4.0, 6.0) if cls == "bicycle" else rng.uniform(7.0, 12.0)
            # the street centre line through the camera's position, then its left lane
            street_pt = _snap_to_street(cam_xz[f_meet], psi_c)
            lane_pt = street_pt + right_of(psi) * LANE
            along = v * (t - t[f_meet]) + rng.uniform(-3.0, 3.0)
            xz = lane_pt + along[:, None] * heading(psi)
            # lanes are 3.5 m apart: passing the camera or the lead car is fine,
            # coming within 3 m of one (a left turn across its lane) is not
            if not clear_of_others(xz, 3.0):
                continue
            specs.append((cls, size, _pose(xz[:, 0], -size[1] / 2, xz[:, 1], psi), "oncoming", v, _CAR_COLOURS[rng.integers(len(_CAR_COLOURS))], None))
        # pedestrians pacing along sidewalks near the route
        n_ped = max(3, frames // 15)
        for _ in range(n_ped):
            f0 = int(rng.integers(0, frames))
            _, _, psi_c = route.path.at(drive.s[f0] + rng.uniform(5.0, 40.0))
            psi_c = np.round(psi_c / (np.pi / 2)) * (np.pi / 2)
            ahead = drive.s[f0] + rng.uniform(8.0, 40.0)
            ax, az, _ = route.path.at(ahead)
            street_pt = _snap_to_street(np.array([ax, az]), psi_c)
            side = rng.choice([-1.0, 1.0])
            lat = side * (ROAD_HALF + rng.uniform(1.6, 2.9))
            base = street_pt + right_of(psi_c) * lat
            v = rng.uniform(1.1, 1.6)
            walk_dir = rng.choice([-1.0, 1.0])
            span = 18.0
            u = v * t + rng.uniform(0, span)
            phase = np.mod(u, 2 * span)
            pos = np.where(phase < span, phase, 2 * span - phase) - span / 2
            going = np.where(phase < span, 1.0, -1.0) * walk_dir
            xz = base + (walk_dir * pos)[:, None] * heading(psi_c)
            psi = psi_c + np.where(going > 0, 0.0, np.pi)
            h = rng.uniform(1.6, 1.9)
            size = (0.5, h, 0.4)
            specs.append(
                ("person", size, _pose(xz[:, 0], -CURB_HEIGHT - h / 2, xz[:, 1], psi), "pedestrian", v,
                 _CLOTH_COLOURS[rng.integers(len(_CLOTH_COLOURS))], _CLOTH_COLOURS[rng.integers(len(_CLOTH_COLOURS))])
            )

    # parked cars along both curbs of nearby streets, clear of intersections
    # only on streets the route passes or touches: parked cars further away
    # would hide behind buildings, yet cost a line per frame in objects.txt
    near_edges = []
    for edge in sorted(edges):
        start, direction, length, _ = _edge_geometry(edge)
        rel = route_pts - start
        along = np.clip(rel @ direction, 0.0, length)
        dist = np.linalg.norm(rel - along[:, None] * direction, axis=1)
        if dist.min() < PARK_REACH:
            near_edges.append(edge)
    for edge in near_edges:
        erng = _block_rng(seed, edge[1], edge[2], 9 + (edge[0] == "ew"))
        start, direction, length, psi_edge = _edge_geometry(edge)
        for side in (-1.0, 1.0):
            if erng.random() < 0.25:
                continue
            a = 13.0 + erng.uniform(0.0, 4.0)
            normal = np.array([direction[1], -direction[0]]) * side
            while a < length - 13.0:
                cls, size = _vehicle(erng)
                if cls == "bus":
                    cls, size = "car", (1.8, 1.5, 4.5)
                if a + size[2] > length - 13.0:
                    break
                if erng.random() < 0.7:
                    c = start + direction * (a + size[2] / 2) + normal * PARK_LANE
                    psi = psi_edge + (0.0 if side > 0 else np.pi) + erng.normal(0, 0.02)
                    # a parked car sits still
                    poses = np.repeat(_pose(c[0], -size[1] / 2, c[1], psi)[None], frames, 0)
                    specs.append((cls, size, poses, "parked", 0.0, _CAR_COLOURS[erng.integers(len(_CAR_COLOURS))], None))
                a += size[2] + erng.uniform(0.8, 6.0)

    parts = Primitives()
    for k, (cls, size, poses, role, speed, colour, colour2) in enumerate(specs):
        obj = SceneObject(k + 1, cls, size, poses, role, speed)
        objects.append(obj)
        if cls == "car":
            _car_parts(parts, k, size, colour)
        elif cls == "bus":
            _bus_parts(parts, k, size, colour)
        elif cls == "truck":
            _truck_parts(parts, k, size, colour)
        elif cls == "person":
            _person_parts(parts, k, size, colour, colour2)
        elif cls in ("motorcycle", "bicycle"):
            rider = _CLOTH_COLOURS[(k * 7) % len(_CLOTH_COLOURS)]
            _two_wheeler_parts(parts, k, size, colour, rider, cls == "motorcycle")
        else:  # pragma: no cover - guarded by CLASSES
            raise ValueError(f"unknown class {cls!r}")
    return World(static, parts, objects, T_m_c)
