"""A small, fast ray caster for the simulated tabletop, rendering through the project's camera models.

Every pixel's ray comes from ``CameraModel.pixel_rays()`` (the model's own unprojection of the pixel
centre, computed once per camera), so the images agree with ``CameraModel.project`` by construction
and the fisheye's distortion is exact, not approximated by a mesh.

Scene: a textured table plane (z = 0), a floor below it, and a handful of analytic primitives, each
with a pose (primitive frame -> world):
- ``BOX``: a solid box with half extents (ex, ey, ez);
- ``HOLLOW``: an open-topped container (box, tray): outer half extents plus a wall/floor thickness;
- ``CYLINDER``: a solid cylinder along its local z, half extents (r, r, half height).

Speed (numpy only; see benchmarks/sim.py): per primitive, only the pixels of screen tiles whose
rays can meet its bounding sphere are tested (tile rays and their angular radii come from the camera
model, so the culling is correct for a fisheye too). The z-buffer is one int64 per pixel packing
(quantised ray depth << 16 | face index): a single ``np.minimum`` does both the depth test and the
face selection, without data-dependent branches. Shading is flat per face (a directional light plus
ambient), looked up from a per-frame colour table; cylinder sides use 16 normal bins.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from egoguide.common.camera_model import CameraModel

BOX, HOLLOW, CYLINDER = 0, 1, 2
SLOTS = 32  # face slots per primitive in the colour table
_SCALE = 1.0e5  # depth quantisation: 10 µm
_TMAX = 100.0  # metres
_MISS = np.int64(1) << np.int64(50)
_BG_Q = np.int64(int(_TMAX * _SCALE) + 1)
_CYL_BINS = 16

# Special face ids (after all primitive slots): background, table (two checker colours), floor, black.
_MAX_PRIMS = 128  # a tabletop scene has ~15; the colour table is rebuilt per scene, keep it small
FID_BG = _MAX_PRIMS * SLOTS
FID_TABLE0 = FID_BG + 1
FID_TABLE1 = FID_BG + 2
FID_FLOOR = FID_BG + 3
FID_BLACK = FID_BG + 4
_N_FIDS = FID_BG + 5


def _local_normals() -> dict[int, np.ndarray]:
    """Outward normals per face slot in the primitive frame, for each kind."""
    box = np.zeros((SLOTS, 3))
    axes = np.eye(3)
    for a in range(3):
        box[2 * a] = -axes[a]  # entered through the -e face
        box[2 * a + 1] = axes[a]
    hol = box.copy()
    for a in range(2):  # inner walls, seen from inside the cavity: normals point inwards
        hol[6 + 2 * a] = -axes[a]  # the +a inner wall (exit towards +a) faces -a
        hol[6 + 2 * a + 1] = axes[a]
    hol[10] = axes[2]  # the cavity floor faces up
    cyl = np.zeros((SLOTS, 3))
    cyl[0] = -axes[2]
    cyl[1] = axes[2]
    for b in range(_CYL_BINS):
        ang = -math.pi + (b + 0.5) * 2 * math.pi / _CYL_BINS
        cyl[2 + b] = (math.cos(ang), math.sin(ang), 0.0)
    return {BOX: box, HOLLOW: hol, CYLINDER: cyl}


_NORMALS = _local_normals()
_NORMAL_TABLE = np.stack([_NORMALS[k] for k in (BOX, HOLLOW, CYLINDER)])  # (kind, SLOTS, 3)
# Per-slot brightness: the inside of a container is darker (it gets less light), which also keeps its
# floor from blending with its rim when seen from straight above.
_SLOT_GAIN = np.ones((3, SLOTS))
_SLOT_GAIN[HOLLOW, 6:11] = 0.72


@dataclass
class TableSpec:
    """The table top: the plane z = 0 limited to [x0, x1] × [y0, y1], with a checker texture."""

    x0: float = 0.05
    x1: float = 0.95
    y0: float = -0.6
    y1: float = 0.6
    square: float = 0.05
    color0: tuple[int, int, int] = (196, 166, 126)
    color1: tuple[int, int, int] = (170, 140, 102)
    floor_z: float = -0.75
    floor_color: tuple[int, int, int] = (70, 72, 80)
    background: tuple[int, int, int] = (190, 200, 212)


@dataclass
class Scene:
    """The primitives of one moment, as arrays (built by the world; shared by all cameras)."""

    kinds: np.ndarray  # (n,) int
    poses: np.ndarray  # (n, 4, 4) primitive -> world
    half: np.ndarray  # (n, 3) half extents (cylinder: r, r, half height)
    colors: np.ndarray  # (n, 3) float 0..255
    walls: np.ndarray  # (n,) wall thickness of HOLLOW
    labels: np.ndarray  # (n,) int label written to the label image (0 = none)
    table: TableSpec = field(default_factory=TableSpec)
    light: np.ndarray = field(default_factory=lambda: np.array([0.35, 0.45, 0.82]))
    _lut: np.ndarray | None = None
    _label_lut: np.ndarray | None = None

    def __post_init__(self) -> None:
        if len(self.kinds) > _MAX_PRIMS:
            raise ValueError(f"at most {_MAX_PRIMS} primitives")
        self.light = np.asarray(self.light, dtype=float) / np.linalg.norm(self.light)

    def colour_table(self) -> tuple[np.ndarray, np.ndarray]:
        """(fids, 3) uint8 face colours and (fids,) labels; computed once per scene for all cameras."""
        if self._lut is None:
            n = len(self.kinds)
            lut = np.zeros((_N_FIDS, 3), dtype=np.uint8)
            labels = np.zeros(_N_FIDS, dtype=np.int16)
            if n:
                kinds = self.kinds.astype(np.intp)
                # n · L = (R n_local) · L = n_local · (Rᵀ L): rotate the light, not the 32 normals.
                light_local = np.einsum("nji,j->ni", self.poses[:, :3, :3], self.light)
                lam = np.clip(np.einsum("nsj,nj->ns", _NORMAL_TABLE[kinds], light_local), 0.0, 1.0)
                shade = (0.42 + 0.58 * lam) * _SLOT_GAIN[kinds]
                cols = np.clip(self.colors[:, None, :] * shade[..., None], 0, 255).astype(np.uint8)
                lut[: n * SLOTS] = cols.reshape(-1, 3)
                labels[: n * SLOTS] = np.repeat(self.labels.astype(np.int16), SLOTS)
            t = self.table
            up = 0.42 + 0.58 * max(0.0, float(self.light[2]))
            lut[FID_BG] = t.background
            lut[FID_TABLE0] = np.clip(np.array(t.color0) * up, 0, 255)
            lut[FID_TABLE1] = np.clip(np.array(t.color1) * up, 0, 255)
            lut[FID_FLOOR] = np.clip(np.array(t.floor_color) * up, 0, 255)
            lut[FID_BLACK] = 0
            self._lut, self._label_lut = lut, labels
        assert self._label_lut is not None
        return self._lut, self._label_lut


@dataclass
class Frame:
    rgb: np.ndarray  # (H, W, 3) uint8
    labels: np.ndarray | None = None  # (H, W) int16: primitive label per pixel (0: table/background)
    depth: np.ndarray | None = None  # (H, W) float32 distance along the ray (m); inf where nothing


class Renderer:
    """Renders scenes through one camera model at its image size."""

    def __init__(self, camera: CameraModel, tile: int | None = None) -> None:
        self.camera = camera
        H, W = camera.height, camera.width
        rays, valid = camera.pixel_rays()
        self.H, self.W = H, W
        self.rays = np.ascontiguousarray(np.moveaxis(rays, -1, 0)).astype(np.float32)  # (3, H, W)
        self.rays_flat = self.rays.reshape(3, -1)
        # Pixels outside the lens' image circle start with depth 0 and the black face: nothing wins them.
        init = np.full(H * W, (_BG_Q << 16) | FID_BG, dtype=np.int64)
        init[~valid.reshape(-1)] = FID_BLACK
        self._init_key = init
        # Culling tiles: for each tile its mean ray and the largest angle from it to any of its rays.
        ts = tile or max(4, int(math.ceil(max(H, W) / 12)))
        self.tile = ts
        ny, nx = -(-H // ts), -(-W // ts)
        cen = np.zeros((ny, nx, 3))
        rad = np.zeros((ny, nx))
        for j in range(ny):
            for i in range(nx):
                blk = rays[j * ts:(j + 1) * ts, i * ts:(i + 1) * ts].reshape(-1, 3)
                c = blk.mean(axis=0)
                c /= np.linalg.norm(c)
                cen[j, i] = c
                rad[j, i] = float(np.arccos(np.clip(blk @ c, -1.0, 1.0)).max()) + 1e-4
        self._tile_c = cen.reshape(-1, 3)
        self._tile_r = rad.reshape(-1)
        self._tny, self._tnx = ny, nx

    # Culling -----------------------------------------------------------------------------------
    def _rect(self, c_cam: np.ndarray, radius: float) -> tuple[int, int, int, int] | None:
        d = math.sqrt(float(c_cam @ c_cam))
        if d <= radius * 1.001:
            return (0, 0, self.W, self.H)
        beta = math.asin(radius / d)
        cosang = self._tile_c @ (c_cam / d)
        ok = cosang >= np.cos(np.minimum(beta + self._tile_r, math.pi))
        if not ok.any():
            return None
        ok = ok.reshape(self._tny, self._tnx)
        rows = np.flatnonzero(ok.any(axis=1))
        cols = np.flatnonzero(ok.any(axis=0))
        ts = self.tile
        return (int(cols[0]) * ts, int(rows[0]) * ts, min(self.W, (int(cols[-1]) + 1) * ts),
                min(self.H, (int(rows[-1]) + 1) * ts))

    # Rendering ---------------------------------------------------------------------------------
    def render(self, T_world_cam: np.ndarray, scene: Scene) -> np.ndarray:
        return self.render_frame(T_world_cam, scene).rgb

    def render_frame(self, T_world_cam: np.ndarray, scene: Scene, labels: bool = False,
                     depth: bool = False) -> Frame:
        key = self._trace(np.asarray(T_world_cam, dtype=np.float64), scene)
        lut, label_lut = scene.colour_table()
        fid = (key & 0xFFFF).astype(np.intp)
        rgb = lut.take(fid, axis=0).reshape(self.H, self.W, 3)
        out = Frame(rgb=rgb)
        if labels:
            out.labels = label_lut.take(fid).reshape(self.H, self.W)
        if depth:
            q = (key >> 16).astype(np.float64)
            dep = (q / _SCALE).astype(np.float32)
            dep[q >= _BG_Q] = np.inf
            out.depth = dep.reshape(self.H, self.W)
        return out

    def _trace(self, T: np.ndarray, scene: Scene) -> np.ndarray:
        R = T[:3, :3].astype(np.float32)
        o = T[:3, 3]
        key = self._init_key.copy()
        self._table(R, o, scene.table, key)
        key2 = key.reshape(self.H, self.W)
        Rc = T[:3, :3]
        for i in range(len(scene.kinds)):
            P = scene.poses[i]
            Rp = P[:3, :3]
            pp = P[:3, 3]
            h = scene.half[i]
            kind = int(scene.kinds[i])
            rad = math.sqrt(float(h @ h)) if kind != CYLINDER else math.hypot(float(h[0]), float(h[2]))
            rect = self._rect(Rc.T @ (pp - o), rad)
            if rect is None:
                continue
            u0, v0, u1, v1 = rect
            M = (Rp.T @ Rc).astype(np.float32)  # camera directions -> primitive directions
            op = Rp.T @ (o - pp)  # camera origin in the primitive frame
            d = np.einsum("ij,jhw->ihw", M, self.rays[:, v0:v1, u0:u1])
            base = i * SLOTS
            if kind == BOX:
                t, face, hit = _box(op, d, h)
            elif kind == HOLLOW:
                t, face, hit = _hollow(op, d, h, float(scene.walls[i]))
            else:
                t, face, hit = _cylinder(op, d, h)
            tq = (np.fmin(np.fmax(t, 0.0), _TMAX) * _SCALE).astype(np.int64)
            k = (tq << 16) | (face.astype(np.int64) + base)
            k |= (~hit).astype(np.int64) << 50
            sl = key2[v0:v1, u0:u1]
            np.minimum(sl, k, out=sl)
        return key

    def _table(self, R: np.ndarray, o: np.ndarray, tb: TableSpec, key: np.ndarray) -> None:
        w = R @ self.rays_flat  # world ray directions (3, N)
        wz = w[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = np.float32(1.0) / wz
        oz = float(o[2])
        if oz > 0:
            t = (-oz) * inv  # positive where the ray goes down
            x = o[0] + t * w[0]
            y = o[1] + t * w[1]
            on = (t > 0) & (x >= tb.x0) & (x <= tb.x1) & (y >= tb.y0) & (y <= tb.y1)
            s = 1.0 / tb.square
            par = (np.floor(x * s) + np.floor(y * s)).astype(np.int64) & 1
            tq = (np.fmin(np.fmax(t, 0.0), _TMAX) * _SCALE).astype(np.int64)
            k = (tq << 16) | (par + FID_TABLE0)
            k |= (~on).astype(np.int64) << 50
            np.minimum(key, k, out=key)
        if oz > tb.floor_z:
            tf = (tb.floor_z - oz) * inv
            hitf = tf > 0
            tq = (np.fmin(np.fmax(tf, 0.0), _TMAX) * _SCALE).astype(np.int64)
            k = (tq << 16) | FID_FLOOR
            k |= (~hitf).astype(np.int64) << 50
            np.minimum(key, k, out=key)


# Intersections (primitive frame; o: (3,) origin, d: (3, h, w) directions, not necessarily unit
# length but here they are, since M is a rotation) -> (t, face, hit) -------------------------------

def _safe_inv(d: np.ndarray) -> np.ndarray:
    # Never divide by an exact zero: 0 · inf would make NaN and poison the min/max below.
    return np.float32(1.0) / (d + np.copysign(np.float32(1e-9), d))


def _slabs(o: np.ndarray, inv: np.ndarray, lo: np.ndarray, hi: np.ndarray):
    ta = (lo - o)[:, None, None].astype(np.float32) * inv
    tb = (hi - o)[:, None, None].astype(np.float32) * inv
    return np.minimum(ta, tb), np.maximum(ta, tb)


def _box(o: np.ndarray, d: np.ndarray, h: np.ndarray):
    inv = _safe_inv(d)
    tmin, tmax = _slabs(o, inv, -h, h)
    tnear = np.maximum(np.maximum(tmin[0], tmin[1]), tmin[2])
    tfar = np.minimum(np.minimum(tmax[0], tmax[1]), tmax[2])
    hit = (tnear <= tfar) & (tnear > 0)
    neg = d < 0
    ex = tnear == tmin[0]
    ey = (tnear == tmin[1]) & ~ex
    ez = ~(ex | ey)
    face = ex * neg[0] + ey * (2 + neg[1]) + ez * (4 + neg[2])
    return tnear, face, hit


def _hollow(o: np.ndarray, d: np.ndarray, h: np.ndarray, wall: float):
    inv = _safe_inv(d)
    tmin, tmax = _slabs(o, inv, -h, h)
    tnear = np.maximum(np.maximum(tmin[0], tmin[1]), tmin[2])
    tfar = np.minimum(np.minimum(tmax[0], tmax[1]), tmax[2])
    hit_o = (tnear <= tfar) & (tfar > 0)
    neg = d < 0
    ex = tnear == tmin[0]
    ey = (tnear == tmin[1]) & ~ex
    ez = ~(ex | ey)
    face_o = ex * neg[0] + ey * (2 + neg[1]) + ez * (4 + neg[2])
    # Where does the ray enter the outer box (or start, if the camera is inside it)?
    te = np.fmax(tnear, 0.0)
    ix, iy = h[0] - wall, h[1] - wall
    floor = -h[2] + wall
    px = o[0] + te * d[0]
    py = o[1] + te * d[1]
    pz = o[2] + te * d[2]
    cav = (np.abs(px) < ix) & (np.abs(py) < iy) & (pz > floor)
    # Exit from the cavity (open upwards): inner x/y walls or the floor.
    ax = np.maximum((-ix - o[0]) * inv[0], (ix - o[0]) * inv[0])
    ay = np.maximum((-iy - o[1]) * inv[1], (iy - o[1]) * inv[1])
    az = (floor - o[2]) * inv[2]
    az = az + (d[2] >= 0) * np.float32(1e30)  # rising rays never meet the floor
    texit = np.minimum(np.minimum(ax, ay), az)
    zexit = o[2] + texit * d[2]
    fx = texit == ax
    fy = (texit == ay) & ~fx
    ff = ~(fx | fy)
    face_i = fx * (6 + neg[0]) + fy * (8 + neg[1]) + ff * 10
    cav_hit = cav & (texit > 0) & (zexit <= h[2])
    t = tnear + cav * (texit - tnear)
    face = face_o + cav * (face_i - face_o)
    hit = cav_hit | (~cav & hit_o & (tnear > 0))
    return t, face, hit


def _cylinder(o: np.ndarray, d: np.ndarray, h: np.ndarray):
    r, hh = float(h[0]), float(h[2])
    dx, dy, dz = d[0], d[1], d[2]
    a = dx * dx + dy * dy
    b = o[0] * dx + o[1] * dy
    c = float(o[0] * o[0] + o[1] * o[1] - r * r)
    disc = b * b - a * c
    big = np.float32(1e30)
    with np.errstate(invalid="ignore", divide="ignore"):
        ts = (-b - np.sqrt(np.fmax(disc, 0.0))) / (a + np.float32(1e-12))
    zs = o[2] + ts * dz
    side_ok = (disc >= 0) & (np.abs(zs) <= hh) & (ts > 0)
    inv = _safe_inv(dz)
    # The cap facing the camera: top when above it, bottom when below.
    cap_z = hh if o[2] > 0 else -hh
    tc = (cap_z - o[2]) * inv
    cx = o[0] + tc * dx
    cy = o[1] + tc * dy
    cap_ok = (cx * cx + cy * cy <= r * r) & (tc > 0)
    t_side = ts + (~side_ok) * big
    t_cap = tc + (~cap_ok) * big
    use_cap = t_cap < t_side
    t = np.minimum(t_side, t_cap)
    hit = side_ok | cap_ok
    nx = o[0] + ts * dx
    ny = o[1] + ts * dy
    b_ = ((np.arctan2(ny, nx) + math.pi) * (_CYL_BINS / (2 * math.pi))).astype(np.int64)
    b_ = np.minimum(b_, _CYL_BINS - 1)
    face = use_cap * (1 if o[2] > 0 else 0) + (~use_cap) * (2 + b_)
    return t, face, hit
