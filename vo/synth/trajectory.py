"""Camera route, speed profile and poses through the street grid.

Frames used here (see ``docs/synth.md``):

* map frame ``m``: x east, y down, z north, metres; the road surface is the
  plane y = 0 and streets run along x and z on a square grid of pitch
  :data:`BLOCK_PITCH` (street centre lines at x = i*P and z = j*P).
* camera frame ``c``: x right, y down, z forward (KITTI/OpenCV).

The camera drives on the right-hand lane, turns at intersections on circular
arcs, brakes to a stop at some stop lines and accelerates away, with a speed
profile integrated at 10 Hz and small, smooth pitch/roll/height/yaw motions
(pitch and roll follow the longitudinal and lateral accelerations, as a car's
suspension does).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

BLOCK_PITCH = 70.0  #: distance between parallel street centre lines (m)
ROAD_HALF = 6.0  #: half width of the carriageway: two 3.5 m lanes + 2.5 m parking (m)
SIDEWALK = 3.5  #: sidewalk width (m)
CURB_HEIGHT = 0.15  #: sidewalk top above the road (m)
LANE = 1.75  #: lateral offset of a driving lane's centre from the street centre line (m)
PARK_LANE = 4.75  #: lateral offset of parked cars' centres (m)
STOP_LINE = 10.0  #: stop line distance before an intersection centre (m)
CAMERA_HEIGHT = 1.65  #: camera above the road, as KITTI's (m)
FRAME_DT = 0.1  #: 10 Hz, as KITTI (s)

R_RIGHT = 6.0  #: radius of a right turn (m)
R_LEFT = 10.0  #: radius of a left turn (m)


def heading(psi: float | np.ndarray) -> np.ndarray:
    """Unit forward vector (x, z) in the map for yaw ``psi`` (0 = north, +pi/2 = east)."""
    return np.stack([np.sin(psi), np.cos(psi)], -1)


def right_of(psi: float | np.ndarray) -> np.ndarray:
    """Unit right vector (x, z) for yaw ``psi``."""
    return np.stack([np.cos(psi), -np.sin(psi)], -1)


def rot_y(a: float | np.ndarray) -> np.ndarray:
    """Rotation about the (down-pointing) y axis: yaw. Shape (..., 3, 3)."""
    a = np.asarray(a, np.float64)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, z, s], -1), np.stack([z, o, z], -1), np.stack([-s, z, c], -1)], -2)


def rot_x(a: float | np.ndarray) -> np.ndarray:
    """Rotation about x: pitch (positive tilts the forward axis up, towards -y)."""
    a = np.asarray(a, np.float64)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([o, z, z], -1), np.stack([z, c, -s], -1), np.stack([z, s, c], -1)], -2)


def rot_z(a: float | np.ndarray) -> np.ndarray:
    """Rotation about z: roll."""
    a = np.asarray(a, np.float64)
    c, s = np.cos(a), np.sin(a)
    z, o = np.zeros_like(a), np.ones_like(a)
    return np.stack([np.stack([c, -s, z], -1), np.stack([s, c, z], -1), np.stack([z, z, o], -1)], -2)


@dataclass
class Path:
    """A planar path sampled densely by arc length (m): positions (x, z) and yaw."""

    s: np.ndarray
    x: np.ndarray
    z: np.ndarray
    psi: np.ndarray

    def at(self, s: np.ndarray | float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(x, z, psi) at arc length(s) ``s``; beyond the ends the path extends straight."""
        s = np.asarray(s, np.float64)
        x = np.interp(s, self.s, self.x)
        z = np.interp(s, self.s, self.z)
        psi = np.interp(s, self.s, self.psi)
        for idx, beyond in ((-1, s > self.s[-1]), (0, s < self.s[0])):
            if np.any(beyond):
                h = heading(self.psi[idx])
                x = np.where(beyond, self.x[idx] + h[0] * (s - self.s[idx]), x)
                z = np.where(beyond, self.z[idx] + h[1] * (s - self.s[idx]), z)
        return x, z, psi


