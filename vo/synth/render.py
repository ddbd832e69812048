"""Vectorised numpy ray caster for the synthetic street world.

Each pixel casts five rays: four on a 2x2 grid at (+-1/4, +-1/4) pixel for
anti-aliased colour (averaged), and one through the pixel centre for depth and
instance id, which are therefore exact for the surface seen at the centre
(never a blend of two surfaces). Ray directions have a camera-frame z
component of 1, so the ray parameter of a hit *is* the camera depth z.

Colour is shaded adaptively (see :meth:`Renderer._adaptive_colour`): the
two diagonal sub-samples everywhere, all four at geometric and texture edges.

Primitives are culled per frame by projecting their bounding boxes: only the
rays in a primitive's screen rectangle are tested, primitives are visited
front to back, and a primitive whose nearest possible depth lies behind
everything already hit in its rectangle is skipped.
"""

from __future__ import annotations

import numpy as np

from . import textures as tx
from .trajectory import BLOCK_PITCH, CURB_HEIGHT, ROAD_HALF
from .world import (
    BOX,
    CYL,
    MAT_BODY,
    MAT_BUILDING,
    MAT_BUS,
    MAT_CLOTH,
    MAT_FOLIAGE,
    MAT_GLASS,
    MAT_POLE,
    MAT_ROAD,
    MAT_SIDEWALK,
    MAT_SKIN,
    MAT_SKY,
    MAT_TRUNK,
    MAT_WHEEL,
    SPHERE,
    World,
)

NEAR = 0.05  #: nearest depth a surface may have (m)
FAR = 5000.0  #: rays that hit nothing nearer see the sky (m)
_SUN = np.array([0.38, -0.80, -0.46])
_SUN = (_SUN / np.linalg.norm(_SUN)).astype(np.float32)
_HAZE = np.array([0.74, 0.79, 0.85], np.float32)
#: sub-pixel sample offsets (du, dv); sample 0 is the pixel centre
SAMPLE_OFFSETS = np.array([[0.0, 0.0], [-0.25, -0.25], [0.25, -0.25], [-0.25, 0.25], [0.25, 0.25]], np.float32)


def _hash(a: np.ndarray, b: np.ndarray, c: np.ndarray | float) -> np.ndarray:
    """Deterministic pseudo-random value in [0, 1) per integer cell (a, b, c), float32."""
    with np.errstate(over="ignore"):
        h = np.asarray(a, np.float32).astype(np.int64).astype(np.uint32) * np.uint32(73856093)
        h ^= np.asarray(b, np.float32).astype(np.int64).astype(np.uint32) * np.uint32(19349663)
        h ^= np.asarray(np.asarray(c, np.float32) * 1000.0).astype(np.int64).astype(np.uint32) * np.uint32(83492791)
        h ^= h >> np.uint32(13)
        h *= np.uint32(1274126177)
        h ^= h >> np.uint32(16)
    return (h & np.uint32(0xFFFFFF)).astype(np.float32) * np.float32(1.0 / 16777216.0)


def _intersect_box(o, d, inv, lo, hi):
    """Slab test. d, inv: 3-tuples of (S, h, w) ray direction planes and their inverses."""
    near = far = None
    tns = []
    for k in range(3):
        t1 = (lo[k] - o[k]) * inv[k]
        t2 = (hi[k] - o[k]) * inv[k]
        tn = np.minimum(t1, t2)
        tns.append(tn)
        if near is None:
            near, far = tn, np.maximum(t1, t2)
        else:
            near = np.maximum(near, tn)
            far = np.minimum(far, np.maximum(t1, t2))
    ok = (far >= near) & (near > NEAR)

    def codes(mask):
        t = near[mask]
        axis = np.where(t == tns[0][mask], 0, np.where(t == tns[1][mask], 1, 2))
        dsel = np.choose(axis, [d[0][mask], d[1][mask], d[2][mask]])
        return (axis * 2 + (dsel > 0)).astype(np.int8)

    return np.where(ok, near, np.inf), codes


def _intersect_cyl(o, d, centre, radius, half, axis):
    a0, a1 = [k for k in range(3) if k != axis]
    ox, oz = o[a0] - centre[a0], o[a1] - centre[a1]
    oy = o[axis] - centre[axis]
    dx, dz, dy = d[a0], d[a1], d[axis]
    qa = dx * dx + dz * dz
    qb = 2.0 * (ox * dx + oz * dz)
    qc = ox * ox + oz * oz - radius * radius
    disc = qb * qb - 4.0 * qa * qc
    with np.errstate(divide="ignore", invalid="ignore"):
        t_side = (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * qa)
        y = oy + t_side * dy
        ok = (disc > 0) & (t_side > NEAR) & (np.abs(y) <= half)
        t = np.where(ok, t_side, np.inf)
        code = np.zeros(t.shape, np.int8)
        for cap, c_code in ((-half, 1), (half, 2)):
            tc = (cap - oy) / dy
            rx, rz = ox + tc * dx, oz + tc * dz
            okc = (tc > NEAR) & (rx * rx + rz * rz <= radius * radius) & (tc < t)
            t = np.where(okc, tc, t)
            code[okc] = c_code
    return t, lambda mask: code[mask]


