"""A closed, textured 3D scene for the simulator: a room (floor, ceiling, four walls) with boxes on the floor.

Every surface is a planar rectangle carrying a texture image (random multi-scale noise, rectangles, blobs
and a top layer of high-contrast "marker" squares). The markers' corners are the scene's **landmarks**:
their 3D positions are exact, so a front end's detections can be checked against truth.

Geometry of a textured rectangle ("tile"): origin ``O`` (a corner), unit axes ``e_u`` (texture columns) and
``e_v`` (texture rows), texel size ``s`` [m]. The texture's *edge* coordinates ``(x, y)`` (pixel ``j`` covers
``[j, j+1)``) map to ``O + s·x·e_u + s·y·e_v``; the visible side is ``n = e_u × e_v``. Large surfaces are
cut into tiles of at most :data:`TILE_M` metres, each with a mip-map pyramid (2x2 box filter, which keeps
pixel centres aligned), so that the renderer can pick a resolution per tile.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from vio.errors import ConfigError

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

#: Largest tile edge [m].
TILE_M = 2.0
#: Texel size of the room surfaces and of the boxes [m].
ROOM_TEXEL_M = 0.008
BOX_TEXEL_M = 0.005
#: Number of mip-map levels kept per tile.
MIP_LEVELS = 6
#: Texels of padding around each tile (copied from the neighbouring texture), against cracks.
PAD = 2


@dataclass
class Tile:
    """One textured rectangle (see the module docstring). ``levels[L]`` is the texture at 1/2^L resolution,
    including ``PAD·2^-L`` texels of padding; ``corners`` (4, 3) are the padded rectangle's corners."""

    O: Array
    e_u: Array
    e_v: Array
    texel_m: float
    levels: list[NDArray[np.uint8]]
    corners: Array
    surface: int
    box: int = -1
    mean_gray: int = 128

    @property
    def normal(self) -> Array:
        return np.cross(self.e_u, self.e_v)


@dataclass
class Box:
    """An oriented box: ``center`` (3,), axes ``R`` (3, 3) (columns in G), half extents ``half`` (3,)."""

    center: Array
    R: Array
    half: Array


@dataclass
class Scene:
    """Tiles, boxes and landmarks; ``room_min``/``room_max`` are the room's corners."""

    tiles: list[Tile]
    boxes: list[Box]
    landmarks: Array                 # (M, 3) corner positions in G
    landmark_normals: Array          # (M, 3) the carrying surface's visible side
    landmark_surface: NDArray[np.int64]
    landmark_box: NDArray[np.int64]  # -1 for room surfaces
    room_min: Array
    room_max: Array
    seed: int = 0
    info: dict = field(default_factory=dict)

    @property
    def num_landmarks(self) -> int:
        return int(self.landmarks.shape[0])

    def occluded(self, p_cam: Array, points: Array) -> NDArray[np.bool_]:
        """Whether the segment from ``p_cam`` to each point (M, 3) is blocked by a box.

        Slab test per box; an intersection within 1 mm of the point itself does not count (a point on a
        box face that faces the camera is visible).
        """
        pts = np.asarray(points, dtype=float).reshape(-1, 3)
        if not self.boxes or pts.shape[0] == 0:
            return np.zeros(pts.shape[0], dtype=bool)
        C = np.array([b.center for b in self.boxes])              # (B, 3)
        R = np.array([b.R for b in self.boxes])                   # (B, 3, 3)
        half = np.array([b.half for b in self.boxes])             # (B, 3)
        d = pts - p_cam
        dist = np.linalg.norm(d, axis=1)
        o = np.einsum("bj,bjk->kb", p_cam - C, R)[:, :, None]    # ray origin in each box frame (3, B, 1)
        dl = np.einsum("mj,bjk->kbm", d, R)                       # ray direction, t in [0, 1] (3, B, M)
        hb = half.reshape(-1, 3).T[:, :, None]                    # (3, B, 1)
        tmin = np.full(dl.shape[1:], -np.inf)
        tmax = np.full(dl.shape[1:], np.inf)
        with np.errstate(divide="ignore", invalid="ignore"):
            for k in range(3):                                    # slabs, axis by axis (elementwise, fast)
                inv = 1.0 / dl[k]
                t1 = (-hb[k] - o[k]) * inv
                t2 = (hb[k] - o[k]) * inv
                lo, hi = np.minimum(t1, t2), np.maximum(t1, t2)
                # a ray parallel to the slab (0 · inf = nan) is inside it iff |o| <= half
                par = dl[k] == 0.0
                inside = np.broadcast_to(np.abs(o[k]) <= hb[k], par.shape)
                lo = np.where(par, np.where(inside, -np.inf, np.inf), lo)
                hi = np.where(par, np.where(inside, np.inf, -np.inf), hi)
                tmin = np.maximum(tmin, lo)
                tmax = np.minimum(tmax, hi)
        eps = 1e-3 / np.maximum(dist, 1e-9)
        hit = (tmax >= tmin) & (tmax > 0) & (tmin < 1.0 - eps)
        return np.any(hit, axis=0)

    def visible_landmarks(self, R_GC: Array, p_GC: Array, camera, max_range_m: float = 20.0,
                          border_px: float = 2.0, max_incidence_deg: float = 80.0
                          ) -> tuple[NDArray[np.int64], Array]:
        """Indices of landmarks camera ``(R_GC, p_GC)`` sees, and their pixels (raw, distorted).

        Visible = in front (``Z > 5 cm``), within ``max_range_m``, on the surface's visible side with an
        incidence below ``max_incidence_deg``, inside the image (``border_px``) and not occluded by a box.
        """
        X = self.landmarks
        d = X - p_GC
        dist = np.linalg.norm(d, axis=1)
        P_C = d @ R_GC
        cos_inc = -np.sum(d * self.landmark_normals, axis=1) / np.maximum(dist, 1e-9)
        ok = (P_C[:, 2] > 0.05) & (dist < max_range_m) & (cos_inc > np.cos(np.radians(max_incidence_deg)))
        idx = np.flatnonzero(ok)
        if idx.size == 0:
            return idx, np.zeros((0, 2))
        uv = camera.project(P_C[idx])
        # the distortion polynomial folds back far outside the image: require the undistorted point to be
        # inside the image's undistorted field of view too
        inside = camera.in_image(uv, border_px) & _within_fov(camera, P_C[idx])
        idx, uv = idx[inside], uv[inside]
        vis = ~self.occluded(p_GC, X[idx])
        return idx[vis], uv[vis]