class _PathBuilder:
    def __init__(self, x: float, z: float, psi: float, step: float = 0.05):
        self.step = step
        self.s, self.x, self.z, self.psi = [0.0], [x], [z], [psi]

    @property
    def length(self) -> float:
        return self.s[-1]

    def straight(self, length: float) -> None:
        n = max(1, int(np.ceil(length / self.step)))
        x0, z0, p0, s0 = self.x[-1], self.z[-1], self.psi[-1], self.s[-1]
        h = heading(p0)
        for k in range(1, n + 1):
            d = length * k / n
            self.s.append(s0 + d)
            self.x.append(x0 + h[0] * d)
            self.z.append(z0 + h[1] * d)
            self.psi.append(p0)

    def arc(self, radius: float, angle: float) -> None:
        """Circular arc; angle > 0 turns right (yaw increases)."""
        length = radius * abs(angle)
        n = max(2, int(np.ceil(length / self.step)))
        x0, z0, p0, s0 = self.x[-1], self.z[-1], self.psi[-1], self.s[-1]
        sgn = np.sign(angle)
        r0 = right_of(p0)
        cx, cz = x0 + sgn * radius * r0[0], z0 + sgn * radius * r0[1]
        for k in range(1, n + 1):
            phi = angle * k / n
            r = right_of(p0 + phi)
            self.s.append(s0 + length * k / n)
            self.x.append(cx - sgn * radius * r[0])
            self.z.append(cz - sgn * radius * r[1])
            self.psi.append(p0 + phi)

    def build(self) -> Path:
        return Path(*(np.asarray(a, np.float64) for a in (self.s, self.x, self.z, self.psi)))


@dataclass
class Intersection:
    """One intersection on the route: where, what the camera does there."""

    centre: tuple[float, float]  #: (x, z) of the intersection centre
    psi_in: float  #: camera yaw approaching it
    turn: str  #: "left", "right" or "straight"
    s_stop_line: float  #: arc length of the stop line on the camera's path
    stop: bool  #: whether the camera (and lead car) stops there
    s_turn: tuple[float, float] | None = None  #: arc-length span of the turn arc


@dataclass
class Route:
    """The camera's planned route: path, intersections and legs."""

    path: Path
    intersections: list[Intersection] = field(default_factory=list)


def plan_route(
    rng: np.random.Generator,
    length: float,
    start_before: float,
    stop_probability: float,
) -> Route:
    """Plan a route of at least ``length`` metres on the street grid.

    The camera starts northbound on the street x = 0, in the right lane,
    ``start_before`` metres before the stop line of the intersection at
    (0, 0). At the first intersection it always stops and turns (so that every
    sequence has a stop and a turn); later ones are random.
    """
    z_start = -STOP_LINE - start_before
    pb = _PathBuilder(LANE, z_start, 0.0)
    inters: list[Intersection] = []
    first = True
    while pb.length < length:
        psi = pb.psi[-1]
        h = heading(psi)
        along = pb.x[-1] * h[0] + pb.z[-1] * h[1]
        lateral_pos = np.array([pb.x[-1], pb.z[-1]]) - along * h
        c_along = BLOCK_PITCH * np.ceil((along + STOP_LINE + 0.5) / BLOCK_PITCH)
        centre = lateral_pos - right_of(psi) * LANE + c_along * h
        if first:
            turn = ["left", "right"][int(rng.integers(2))]
            stop = True
        else:
            turn = ["left", "right", "straight"][int(rng.choice(3, p=[0.3, 0.3, 0.4]))]
            stop = bool(rng.random() < stop_probability)
        first = False
        s_stop_line = pb.length + (c_along - STOP_LINE - along)
        if turn == "straight":
            pb.straight(c_along + BLOCK_PITCH * 0.2 - along)
            inters.append(Intersection(tuple(centre), psi, turn, s_stop_line, stop))
            continue
        radius = R_RIGHT if turn == "right" else R_LEFT
        # the arc ends on the target street's right lane
        arc_start = c_along - LANE - radius if turn == "right" else c_along + LANE - radius
        pb.straight(arc_start - along)
        s0 = pb.length
        pb.arc(radius, np.pi / 2 if turn == "right" else -np.pi / 2)
        inters.append(Intersection(tuple(centre), psi, turn, s_stop_line, stop, (s0, pb.length)))
        pb.straight(2.0)
    pb.straight(30.0)
    return Route(pb.build(), inters)


@dataclass
class Drive:
    """The camera's motion along the route, one entry per frame."""

    s: np.ndarray  #: arc length (m), (F,)
    v: np.ndarray  #: speed (m/s), (F,)
    a: np.ndarray  #: longitudinal acceleration (m/s^2), (F,)
    stops: list[tuple[int, int]]  #: (first, last) frame of each stop: frames first..last stand still