def _intersect_sphere(o, d, centre, radius):
    ox, oy, oz = o[0] - centre[0], o[1] - centre[1], o[2] - centre[2]
    qa = d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
    qb = 2.0 * (ox * d[0] + oy * d[1] + oz * d[2])
    qc = ox * ox + oy * oy + oz * oz - radius * radius
    disc = qb * qb - 4.0 * qa * qc
    with np.errstate(invalid="ignore"):
        t = (-qb - np.sqrt(np.maximum(disc, 0.0))) / (2.0 * qa)
    ok = (disc > 0) & (t > NEAR)
    return np.where(ok, t, np.inf), lambda mask: np.zeros(int(mask.sum()), np.int8)


#: the 12 edges of a box as pairs of corner indices (corner index = 4*i + 2*j + k for lo/hi per axis)
_EDGES = np.array(
    [[c, c | bit] for bit in (1, 2, 4) for c in range(8) if not c & bit], np.int64
)


def _aabb_corners(lo: np.ndarray, hi: np.ndarray) -> np.ndarray:
    """(N, 3) lo/hi -> (N, 8, 3) corners."""
    sel = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)])
    return np.where(sel[None] == 0, lo[:, None, :], hi[:, None, :])


def _prim_bounds(kind: np.ndarray, geom: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    lo = np.zeros((len(kind), 3))
    hi = np.zeros((len(kind), 3))
    for n, (k, g) in enumerate(zip(kind, geom)):
        if k == BOX:
            lo[n], hi[n] = g[:3], g[3:6]
        elif k == CYL:
            ext = np.full(3, g[3])
            ext[int(g[5])] = g[4]
            lo[n], hi[n] = g[:3] - ext, g[:3] + ext
        else:
            lo[n], hi[n] = g[:3] - g[3], g[:3] + g[3]
    return lo, hi


class Renderer:
    """Renders frames of a :class:`~vo.synth.world.World` with pinhole intrinsics K.

    ``K``: 3x3 intrinsics in pixels of a ``width`` x ``height`` image, pixel
    centres at integer coordinates (OpenCV convention).
    """

    def __init__(self, world: World, K: np.ndarray, width: int, height: int):
        self.world = world
        self.K = np.asarray(K, np.float64)
        self.width, self.height = width, height
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        u, v = np.meshgrid(np.arange(width, dtype=np.float32), np.arange(height, dtype=np.float32))
        dirs = np.empty((len(SAMPLE_OFFSETS), height, width, 3), np.float32)
        for s, (du, dv) in enumerate(SAMPLE_OFFSETS):
            dirs[s, ..., 0] = (u + du - cx) / fx
            dirs[s, ..., 1] = (v + dv - cy) / fy
            dirs[s, ..., 2] = 1.0
        self.dirs_c = dirs
        st = world.static.arrays()
        pa = world.parts.arrays()
        self.n_static = len(st["kind"])
        # global primitive index: 0 = road plane, 1..n_static static, then parts
        cat = {k: np.concatenate([st[k], pa[k]]) for k in st}
        self.kind = np.concatenate([[BOX], cat["kind"]])
        self.geom = np.concatenate([np.zeros((1, 8)), cat["geom"]])
        self.geom32 = self.geom.astype(np.float32)
        self.material = np.concatenate([[MAT_ROAD], cat["material"]]).astype(np.int32)
        self.colour = np.concatenate([np.zeros((1, 3), np.float32), cat["colour"]])
        self.colour2 = np.concatenate([np.zeros((1, 3), np.float32), cat["colour2"]])
        self.param = np.concatenate([np.zeros((1, 4), np.float32), cat["param"]])
        self.obj = np.concatenate([[-1], cat["obj"]]).astype(np.int32)
        lo, hi = _prim_bounds(st["kind"], st["geom"])
        self.static_corners = _aabb_corners(lo, hi)
        plo, phi = _prim_bounds(pa["kind"], pa["geom"])
        self.part_corners = _aabb_corners(plo, phi)  # in object frames
        self.part_obj = pa["obj"]
        self.obj_ids = np.array([ob.id for ob in world.objects], np.int32)
        self.inst_of_prim = np.where(self.obj >= 0, self.obj_ids[np.maximum(self.obj, 0)] if len(self.obj_ids) else 0, 0).astype(np.uint16)

    # -- culling -------------------------------------------------------------
    def _rects(self, corners_c: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Screen rectangles [r0, r1, c0, c1] of boxes given by camera-frame corners (N, 8, 3).

        The box's 12 edges are clipped to z >= NEAR before projecting, so a
        building beside the camera gets its true (partial) rectangle.
        """
        z = corners_c[..., 2]
        zmin, zmax = z.min(1), z.max(1)
        a = corners_c[:, _EDGES[:, 0]]  # (N, 12, 3)
        b = corners_c[:, _EDGES[:, 1]]
        za, zb = a[..., 2:3], b[..., 2:3]
        with np.errstate(divide="ignore", invalid="ignore"):
            k = np.clip((NEAR - za) / (zb - za), 0.0, 1.0)
        a_c = np.where(za < NEAR, a + k * (b - a), a)
        b_c = np.where(zb < NEAR, b + (np.clip((NEAR - zb) / (za - zb), 0.0, 1.0)) * (a - b), b)
        valid = ~((za < NEAR) & (zb < NEAR))[..., 0]  # (N, 12)
        pts = np.concatenate([a_c, b_c], 1)  # (N, 24, 3)
        ok = np.concatenate([valid, valid], 1)
        fx, fy, cx, cy = self.K[0, 0], self.K[1, 1], self.K[0, 2], self.K[1, 2]
        zz = np.maximum(pts[..., 2], NEAR * 0.999)
        u = fx * pts[..., 0] / zz + cx
        v = fy * pts[..., 1] / zz + cy
        big = 1e9
        rect = np.stack(
            [
                np.floor(np.where(ok, v, big).min(1)) - 1,
                np.ceil(np.where(ok, v, -big).max(1)) + 2,
                np.floor(np.where(ok, u, big).min(1)) - 1,
                np.ceil(np.where(ok, u, -big).max(1)) + 2,
            ],
            1,
        )
        rect[:, :2] = np.clip(rect[:, :2], 0, self.height)
        rect[:, 2:] = np.clip(rect[:, 2:], 0, self.width)
        visible = (zmax > NEAR) & (rect[:, 1] > rect[:, 0]) & (rect[:, 3] > rect[:, 2]) & (zmin < FAR)
        return rect.astype(np.int64), zmin, visible

    # -- rendering -------------------------------------------------------------
    def render(self, frame: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Render one frame.

        Returns ``rgb`` uint8 (H, W, 3), ``depth`` float32 (H, W) camera z in
        metres (0 where the centre ray sees sky), ``instances`` uint16 (H, W).
        """
        T_m_c = self.world.T_m_c[frame]
        R = T_m_c[:3, :3].astype(np.float32)
        o = T_m_c[:3, 3].astype(np.float32)
        d = self.dirs_c @ R.T  # (S, H, W, 3) directions in the map
        S, H, W = d.shape[:3]
        tbuf = np.full((S, H, W), np.inf, np.float32)
        pid = np.full((S, H, W), -1, np.int32)
        code = np.zeros((S, H, W), np.int8)

        # road plane y = 0 (y points down; the camera is above, at y < 0)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_road = -o[1] / d[..., 1]
        road = (d[..., 1] > 0) & (t_road < FAR)
        tbuf[road] = t_road[road]
        pid[road] = 0
        code[road] = 3

        jobs = []
        Rm = T_m_c[:3, :3]
        corners_c = (self.static_corners - T_m_c[:3, 3]) @ Rm
        rect, zmin, vis = self._rects(corners_c)
        for n in np.nonzero(vis)[0]:
            jobs.append((zmin[n], "s", n + 1, rect[n]))
        obj_pose = np.stack([ob.poses[frame] for ob in self.world.objects]) if self.world.objects else np.zeros((0, 4, 4))
        if len(self.part_obj):
            pose = obj_pose[self.part_obj]
            cw = np.matmul(self.part_corners, pose[:, :3, :3].transpose(0, 2, 1)) + pose[:, None, :3, 3]
            orect, ozmin, ovis = self._rects((cw - T_m_c[:3, 3]) @ Rm)
            for n in np.nonzero(ovis)[0]:
                jobs.append((ozmin[n], "o", 1 + self.n_static + n, orect[n]))
        jobs.sort(key=lambda j: j[0])

        planes = np.ascontiguousarray(np.moveaxis(d, -1, 0))  # (3, S, H, W)
        with np.errstate(divide="ignore"):
            inv_planes = 1.0 / planes
        for zmin_j, what, n, (r0, r1, c0, c1) in jobs:
            tb = tbuf[:, r0:r1, c0:c1]
            if zmin_j > NEAR and tb.max() < zmin_j:
                continue  # hidden behind what is already drawn
            dr = planes[:, :, r0:r1, c0:c1]
            views = (tb, pid[:, r0:r1, c0:c1], code[:, r0:r1, c0:c1])
            if what == "s":
                self._cast(n, o, dr, inv_planes[:, :, r0:r1, c0:c1], views)
            else:
                ob = self.obj[n]
                Ro = obj_pose[ob, :3, :3].astype(np.float32)
                oo = (o - obj_pose[ob, :3, 3].astype(np.float32)) @ Ro
                do = [dr[0] * Ro[0, j] + dr[1] * Ro[1, j] + dr[2] * Ro[2, j] for j in range(3)]
                with np.errstate(divide="ignore"):
                    io = [1.0 / c for c in do] if self.kind[n] == BOX else None
                self._cast(n, oo, do, io, views)

        depth = np.where(pid[0] >= 0, tbuf[0], 0.0).astype(np.float32)
        inst = np.where(pid[0] >= 0, self.inst_of_prim[np.maximum(pid[0], 0)], 0).astype(np.uint16)
        rgb = self._adaptive_colour(o, d[1:], tbuf[1:], pid[1:], code[1:], obj_pose)
        rgb = np.clip(rgb * 255.0 + 0.5, 0, 255).astype(np.uint8)
        return rgb, depth, inst

    def _adaptive_colour(self, o, d, t, pids, codes, obj_pose) -> np.ndarray:
        """Anti-aliased colour (H, W, 3) from the four sub-pixel rays, shaded adaptively.

        Adaptive supersampling: the diagonal pair of sub-samples is shaded
        everywhere; the other two only where the pixel straddles a geometric
        edge (its sub-samples hit different primitives or faces) or where the
        diagonal pair's colours differ (a texture edge such as a lane
        marking). The result is the mean of the samples shaded, so smooth
        areas cost half.
        """
        n_s, h, w = pids.shape
        geo_edge = ~((pids == pids[0]).all(0) & (codes == codes[0]).all(0))
        need = np.zeros((n_s, h, w), bool)
        need[0] = need[3] = True
        need[1] = need[2] = geo_edge
        colour = np.zeros((n_s * h * w, 3), np.float32)
        flat_d, flat_t, flat_p, flat_c = d.reshape(-1, 3), t.reshape(-1), pids.reshape(-1), codes.reshape(-1)
        idx = np.nonzero(need.reshape(-1))[0]
        colour[idx] = self._shade(o, flat_d[idx], flat_t[idx], flat_p[idx], flat_c[idx], obj_pose)
        colour = colour.reshape(n_s, h, w, 3)
        texture_edge = (np.abs(colour[0] - colour[3]).max(-1) > 0.03) & ~geo_edge
        if texture_edge.any():
            more = np.zeros((n_s, h, w), bool)
            more[1] = more[2] = texture_edge
            idx = np.nonzero(more.reshape(-1))[0]
            colour.reshape(-1, 3)[idx] = self._shade(o, flat_d[idx], flat_t[idx], flat_p[idx], flat_c[idx], obj_pose)
            need |= more
        return colour.sum(0) / need.sum(0)[..., None].astype(np.float32)

    def _cast(self, p, o, d, inv, views) -> None:
        tb, pidv, codev = views
        k = self.kind[p]
        g = self.geom32[p]
        if k == BOX:
            t, codes = _intersect_box(o, d, inv, g[:3], g[3:6])
        elif k == CYL:
            t, codes = _intersect_cyl(o, d, g[:3], g[3], g[4], int(g[5]))
        else:
            t, codes = _intersect_sphere(o, d, g[:3], g[3])
        closer = t < tb
        if not closer.any():
            return
        tb[closer] = t[closer]
        pidv[closer] = p
        codev[closer] = codes(closer)

    # -- shading -----------------------------------------------------------
    def _normals(self, pids, codes, p_local):
        """Surface normals in each primitive's frame, (N, 3) float32."""
        n = np.zeros_like(p_local)
        kind = self.kind[pids]
        axis = (codes >> 1).astype(np.int64)
        sign = np.float32(1.0) - np.float32(2.0) * (codes & 1).astype(np.float32)
        rows = np.arange(len(pids))
        n[rows, axis] = sign  # boxes; overwritten below for the others
        ci = np.nonzero(kind == CYL)[0]
        if len(ci):
            g = self.geom32[pids[ci]]
            cax = g[:, 5].astype(np.int64)
            radial = p_local[ci] - g[:, :3]
            radial[np.arange(len(ci)), cax] = 0.0
            radial /= np.linalg.norm(radial, axis=1, keepdims=True) + 1e-9
            cap = codes[ci] > 0
            radial[cap] = 0.0
            radial[np.nonzero(cap)[0], cax[cap]] = np.where(codes[ci][cap] == 1, -1.0, 1.0)
            n[ci] = radial
        si = np.nonzero(kind == SPHERE)[0]
        if len(si):
            g = self.geom32[pids[si]]
            n[si] = (p_local[si] - g[:, :3]) / g[:, 3:4]
        return n

    def _shade(self, o, d, t, pids, codes, obj_pose) -> np.ndarray:
        """Colour of each ray, (N, 3) float32 in [0, ~1]."""
        out = np.empty((len(t), 3), np.float32)
        sky = pids < 0
        if np.any(sky):
            out[sky] = _sky(d[sky])
        # hits sorted by material, so each material works on one contiguous slice
        mat_all = np.where(sky, MAT_SKY, self.material[np.maximum(pids, 0)])
        order = np.argsort(mat_all, kind="stable")
        counts = np.bincount(mat_all, minlength=len(_MATERIALS) + 1)
        hit = order[counts[MAT_SKY]:]
        if len(hit) == 0:
            return out
        ph = pids[hit]
        th = t[hit]
        dh = d[hit]
        p_world = o + th[:, None] * dh
        obj = self.obj[ph]
        p_local = p_world
        on_obj = np.nonzero(obj >= 0)[0]
        if len(on_obj):
            p_local = p_world.copy()
            Ro = obj_pose[obj[on_obj], :3, :3].astype(np.float32)
            po = obj_pose[obj[on_obj], :3, 3].astype(np.float32)
            p_local[on_obj] = np.matmul((p_world[on_obj] - po)[:, None, :], Ro)[:, 0]
        ch = codes[hit]
        n_local = self._normals(ph, ch, p_local)
        n_world = n_local
        if len(on_obj):
            n_world = n_local.copy()
            n_world[on_obj] = np.matmul(Ro, n_local[on_obj][:, :, None])[:, :, 0]
        # size of a pixel on the surface, for texture filtering: range / fx / cos(incidence)
        dlen = np.sqrt(np.einsum("ij,ij->i", dh, dh))
        cos_inc = np.abs(np.einsum("ij,ij->i", n_world, dh)) / dlen
        fp = th * dlen
        fp *= np.float32(1.0 / self.K[0, 0])
        fp /= np.maximum(cos_inc, np.float32(0.08))
        albedo = np.empty((len(hit), 3), np.float32)
        start = 0
        for m in range(1, len(counts)):
            c = int(counts[m])
            if c == 0:
                continue
            sl = slice(start, start + c)
            albedo[sl] = _MATERIALS[m](self, p_local[sl], n_local[sl], ph[sl], ch[sl], fp[sl])
            start += c
        shade = n_world @ _SUN
        np.maximum(shade, 0.0, out=shade)
        shade *= np.float32(0.52)
        shade += np.float32(0.58)
        albedo *= shade[:, None]
        haze = np.exp(th * np.float32(-1.0 / 700.0))
        haze = np.float32(1.0) - haze
        albedo += (_HAZE - albedo) * haze[:, None]
        out[hit] = albedo
        return out


# -- materials: each maps (points, normals in the primitive's frame, prim ids, face codes)
# to an albedo (N, 3). Only positions enter, so colours are solid textures.


def _sky(d: np.ndarray) -> np.ndarray:
    up = -d[:, 1] / np.linalg.norm(d, axis=1)
    k = tx.smoothstep(-0.02, 0.45, up)[:, None]
    horizon = np.array([0.80, 0.85, 0.90], np.float32)
    zenith = np.array([0.42, 0.60, 0.86], np.float32)
    col = horizon * (1 - k) + zenith * k
    # clouds on a plane at infinity: a function of direction only
    with np.errstate(divide="ignore", invalid="ignore"):
        cu = d[:, 0] / np.maximum(-d[:, 1], 0.05)
        cv = d[:, 2] / np.maximum(-d[:, 1], 0.05)
    cloud = tx.smoothstep(0.1, 1.2, tx.fbm(cu * 20.0, cv * 20.0, 40.0, 3, tx.NOISE_B))[:, None]
    return (col * (1 - 0.7 * cloud) + 0.93 * 0.7 * cloud).astype(np.float32)


def _road(r: Renderer, p, n, pid, code, fp):
    x, z = p[:, 0], p[:, 2]
    base = 0.31 + 0.035 * tx.fbm(x, z, 3.0, 3, footprint=fp) + 0.03 * tx.fbm(x, z, 25.0, 2, tx.NOISE_B)
    grain = 0.03 * tx.sample(tx.NOISE_B, x * 24.0, z * 24.0) * tx.fade(fp, 4.0 / 24.0)
    base = base + grain
    lat_ns = x - np.round(x / BLOCK_PITCH) * BLOCK_PITCH
    lat_ew = z - np.round(z / BLOCK_PITCH) * BLOCK_PITCH
    on_ns = np.abs(lat_ns) < ROAD_HALF
    on_ew = np.abs(lat_ew) < ROAD_HALF
    paint = np.zeros_like(x, dtype=bool)
    for lat, along, other, on_self, on_other, east in (
        (lat_ns, z, lat_ew, on_ns, on_ew, False),
        (lat_ew, x, lat_ns, on_ew, on_ns, True),
    ):
        seg = on_self & ~on_other
        alat = np.abs(lat)
        dash = (alat < 0.07) & (np.mod(along, 9.0) < 3.5)
        edge = np.abs(alat - 3.5) < 0.06
        zebra = (np.abs(other) > 6.6) & (np.abs(other) < 9.4) & (alat < 5.6) & (np.mod(lat + 0.25, 1.0) < 0.5)
        # the stop line spans the incoming lane only; incoming lanes are on the right
        incoming = (other < 0) & (lat > 0) & (lat < 3.5) if not east else (other < 0) & (lat < 0) & (lat > -3.5)
        incoming |= (other > 0) & (lat < 0) & (lat > -3.5) if not east else (other > 0) & (lat > 0) & (lat < 3.5)
        stop = (np.abs(other) > 9.6) & (np.abs(other) < 10.0) & incoming
        paint |= seg & ((dash & (np.abs(other) > 10.0)) | (edge & (np.abs(other) > 9.4)) | zebra | stop)
    wear = 0.78 + 0.08 * tx.fbm(x, z, 1.5, 2, tx.NOISE_B, footprint=fp)
    gutter = np.minimum(ROAD_HALF - np.abs(lat_ns), ROAD_HALF - np.abs(lat_ew))
    base = base * (0.86 + 0.14 * tx.smoothstep(0.0, 0.5, np.where(on_ns & on_ew, 1.0, gutter)))
    g = np.where(paint, wear, base)
    return np.stack([g, g, g * 1.02], 1)


def _sidewalk(r: Renderer, p, n, pid, code, fp):
    x, z = p[:, 0], p[:, 2]
    g = r.geom32[pid]
    top = code == 3
    tile = 0.5
    gu, gv = np.mod(x, tile), np.mod(z, tile)
    grout = (np.minimum(gu, tile - gu) < 0.022) | (np.minimum(gv, tile - gv) < 0.022)
    tile_var = 0.05 * tx.fade(fp, 2 * tile) * (_hash(np.floor(x / tile), np.floor(z / tile), np.float32(3.0)) - 0.5)
    base = 0.60 + 0.05 * tx.fbm(x, z, 1.2, 3, footprint=fp) + tile_var
    base = np.where(grout, base * (1.0 - 0.22 * tx.fade(fp, tile)), base)
    edge = np.minimum.reduce([x - g[:, 0], g[:, 3] - x, z - g[:, 2], g[:, 5] - z])
    curb_top = edge < 0.28
    curb_col = 0.70 + 0.04 * tx.fbm(x + z, -p[:, 1], 0.8, 2, footprint=fp)
    val = np.where(top & ~curb_top, base, curb_col)
    val = np.where(top & curb_top, curb_col + 0.03 * tx.fbm(x, z, 0.6, 2, footprint=fp), val)
    return np.stack([val, val * 0.985, val * 0.96], 1)


def _building(r: Renderer, p, n, pid, code, fp):
    """Facades: plaster, brick or curtain-wall colour with a grid of windows, shops or a door."""
    g = r.geom32[pid]
    col = r.colour[pid]
    rnd = r.colour2[pid]
    prm = r.param[pid]
    floor_h, spacing, style, shop = prm[:, 0], prm[:, 1], prm[:, 2], prm[:, 3]
    axis = code // 2
    along_x = axis == 2  # a face normal to z runs along x
    ucoord = np.where(along_x, p[:, 0], p[:, 2])
    u = ucoord - np.where(along_x, g[:, 0], g[:, 2])
    width = np.where(along_x, g[:, 3] - g[:, 0], g[:, 5] - g[:, 2])
    v = -p[:, 1]  # height above the road
    height = -g[:, 1]
    plaster = 1.0 + 0.08 * tx.fbm(ucoord, v, 2.5, 3, footprint=fp) + 0.05 * tx.fbm(ucoord, v, 0.4, 2, tx.NOISE_B, footprint=fp)
    # rain streaks: noise stretched vertically, darker towards the ground
    plaster -= 0.06 * np.maximum(tx.fbm(ucoord * 3.0, v * 0.3, 3.0, 2, tx.NOISE_B, footprint=fp), 0.0)
    bi = np.nonzero(style == 1)[0]
    if len(bi):
        # bricks: 25 x 7.5 cm courses, offset every other row; only a shade change
        vb, ub = v[bi], ucoord[bi]
        row = np.floor(vb / 0.075)
        bu = ub / 0.25 + 0.5 * (row - 2 * np.floor(row / 2))
        bu -= np.floor(bu)
        fr = vb / 0.075 - row
        mortar = (bu < 0.08) | (fr < 0.15)
        fb = fp[bi]
        brick = 1.0 + 0.08 * tx.fade(fb, 0.5) * (_hash(row, np.floor(ub / 0.25), rnd[bi, 0]) - 0.5)
        plaster[bi] *= np.where(mortar, 1.0 - 0.12 * tx.fade(fb, 0.15), brick)
    floor = np.floor(v / floor_h)
    fv = v / floor_h - floor
    # string course at every floor line and a darker plinth
    plaster = np.where((floor >= 1) & (fv < 0.05), plaster * 0.82, plaster)
    albedo = col * plaster[:, None]

    n_cols = np.maximum(1.0, np.floor((width - 1.0) / spacing))
    cu = (u - (width - n_cols * spacing) / 2) / spacing
    colidx = np.floor(cu)
    fu = np.abs(cu - colidx - 0.5)
    inside = (colidx >= 0) & (colidx < n_cols) & (v < height - 0.9) & (axis != 1)
    office = style == 2
    ww = np.where(office, 0.43, np.where(style == 1, 0.21, 0.24))
    wv0 = np.where(office, 0.12, 0.30)
    wv1 = np.where(office, 0.92, 0.80)
    win = inside & (floor >= 1) & (fu < ww) & (fv > wv0) & (fv < wv1)
    ground = inside & (floor == 0)
    shopwin = ground & (shop > 0.5) & (fu < 0.44) & (fv > 0.12) & (fv < 0.78)
    door = ground & (shop < 0.5) & (colidx == np.floor(n_cols / 2)) & (fu < 0.2) & (fv < 0.72)
    plinth = (v < 0.45 + CURB_HEIGHT) & ~shopwin & ~door
    albedo[plinth] *= 0.7
    # window sills: a light ledge under each upper-floor window
    sill = inside & (floor >= 1) & (fu < ww + 0.04) & (fv > wv0 - 0.05) & (fv <= wv0) & ~office
    albedo[sill] = albedo[sill] * 0.4 + np.float32(0.5)
    wi = np.nonzero(win | shopwin | door)[0]
    if len(wi):
        refl = tx.fbm(ucoord[wi] * 0.7, v[wi], 6.0, 2, tx.NOISE_B)
        lit = _hash(colidx[wi], floor[wi], rnd[wi, 1])
        glass = np.stack([0.13 + 0.05 * refl, 0.16 + 0.06 * refl, 0.21 + 0.07 * refl], 1) * (0.8 + 0.5 * lit[:, None])
        curtain = np.array([0.62, 0.56, 0.46], np.float32) * (0.8 + 0.2 * lit[:, None])
        wcol = np.where((lit > 0.8)[:, None], curtain, glass)
        fw = fu[wi]
        fvw = fv[wi]
        frame = (fw > ww[wi] - 0.035) | (fvw < wv0[wi] + 0.03) | (fvw > wv1[wi] - 0.03)
        fw_k = ((frame & win[wi]) * tx.fade(fp[wi], 0.25))[:, None]
        wcol = wcol * (1.0 - fw_k) + np.array([0.85, 0.84, 0.80], np.float32) * fw_k
        s_i = shopwin[wi]
        wcol[s_i] = np.stack([0.25 + 0.2 * refl[s_i], 0.22 + 0.15 * rnd[wi[s_i], 2] + 0.1 * refl[s_i], 0.2 + 0.1 * refl[s_i]], 1)
        d_i = door[wi]
        wcol[d_i] = np.array([0.30, 0.20, 0.13], np.float32) * (1 + 0.1 * refl[d_i, None])
        albedo[wi] = wcol
    albedo[axis == 1] = (0.3, 0.28, 0.27)  # roofs
    return albedo


def _pole(r: Renderer, p, n, pid, code, fp):
    base = 0.40 + 0.04 * tx.fbm(p[:, 0] + p[:, 2], p[:, 1], 0.5, 2, footprint=fp)
    return np.stack([base, base * 1.02, base * 1.05], 1)


def _trunk(r: Renderer, p, n, pid, code, fp):
    g = r.geom32[pid]
    ang = np.arctan2(p[:, 2] - g[:, 2], p[:, 0] - g[:, 0]) * 0.14
    bark = 1.0 + 0.25 * tx.fbm(ang * 3.0, p[:, 1], 0.35, 3, footprint=fp)
    return r.colour[pid] * bark[:, None]


def _foliage(r: Renderer, p, n, pid, code, fp):
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    lam = 0.9
    leaves = (tx.fbm(x, y, lam, 3, footprint=fp) + tx.fbm(y + 11.0, z, lam, 3, tx.NOISE_B, footprint=fp) + tx.fbm(z, x + 5.0, lam, 3, footprint=fp)) / 1.7
    g = r.geom32[pid]
    below = np.clip((y - g[:, 1]) / g[:, 3], -1, 1)  # +1 at the bottom of the crown
    k = (0.85 + 0.35 * leaves) * (1.0 - 0.25 * np.maximum(below, 0))
    col = r.colour[pid] * k[:, None]
    col[:, 0] += 0.04 * tx.fbm(x, z, 2.0, 2, tx.NOISE_B)
    return col


def _body(r: Renderer, p, n, pid, code, fp):
    """Car (and truck cargo) body, in object coordinates: x right, y down, z forward."""
    g = r.geom32[pid]
    col = r.colour[pid].copy()
    w = r.param[pid, 0]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    paint = 1.0 + 0.03 * tx.fbm(x + z, y, 0.8, 2, footprint=fp)
    albedo = col * paint[:, None]
    h_rel = (y - g[:, 1]) / np.maximum(g[:, 4] - g[:, 1], 1e-3)  # 0 at the top of the body, 1 at its bottom
    axis = code // 2
    front = code == 4
    rear = code == 5
    side = axis == 0
    ax = np.abs(x)
    lamp = front & (ax > w / 2 - 0.55) & (ax < w / 2 - 0.12) & (h_rel > 0.12) & (h_rel < 0.40)
    grille = front & (ax < w / 2 - 0.6) & (h_rel > 0.2) & (h_rel < 0.55)
    tail = rear & (ax > w / 2 - 0.45) & (ax < w / 2 - 0.08) & (h_rel > 0.1) & (h_rel < 0.35)
    plate = (front | rear) & (ax < 0.26) & (h_rel > 0.45) & (h_rel < 0.62)
    trim = side & (h_rel > 0.72)
    seam = side & ((np.abs(z - 0.15) < 0.02) | (np.abs(z + 0.95) < 0.02)) & (h_rel > 0.05)
    bumper = (front | rear) & (h_rel > 0.65)
    albedo = np.where(grille[:, None], np.float32(0.08), albedo)
    albedo = np.where(bumper[:, None], albedo * 0.35 + 0.05, albedo)
    albedo = np.where(lamp[:, None], np.array([0.95, 0.94, 0.86], np.float32), albedo)
    albedo = np.where(tail[:, None], np.array([0.75, 0.06, 0.05], np.float32), albedo)
    albedo = np.where(plate[:, None], np.array([0.92, 0.92, 0.90], np.float32), albedo)
    albedo = np.where(trim[:, None], np.float32(0.1), albedo)
    albedo = np.where(seam[:, None], albedo * (1.0 - 0.5 * tx.fade(fp, 0.12))[:, None], albedo)
    return albedo


def _glass(r: Renderer, p, n, pid, code, fp):
    """Car cabin: glass with body-coloured roof and pillars."""
    g = r.geom32[pid]
    col = r.colour[pid]
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    h_rel = (y - g[:, 1]) / np.maximum(g[:, 4] - g[:, 1], 1e-3)
    refl = tx.fbm(x + 0.3 * z, y * 2.0, 1.2, 2, tx.NOISE_B, footprint=fp)
    glass = np.stack([0.09 + 0.03 * refl, 0.11 + 0.03 * refl, 0.14 + 0.04 * refl], 1) + (0.22 * (1 - h_rel))[:, None] * 0.4
    axis = code // 2
    pillar = ((axis == 0) & ((z - g[:, 2] < 0.12) | (g[:, 5] - z < 0.12) | (np.abs(z - (g[:, 2] + g[:, 5]) / 2) < 0.05)))
    pillar |= (axis == 2) & ((x - g[:, 0] < 0.1) | (g[:, 3] - x < 0.1))
    pillar |= h_rel < 0.06
    roof = axis == 1
    return np.where((roof | pillar)[:, None], col * (1.0 + 0.03 * refl[:, None]), glass).astype(np.float32)


def _wheel(r: Renderer, p, n, pid, code, fp):
    g = r.geom32[pid]
    rad = np.hypot(p[:, 1] - g[:, 1], p[:, 2] - g[:, 2]) / g[:, 3]
    rim = (code > 0) & (rad < 0.58)
    hub = (code > 0) & (rad < 0.15)
    val = np.where(rim, 0.55, 0.07) + 0.02 * tx.fbm(p[:, 1], p[:, 2], 0.2, 1, footprint=fp)
    val = np.where(hub, 0.3, val)
    return np.repeat(val[:, None], 3, 1)


def _bus(r: Renderer, p, n, pid, code, fp):
    """Bus or truck cab: paint with a window band (and a windscreen)."""
    g = r.geom32[pid]
    col = r.colour[pid]
    size_h = r.param[pid, 1]
    truck = r.param[pid, 3] > 0.5
    x, y, z = p[:, 0], p[:, 1], p[:, 2]
    hg = size_h / 2 - y  # height above the ground
    axis = code // 2
    paint = 1.0 + 0.03 * tx.fbm(x + z, y, 1.0, 2)
    albedo = col * paint[:, None]
    refl = tx.fbm(x + z, y, 1.5, 2, tx.NOISE_B)
    glass = np.stack([0.10 + 0.03 * refl, 0.12 + 0.03 * refl, 0.16 + 0.04 * refl], 1)
    band = np.where(truck, (hg > 1.6) & (hg < 2.5), (hg > 1.15) & (hg < 2.55))
    bay = np.mod(z, 1.4) > 0.12
    win_side = (axis == 0) & band & np.where(truck, g[:, 5] - z < 1.1, bay & (z - g[:, 2] > 0.8))
    win_front = (code == 4) & band & (np.abs(x) < g[:, 3] - 0.15)
    win_rear = (code == 5) & band & ~truck & (np.abs(x) < g[:, 3] - 0.3)
    albedo = np.where((win_side | win_front | win_rear)[:, None], glass, albedo)
    stripe = (axis == 0) & (hg > 0.8) & (hg < 0.95)
    albedo = np.where(stripe[:, None], albedo * 0.6, albedo)
    lamp = (code == 4) & (np.abs(x) > g[:, 3] - 0.45) & (hg > 0.55) & (hg < 0.8)
    albedo = np.where(lamp[:, None], np.array([0.95, 0.94, 0.86], np.float32), albedo)
    return albedo


def _cloth(r: Renderer, p, n, pid, code, fp):
    size_h = r.param[pid, 0]
    hg = size_h / 2 - p[:, 1]
    weave = 1.0 + 0.08 * tx.fbm(p[:, 0] + p[:, 2], p[:, 1], 0.3, 2, footprint=fp)
    col = np.where((hg < 0.88)[:, None], r.colour2[pid], r.colour[pid])
    shoe = hg < 0.08
    col = np.where(shoe[:, None], np.float32(0.08), col)
    return col * weave[:, None]


def _skin(r: Renderer, p, n, pid, code, fp):
    g = r.geom32[pid]
    hair = (p[:, 1] - g[:, 1]) < -0.02
    back = p[:, 2] - g[:, 2] < -0.02
    col = np.where((hair | back)[:, None], np.array([0.16, 0.11, 0.08], np.float32), r.colour[pid])
    return col


_MATERIALS = {
    MAT_ROAD: _road,
    MAT_SIDEWALK: _sidewalk,
    MAT_BUILDING: _building,
    MAT_POLE: _pole,
    MAT_TRUNK: _trunk,
    MAT_FOLIAGE: _foliage,
    MAT_BODY: _body,
    MAT_GLASS: _glass,
    MAT_WHEEL: _wheel,
    MAT_BUS: _bus,
    MAT_CLOTH: _cloth,
    MAT_SKIN: _skin,
}
assert MAT_SKY not in _MATERIALS