def _within_fov(camera, P_C: Array) -> NDArray[np.bool_]:
    lim = getattr(camera, "_vio_fov_limits", None)
    if lim is None:
        u, v = np.meshgrid(np.linspace(0, camera.width - 1, 64), np.linspace(0, camera.height - 1, 48))
        xy = camera.pixel_to_normalized(np.stack([u.ravel(), v.ravel()], -1))
        xy = xy[np.all(np.isfinite(xy), axis=1)]          # fisheye pixels beyond 90° do not undistort
        lim = (xy[:, 0].min(), xy[:, 0].max(), xy[:, 1].min(), xy[:, 1].max())
        try:
            camera._vio_fov_limits = lim
        except AttributeError:  # pragma: no cover - frozen camera classes
            pass
    x, y = P_C[:, 0] / P_C[:, 2], P_C[:, 1] / P_C[:, 2]
    m = 0.02
    return (x > lim[0] - m) & (x < lim[1] + m) & (y > lim[2] - m) & (y < lim[3] + m)


# ----------------------------------------------------------------------------------------------
# textures
# ----------------------------------------------------------------------------------------------
def make_texture(h: int, w: int, texel_m: float, rng: np.random.Generator, base: float = 128.0,
                 marker_cell_m: float = 0.3, marker_prob: float = 0.6) -> tuple[NDArray[np.uint8], Array]:
    """A ``h x w`` texture and its marker corners (K, 2) in edge coordinates ``(x, y)``.

    Layers: multi-octave smooth noise (1 m, 25 cm, 6 cm), random rectangles (2-40 cm), discs, and a top
    layer of non-overlapping high-contrast squares (5-18 cm, one per ``marker_cell_m`` cell at most, each in a
    3 cm quiet zone; every third one a 2x2 or 3x3 checker) whose corners (checkers: all grid points, inner
    X-corners included) are returned.
    """
    import cv2

    img = np.full((h, w), base, dtype=np.float32)
    for scale_m, amp in ((1.0, 28.0), (0.25, 16.0), (0.06, 8.0)):
        gh = max(2, int(h * texel_m / scale_m) + 2)
        gw = max(2, int(w * texel_m / scale_m) + 2)
        small = rng.normal(0.0, amp, (gh, gw)).astype(np.float32)
        img += cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    area = h * w * texel_m * texel_m
    n_rect = int(area * 20) + 1
    sizes = np.exp(rng.uniform(np.log(0.02), np.log(0.4), (n_rect, 2))) / texel_m
    x0 = rng.uniform(-0.1 * w, w, n_rect)
    y0 = rng.uniform(-0.1 * h, h, n_rect)
    vals = rng.uniform(10, 245, n_rect)
    for i in range(n_rect):
        cv2.rectangle(img, (int(x0[i]), int(y0[i])), (int(x0[i] + sizes[i, 0]), int(y0[i] + sizes[i, 1])),
                      float(vals[i]), -1)
    n_disc = int(area * 6) + 1
    cx, cy = rng.uniform(0, w, n_disc), rng.uniform(0, h, n_disc)
    rad = np.exp(rng.uniform(np.log(0.01), np.log(0.12), n_disc)) / texel_m
    dv = rng.uniform(10, 245, n_disc)
    for i in range(n_disc):
        cv2.circle(img, (int(cx[i]), int(cy[i])), max(1, int(rad[i])), float(dv[i]), -1, lineType=cv2.LINE_AA)
    corners = []
    cell = marker_cell_m / texel_m
    ny, nx = int(h // cell), int(w // cell)
    margin = 0.04 / texel_m
    quiet = 0.03 / texel_m
    for gy in range(ny):
        for gx in range(nx):
            if rng.random() > marker_prob:
                continue
            size = rng.uniform(0.05, 0.18) / texel_m
            sw = int(min(size * rng.uniform(0.7, 1.3), cell - 2 * margin))
            sh = int(min(size * rng.uniform(0.7, 1.3), cell - 2 * margin))
            if sw < 3 or sh < 3:
                continue
            x = int(gx * cell + margin + rng.uniform(0, cell - 2 * margin - sw))
            y = int(gy * cell + margin + rng.uniform(0, cell - 2 * margin - sh))
            local = float(img[min(h - 1, y + sh // 2), min(w - 1, x + sw // 2)])
            dark = local > 128
            val = rng.uniform(10, 50) if dark else rng.uniform(205, 250)
            # a quiet zone around the marker keeps its corners clean L-corners
            q = int(quiet)
            img[max(0, y - q):y + sh + q, max(0, x - q):x + sw + q] = rng.uniform(150, 185) if dark else rng.uniform(
                70, 105)
            n_chk = 2 + x % 2 if (x + y) % 3 == 0 else 1     # every third marker is a 2x2 / 3x3 checker
            if n_chk > 1 and min(sw, sh) >= n_chk * max(3.0, 0.035 / texel_m):
                cw, ch = sw // n_chk, sh // n_chk
                sw, sh = cw * n_chk, ch * n_chk
                img[y:y + sh, x:x + sw] = val
                for i in range(n_chk):
                    for j in range(n_chk):
                        if (i + j) % 2:
                            img[y + i * ch:y + (i + 1) * ch, x + j * cw:x + (j + 1) * cw] = 255.0 - val
                corners += [(x + j * cw, y + i * ch) for i in range(n_chk + 1) for j in range(n_chk + 1)]
                continue
            img[y:y + sh, x:x + sw] = val
            corners += [(x, y), (x + sw, y), (x, y + sh), (x + sw, y + sh)]
    tex = np.clip(img, 0, 255).astype(np.uint8)
    return tex, np.asarray(corners, dtype=float).reshape(-1, 2)


def _mipmaps(tex: NDArray[np.uint8]) -> list[NDArray[np.uint8]]:
    import cv2

    levels = [tex]
    for _ in range(1, MIP_LEVELS):
        t = levels[-1]
        h, w = t.shape
        if h < 4 or w < 4:
            break
        h2, w2 = h // 2, w // 2
        levels.append(cv2.resize(t[:2 * h2, :2 * w2], (w2, h2), interpolation=cv2.INTER_AREA))
    return levels


def _surface(O: Array, e_u: Array, e_v: Array, w_m: float, h_m: float, texel_m: float, rng: np.random.Generator,
             surface: int, box: int, base: float, tiles: list[Tile], lm: list, lmn: list, lms: list, lmb: list) -> None:
    """Texture a ``w_m x h_m`` rectangle, cut it into padded tiles, collect its landmarks."""
    w, h = max(4, int(round(w_m / texel_m))), max(4, int(round(h_m / texel_m)))
    tex, corners = make_texture(h, w, texel_m, rng, base)
    n = np.cross(e_u, e_v)
    if corners.size:
        X = O + texel_m * (corners[:, :1] * e_u + corners[:, 1:2] * e_v)
        lm.append(X)
        lmn.append(np.repeat(n[None], len(X), axis=0))
        lms.append(np.full(len(X), surface))
        lmb.append(np.full(len(X), box))
    tile_px = int(TILE_M / texel_m)
    padded = np.pad(tex, PAD, mode="edge")
    # tile sizes are multiples of 2^(MIP_LEVELS-1) where possible, so that levels stay aligned
    for y0 in range(0, h, tile_px):
        for x0 in range(0, w, tile_px):
            x1, y1 = min(w, x0 + tile_px), min(h, y0 + tile_px)
            sub = padded[y0:y1 + 2 * PAD, x0:x1 + 2 * PAD]
            Ot = O + texel_m * ((x0 - PAD) * e_u + (y0 - PAD) * e_v)
            W, H = sub.shape[1] * texel_m, sub.shape[0] * texel_m
            corners3 = np.array([Ot, Ot + W * e_u, Ot + W * e_u + H * e_v, Ot + H * e_v])
            tiles.append(Tile(Ot, e_u.copy(), e_v.copy(), texel_m, _mipmaps(np.ascontiguousarray(sub)), corners3,
                              surface, box, int(sub.mean())))


def _box_faces(b: Box) -> list[tuple[Array, Array, Array, float, float]]:
    """(O, e_u, e_v, w, h) of the 5 visible faces (not the bottom), normals pointing outwards."""
    c, R, hx = b.center, b.R, b.half
    ax, ay, az = R[:, 0], R[:, 1], R[:, 2]
    faces = []
    # ±x and ±y faces: e_v points down, e_u chosen so that n = e_u x e_v points out
    for s in (1.0, -1.0):
        e_v = -az
        e_u = -s * ay                                  # n = +s·ax
        O = c + s * hx[0] * ax - hx[1] * e_u + hx[2] * az
        faces.append((O, e_u, e_v, 2 * hx[1], 2 * hx[2]))
        e_u = s * ax                                   # n = +s·ay
        O = c + s * hx[1] * ay - hx[0] * e_u + hx[2] * az
        faces.append((O, e_u, e_v, 2 * hx[0], 2 * hx[2]))
    # top: n = +z = e_u x e_v with e_u = x, e_v = y
    O = c - hx[0] * ax - hx[1] * ay + hx[2] * az
    faces.append((O, ax.copy(), ay.copy(), 2 * hx[0], 2 * hx[1]))
    return faces


def build_scene(path_xyz: Array, seed: int = 0, margin_m: float = 3.0, min_size_m: float = 7.0,
                box_density: float = 1.0 / 5.0, clearance_m: float = 0.9, max_boxes: int = 40) -> Scene:
    """A room around the path (positions (N, 3) of the cameras) with boxes kept ``clearance_m`` away from it
    (``box_density`` per m² of floor, at most ``max_boxes``).

    Walls lie ``margin_m`` beyond the path's horizontal extent (the room is at least ``min_size_m`` wide);
    the floor is 0.8 m below the lowest point, the ceiling 1.5 m above the highest.
    """
    path_xyz = np.asarray(path_xyz, dtype=float).reshape(-1, 3)
    if path_xyz.size == 0 or not np.all(np.isfinite(path_xyz)):
        raise ConfigError("the scene needs a finite camera path")
    rng = np.random.default_rng([seed, 2])
    lo, hi = path_xyz.min(axis=0), path_xyz.max(axis=0)
    mid = 0.5 * (lo + hi)
    half = np.maximum(0.5 * (hi - lo) + margin_m, 0.5 * min_size_m)
    xmin, xmax = mid[0] - half[0], mid[0] + half[0]
    ymin, ymax = mid[1] - half[1], mid[1] + half[1]
    zmin = lo[2] - 0.8
    zmax = max(hi[2] + 1.5, zmin + 3.0)
    Lx, Ly, Lz = xmax - xmin, ymax - ymin, zmax - zmin
    ex, ey, ez = np.eye(3)
    tiles: list[Tile] = []
    lm: list = []
    lmn: list = []
    lms: list = []
    lmb: list = []
    # room surfaces, normals pointing inwards
    room = [
        (np.array([xmin, ymax, zmin]), ex, -ey, Lx, Ly, 110.0),    # floor
        (np.array([xmin, ymin, zmax]), ex, ey, Lx, Ly, 150.0),     # ceiling
        (np.array([xmin, ymin, zmax]), ex, -ez, Lx, Lz, 135.0),    # wall y = ymin
        (np.array([xmax, ymax, zmax]), -ex, -ez, Lx, Lz, 125.0),   # wall y = ymax
        (np.array([xmin, ymax, zmax]), -ey, -ez, Ly, Lz, 140.0),   # wall x = xmin
        (np.array([xmax, ymin, zmax]), ey, -ez, Ly, Lz, 120.0),    # wall x = xmax
    ]
    centre = np.array([mid[0], mid[1], 0.5 * (zmin + zmax)])
    for sid, (O, eu, ev, w, h, base) in enumerate(room):
        n = np.cross(eu, ev)
        if np.dot(centre - O, n) < 0:   # make the visible side face the room's interior
            O, ev = O + h * ev, -ev
        _surface(O, eu.astype(float), ev.astype(float), w, h, ROOM_TEXEL_M, rng, sid, -1, base,
                 tiles, lm, lmn, lms, lmb)
    # boxes on the floor, away from the path
    boxes: list[Box] = []
    n_try = int(Lx * Ly * box_density) * 4
    want = min(int(Lx * Ly * box_density), max_boxes)
    path2 = path_xyz[:, :2]
    for _ in range(n_try):
        if len(boxes) >= want:
            break
        hx = rng.uniform(0.2, 0.6, 2)
        hz = rng.uniform(0.15, 0.8)
        yaw = rng.uniform(0, np.pi)
        c = np.array([rng.uniform(xmin + 0.7, xmax - 0.7), rng.uniform(ymin + 0.7, ymax - 0.7), zmin + hz])
        r = float(np.hypot(*hx))
        if np.min(np.linalg.norm(path2 - c[:2], axis=1)) < r + clearance_m:
            continue
        if any(np.linalg.norm(c[:2] - b.center[:2]) < r + np.hypot(*b.half[:2]) + 0.2 for b in boxes):
            continue
        cz, sz = np.cos(yaw), np.sin(yaw)
        R = np.array([[cz, -sz, 0.0], [sz, cz, 0.0], [0.0, 0.0, 1.0]])
        b = Box(c, R, np.array([hx[0], hx[1], hz]))
        bid = len(boxes)
        boxes.append(b)
        base = rng.uniform(70, 190)
        for k, (O, eu, ev, w, h) in enumerate(_box_faces(b)):
            _surface(O, eu, ev, w, h, BOX_TEXEL_M, rng, 100 + 10 * bid + k, bid, base, tiles, lm, lmn, lms, lmb)
    landmarks = np.concatenate(lm) if lm else np.zeros((0, 3))
    scene = Scene(tiles, boxes, landmarks, np.concatenate(lmn) if lmn else np.zeros((0, 3)),
                  np.concatenate(lms).astype(np.int64) if lms else np.zeros(0, np.int64),
                  np.concatenate(lmb).astype(np.int64) if lmb else np.zeros(0, np.int64),
                  np.array([xmin, ymin, zmin]), np.array([xmax, ymax, zmax]), seed)
    # drop landmarks hidden inside other boxes' footprints (floor under a box)
    inside = np.zeros(scene.num_landmarks, dtype=bool)
    for bid, b in enumerate(boxes):
        q = (scene.landmarks - b.center) @ b.R
        inside |= np.all(np.abs(q) < b.half + 1e-3, axis=1) & (scene.landmark_box != bid)
    if inside.any():
        keep = ~inside
        scene.landmarks, scene.landmark_normals = scene.landmarks[keep], scene.landmark_normals[keep]
        scene.landmark_surface, scene.landmark_box = scene.landmark_surface[keep], scene.landmark_box[keep]
    scene.info = {"room_size_m": [float(Lx), float(Ly), float(Lz)], "boxes": len(boxes), "tiles": len(tiles),
                  "landmarks": scene.num_landmarks}
    log.info("scene: room %.1f x %.1f x %.1f m, %d boxes, %d tiles, %d landmarks", Lx, Ly, Lz, len(boxes),
             len(tiles), scene.num_landmarks)
    return scene