def simulate_drive(
    rng: np.random.Generator,
    route: Route,
    frames: int,
    stop_offset: float,
    cruise: float = 10.0,
) -> Drive:
    """Integrate a speed profile along ``route`` at 10 Hz.

    ``stop_offset``: how far behind a stop line the camera halts (m), so a
    lead car can stand at the line. The driver cruises at ``cruise`` m/s
    (1 m per frame, like KITTI), slows for turns, brakes at up to 3.5 m/s^2,
    holds each stop for a few frames and accelerates at 2.5 m/s^2.
    """
    brake, accel = 3.5, 2.5
    turn_speed = {"right": 4.5, "left": 5.5}
    stops = [(i.s_stop_line - stop_offset, int(rng.integers(5, 9))) for i in route.intersections if i.stop]
    turns = [(i.s_turn, turn_speed[i.turn]) for i in route.intersections if i.s_turn is not None]
    sub = 10
    dt = FRAME_DT / sub
    s, v = 0.0, cruise
    hold = 0
    s_out, v_out, a_out = [], [], []
    stop_idx = 0
    for _ in range(frames):
        s_out.append(s)
        v_out.append(v)
        v_before = v
        if hold > 0:
            hold -= 1
            a_out.append(0.0)
            continue
        for _ in range(sub):
            target = cruise
            for (s_a, s_b), vt in turns:
                if s < s_b:
                    target = min(target, np.sqrt(vt**2 + 2 * brake * max(0.0, s_a - s)))
            if stop_idx < len(stops):
                s_stop = stops[stop_idx][0]
                target = min(target, np.sqrt(2 * brake * max(0.0, s_stop - s)))
            v = max(target, v - 1.3 * brake * dt) if target < v else min(target, v + accel * dt)
            s += v * dt
            if stop_idx < len(stops) and stops[stop_idx][0] - s < 0.05 and v < 0.3:
                v = 0.0
                break
        if stop_idx < len(stops) and v == 0.0:
            hold = stops[stop_idx][1]
            stop_idx += 1
        a_out.append((v - v_before) / FRAME_DT)
    s_arr = np.array(s_out)
    still = np.abs(np.diff(s_arr)) < 1e-9  # frame f and f+1 at the same place
    stop_runs: list[tuple[int, int]] = []
    f = 0
    while f < len(still):
        if still[f]:
            g = f
            while g + 1 < len(still) and still[g + 1]:
                g += 1
            stop_runs.append((f, g + 1))  # frames f..g+1 share one position
            f = g + 1
        f += 1
    return Drive(s_arr, np.array(v_out), np.array(a_out), stop_runs)


def smooth_noise(rng: np.random.Generator, n: int, amplitude: float, periods=(4.0, 1.7, 0.9)) -> np.ndarray:
    """Sum of sinusoids with random phases: smooth, zero-mean jitter, (n,), periods in seconds."""
    t = np.arange(n) * FRAME_DT
    out = np.zeros(n)
    for p in periods:
        out += np.sin(2 * np.pi * t / (p * rng.uniform(0.8, 1.25)) + rng.uniform(0, 2 * np.pi))
    return amplitude * out / np.sqrt(len(periods) / 2)


def _noise_along(rng: np.random.Generator, s: np.ndarray, amplitude: float, periods) -> np.ndarray:
    """Smooth zero-mean jitter as a function of arc length ``s`` (periods in metres)."""
    out = np.zeros(len(s))
    for p in periods:
        out += np.sin(2 * np.pi * s / (p * rng.uniform(0.8, 1.25)) + rng.uniform(0, 2 * np.pi))
    return amplitude * out / np.sqrt(len(periods) / 2)


def camera_poses(rng: np.random.Generator, route: Route, drive: Drive) -> np.ndarray:
    """Map-frame camera poses T_m_c for every frame, (F, 4, 4).

    Yaw follows the path tangent plus jitter; pitch follows the longitudinal
    acceleration (the nose dips when braking) and roll the lateral
    acceleration v^2 * curvature, each plus smooth jitter of a fraction of a
    degree; height 1.65 m plus a centimetre of suspension motion.
    """
    n = len(drive.s)
    x, z, psi = route.path.at(drive.s)
    _, _, psi_ahead = route.path.at(drive.s + 0.5)
    curvature = (psi_ahead - psi) / 0.5
    a_lat = drive.v**2 * curvature
    # accelerations are smoothed because a suspension lags them
    kernel = np.array([0.25, 0.5, 0.25])
    a_lon = np.convolve(np.pad(drive.a, 1, mode="edge"), kernel, "valid")
    # a standing car keeps its place and heading and barely shakes: lateral
    # wander and yaw jitter are functions of the distance driven, the rest
    # is damped at low speed
    moving = 0.1 + 0.9 * np.clip(drive.v / 5.0, 0.0, 1.0)
    pitch = 0.004 * a_lon + moving * smooth_noise(rng, n, np.deg2rad(0.3))
    roll = -0.003 * a_lat + moving * smooth_noise(rng, n, np.deg2rad(0.25))
    yaw = psi + _noise_along(rng, drive.s, np.deg2rad(0.25), (40.0, 17.0, 9.0))
    lateral = _noise_along(rng, drive.s, 0.05, (60.0, 30.0))
    height = CAMERA_HEIGHT + moving * smooth_noise(rng, n, 0.01, periods=(1.1, 0.6))
    r = right_of(psi)
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = rot_y(yaw) @ rot_x(pitch) @ rot_z(roll)
    T[:, 0, 3] = x + lateral * r[:, 0]
    T[:, 1, 3] = -height
    T[:, 2, 3] = z + lateral * r[:, 1]
    return T
