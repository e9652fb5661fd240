"""Fast rendering of a :class:`~vio.sim.scene.Scene` into distorted grayscale camera images.

No per-pixel ray tracing: each textured tile is drawn with one ``cv2.warpPerspective`` (the plane-to-image
homography) into an undistorted pinhole *canvas* slightly larger than the camera's field of view, in
painter's order (room surfaces first — seen from inside a convex room they never overlap — then the boxes,
far to near, front faces only). Tiles crossing the near plane are clipped (Sutherland-Hodgman) and drawn
through a polygon mask. One precomputed ``cv2.remap`` then applies the lens distortion: for each raw pixel
it samples the canvas at its undistorted position (``CameraModel.pixel_to_normalized``).

Pixel convention (OpenCV's, and :mod:`vio.camera`'s): pixel centres at integer coordinates. A 3D point
``X`` projected with ``camera.project`` lands where the renderer draws it (tested).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from vio.camera import CameraModel
from vio.sim.scene import Scene

log = logging.getLogger(__name__)

Array = NDArray[np.float64]

Z_NEAR = 0.03


@dataclass
class RenderOptions:
    """Image effects: Gaussian ``noise_sigma`` [gray levels], exposure ``gain``/``offset``, ``mip_bias``
    (a coarser mip level is used from ``2^(0.5 + mip_bias)`` texels per pixel), ``flat`` (each tile drawn in its mean
    gray: a feature-poor image)."""

    noise_sigma: float = 2.0
    gain: float = 1.0
    offset: float = 0.0
    mip_bias: float = 0.25
    flat: bool = False


_GRID_CACHE: dict[tuple, NDArray[np.float64]] = {}


def _undistorted_grid(camera: CameraModel) -> NDArray[np.float64]:
    """Undistorted normalised coordinates of every raw pixel (H, W, 2), cached per camera."""
    key = (type(camera).__name__, camera.width, camera.height, tuple(camera.intrinsics), tuple(camera.distortion))
    xy = _GRID_CACHE.get(key)
    if xy is None:
        u, v = np.meshgrid(np.arange(camera.width, dtype=float), np.arange(camera.height, dtype=float))
        xy = camera.pixel_to_normalized(np.stack([u, v], axis=-1).reshape(-1, 2)).reshape(camera.height,
                                                                                       camera.width, 2)
        if len(_GRID_CACHE) > 8:
            _GRID_CACHE.clear()
        _GRID_CACHE[key] = xy
    return xy


#: Cameras whose undistorted field reaches beyond this angle from the optical axis (or whose pixels do not
#: all undistort, i.e. beyond 90°) are rendered through cube-map faces instead of one pinhole canvas.
MAX_CANVAS_HALF_ANGLE_DEG = 60.0

# Cube-map faces: (view z axis, view x axis) in the camera frame; the view's y axis is z × x.
_FACES = {"front": ((0, 0, 1), (1, 0, 0)), "right": ((1, 0, 0), (0, 0, -1)), "left": ((-1, 0, 0), (0, 0, 1)),
          "down": ((0, 1, 0), (1, 0, 0)), "up": ((0, -1, 0), (1, 0, 0))}


@dataclass
class _View:
    """One pinhole view drawn into the atlas: axes ``R_CV`` (view -> camera), intrinsics ``K``, ``size``
    ``(W, H)`` and its top-left corner ``offset`` ``(x, y)`` in the atlas."""

    R_CV: Array
    K: Array
    size: tuple[int, int]
    offset: tuple[int, int]


def _view_for(xy: NDArray[np.float64], fx: float, fy: float, margin_px: int, R_CV: Array, offset_y: int) -> _View:
    """A pinhole view (focal lengths ``fx``, ``fy``) covering the normalised view coordinates ``xy`` (N, 2)
    with a margin."""
    x0, x1 = float(xy[:, 0].min()), float(xy[:, 0].max())
    y0, y1 = float(xy[:, 1].min()), float(xy[:, 1].max())
    cx, cy = -x0 * fx + margin_px, -y0 * fy + margin_px
    size = (int(np.ceil((x1 - x0) * fx)) + 2 * margin_px + 1, int(np.ceil((y1 - y0) * fy)) + 2 * margin_px + 1)
    K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    return _View(np.asarray(R_CV, dtype=float), K, size, (0, offset_y))


class CameraRenderer:
    """Renders one camera. Build once per camera (the distortion maps are precomputed).

    Normal lenses: one undistorted pinhole canvas covering the field of view. Wide-angle and fisheye lenses
    (beyond ±60°, see :data:`MAX_CANVAS_HALF_ANGLE_DEG`): up to five cube-map faces (front, right, left,
    down, up; 90° pinhole views with the camera's focal length) stacked into one atlas, and the remap reads
    each raw pixel from the face its bearing falls in. Pixels the camera model cannot unproject (beyond 90°
    for :class:`~vio.camera.PinholeEquidistant`) stay dark, like the border of a fisheye's image circle.
    """

    def __init__(self, scene: Scene, camera: CameraModel, margin_px: int = 4) -> None:
        import cv2

        self.scene = scene
        self.camera = camera
        xy = _undistorted_grid(camera)
        fx, fy = (float(v) for v in camera.intrinsics[:2])
        valid = np.all(np.isfinite(xy), axis=-1)
        r = np.linalg.norm(np.where(valid[..., None], xy, 0.0), axis=-1)
        wide = (not valid.all()) or float(r.max()) > np.tan(np.radians(MAX_CANVAS_HALF_ANGLE_DEG))
        H, W = camera.height, camera.width
        self.views: list[_View] = []
        self._depth_scale: NDArray[np.float32] | None = None
        if not wide:
            v = _view_for(xy.reshape(-1, 2), fx, fy, margin_px, np.eye(3), 0)
            self.views.append(v)
            mx = (fx * xy[..., 0] + v.K[0, 2]).astype(np.float32)
            my = (fy * xy[..., 1] + v.K[1, 2]).astype(np.float32)
            self.atlas_size = v.size
        else:
            b = np.concatenate([np.where(valid[..., None], xy, 0.0), np.ones((H, W, 1))], axis=-1)
            b /= np.linalg.norm(b, axis=-1, keepdims=True)
            mx = np.zeros((H, W), np.float32)
            my = np.zeros((H, W), np.float32)
            scale = np.ones((H, W), np.float32)
            axes = {name: (np.array(z, float), np.array(x, float)) for name, (z, x) in _FACES.items()}
            score = np.stack([b @ z for z, _ in axes.values()], axis=-1)
            best = np.argmax(score, axis=-1)
            y_off = 0
            for j, (z, x) in enumerate(axes.values()):
                m = valid & (best == j)
                if not m.any():
                    continue
                R_CV = np.column_stack([x, np.cross(z, x), z])
                bv = b[m] @ R_CV
                xyv = bv[:, :2] / bv[:, 2:3]
                v = _view_for(xyv, fx, fy, margin_px, R_CV, y_off)
                self.views.append(v)
                mx[m] = fx * xyv[:, 0] + v.K[0, 2]
                my[m] = fy * xyv[:, 1] + v.K[1, 2] + y_off
                scale[m] = b[m][:, 2] / bv[:, 2]          # camera Z per view Z along the same ray
                y_off += v.size[1]
            # pixels outside the lens' field read a dark 5x5 block below the faces
            self._dark = (y_off, 5)
            mx[~valid], my[~valid] = 2.0, y_off + 2.0
            scale[~valid] = np.inf
            self.atlas_size = (max(max(v.size[0] for v in self.views), 5), y_off + 5)
            self._depth_scale = scale
        self.K_canvas = self.views[0].K
        self.canvas_size = self.views[0].size
        self._map1, self._map2 = cv2.convertMaps(mx, my, cv2.CV_16SC2)
        self._mx, self._my = mx, my
        self._fx = fx
        self._tiles = scene.tiles
        T = len(scene.tiles)
        self._normals = np.array([t.normal for t in scene.tiles]).reshape(T, 3)
        self._origins = np.array([t.O for t in scene.tiles]).reshape(T, 3)
        self._corners = np.array([t.corners for t in scene.tiles]).reshape(T, 4, 3)
        self._eu = np.array([t.e_u for t in scene.tiles]).reshape(T, 3)
        self._ev = np.array([t.e_v for t in scene.tiles]).reshape(T, 3)
        self._wh = np.stack([np.linalg.norm(self._corners[:, 1] - self._corners[:, 0], axis=1),
                             np.linalg.norm(self._corners[:, 3] - self._corners[:, 0], axis=1)], -1)
        self._texel = np.array([t.texel_m for t in scene.tiles])
        self._nlev = np.array([len(t.levels) for t in scene.tiles])
        self._box = np.array([t.box for t in scene.tiles], dtype=np.int64)
        self._box_centres = np.array([b.center for b in scene.boxes]).reshape(-1, 3)

    @property
    def is_cube_map(self) -> bool:
        return self._depth_scale is not None

    # ------------------------------------------------------------------------------------------
    def render(self, R_GC: Array, p_GC: Array, options: RenderOptions | None = None,
               rng_seed: int | None = None) -> NDArray[np.uint8]:
        """The raw (distorted) image seen by a camera at ``(R_GC, p_GC)``."""
        import cv2

        opt = options or RenderOptions()
        canvas = self.render_canvas(R_GC, p_GC, opt)
        img = cv2.remap(canvas, self._map1, self._map2, interpolation=cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_REPLICATE)
        if opt.gain != 1.0 or opt.offset != 0.0 or opt.noise_sigma > 0:
            f = img.astype(np.float32)
            if opt.gain != 1.0 or opt.offset != 0.0:
                f = f * np.float32(opt.gain) + np.float32(opt.offset)
            if opt.noise_sigma > 0:
                noise = np.empty_like(f)
                cv2.setRNGSeed(int(rng_seed if rng_seed is not None else 0) & 0x7FFFFFFF)
                cv2.randn(noise, 0.0, float(opt.noise_sigma))
                f += noise
            img = np.clip(f + 0.5, 0, 255).astype(np.uint8)
        return img

    def render_depth(self, R_GC: Array, p_GC: Array) -> NDArray[np.float32]:
        """Depth ``Z`` [m] (camera frame) of the surface seen at every raw pixel, the same visibility as
        :meth:`render` (truth for optical flow and for checking triangulated depths; ``inf`` outside the lens'
        field)."""
        import cv2

        W, H = self.atlas_size
        depth = np.full((H, W), np.inf, dtype=np.float32)
        self.render_canvas(R_GC, p_GC, RenderOptions(noise_sigma=0.0), depth_out=depth)
        out = cv2.remap(depth, self._mx, self._my, interpolation=cv2.INTER_NEAREST, borderMode=cv2.BORDER_REPLICATE)
        return out if self._depth_scale is None else out * self._depth_scale

    def render_canvas(self, R_GC: Array, p_GC: Array, opt: RenderOptions,
                      depth_out: NDArray[np.float32] | None = None) -> NDArray[np.uint8]:
        """The atlas of undistorted pinhole views (one canvas, or the cube-map faces stacked vertically; see
        :attr:`views`); with ``depth_out`` (atlas-sized float32) each view's depths along its own z axis are
        painted into it instead of the textures."""
        W, H = self.atlas_size
        atlas = np.full((H, W), 90, dtype=np.uint8)
        R_GC = np.asarray(R_GC, dtype=float)
        for v in self.views:
            (ox, oy), (w, h) = v.offset, v.size
            sub = atlas[oy:oy + h, ox:ox + w]
            dsub = None if depth_out is None else depth_out[oy:oy + h, ox:ox + w]
            self._draw_view(sub, R_GC @ v.R_CV, p_GC, v.K, opt, dsub)
        if self._depth_scale is not None:
            y, n = self._dark
            atlas[y:y + n, :n] = 0
        return atlas

    def _draw_view(self, canvas: NDArray[np.uint8], R_GV: Array, p_GC: Array, K: Array, opt: RenderOptions,
                   depth_out: NDArray[np.float32] | None) -> None:
        """Paint the tiles seen by a pinhole view ``(R_GV, p_GC, K)`` into ``canvas`` (its size is the view's)."""
        import cv2

        H, W = canvas.shape
        R_CG = np.asarray(R_GV, dtype=float).T
        p = np.asarray(p_GC, dtype=float)
        fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
        # vectorised culling: back faces, behind the camera, outside the canvas
        to_cam = p - self._origins
        front = np.einsum("ij,ij->i", self._normals, to_cam) > 0
        Pc = (self._corners - p) @ R_CG.T                                     # (T, 4, 3)
        z = Pc[..., 2]
        any_front = np.any(z > Z_NEAR, axis=1)
        all_front = np.all(z > Z_NEAR, axis=1)
        zs = np.where(z > Z_NEAR, z, np.nan)
        with np.errstate(invalid="ignore"):
            u = Pc[..., 0] / zs * fx + cx
            v = Pc[..., 1] / zs * fy + cy
        cand = front & any_front
        # fully-in-front tiles can be rejected by their bounding box
        uf = np.where(all_front[:, None], u, 0.0)
        vf = np.where(all_front[:, None], v, 0.0)
        off = all_front & ((uf.max(axis=1) < 0) | (uf.min(axis=1) > W) | (vf.max(axis=1) < 0) | (vf.min(axis=1) > H))
        cand &= ~off
        idx = np.flatnonzero(cand)
        if idx.size == 0:
            return
        # mip level from the footprint at each tile's closest point
        d = p - self._corners[idx, 0]
        a = np.clip(np.einsum("ij,ij->i", d, self._eu[idx]), 0.0, self._wh[idx, 0])
        b = np.clip(np.einsum("ij,ij->i", d, self._ev[idx]), 0.0, self._wh[idx, 1])
        dist = np.linalg.norm(d - a[:, None] * self._eu[idx] - b[:, None] * self._ev[idx], axis=1)
        dist = np.maximum(dist, Z_NEAR)
        cos_inc = np.abs(np.einsum("ij,ij->i", self._normals[idx], to_cam[idx])) / np.maximum(
            np.linalg.norm(to_cam[idx], axis=1), 1e-9)
        tpp = dist / (fx * self._texel[idx] * np.sqrt(np.maximum(cos_inc, 0.05)))
        level = np.clip(np.floor(np.log2(np.maximum(tpp, 1e-9)) + 0.5 - opt.mip_bias), 0,
                        self._nlev[idx] - 1).astype(int)
        # painter's order: room first, then boxes far to near
        box = self._box[idx]
        if self._box_centres.size:
            # distance to each box's closest point (more robust than the centre for boxes of different sizes)
            bd = np.array([np.linalg.norm(np.clip((p - b.center) @ b.R, -b.half, b.half) - (p - b.center) @ b.R)
                           for b in self.scene.boxes])
            key = np.where(box < 0, np.inf, bd[np.maximum(box, 0)])
        else:
            key = np.full(idx.size, np.inf)
        order = np.argsort(-key, kind="stable")
        T0 = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
        for j in order:
            i = int(idx[j])
            t = self._tiles[i]
            clipped = not all_front[i]
            if clipped:
                poly = _clip_near(Pc[i])
                if poly.shape[0] < 3:
                    continue
                uv = np.column_stack([poly[:, 0] / poly[:, 2] * fx + cx, poly[:, 1] / poly[:, 2] * fy + cy])
            else:
                uv = np.column_stack([u[i], v[i]])
            x0 = max(int(np.floor(uv[:, 0].min())) - 1, 0)
            y0 = max(int(np.floor(uv[:, 1].min())) - 1, 0)
            x1 = min(int(np.ceil(uv[:, 0].max())) + 2, W)
            y1 = min(int(np.ceil(uv[:, 1].max())) + 2, H)
            if x1 <= x0 or y1 <= y0:
                continue
            roi = canvas[y0:y1, x0:x1]
            if depth_out is not None:
                mask = np.zeros(roi.shape, dtype=np.uint8)
                cv2.fillConvexPoly(mask, np.round((uv - [x0, y0]) * 16).astype(np.int32), 1, shift=4)
                n_c = R_CG @ t.normal
                d_c = float(n_c @ (R_CG @ (t.O - p)))
                xs = (np.arange(x0, x1) - cx) / fx
                ys = (np.arange(y0, y1) - cy) / fy
                den = n_c[0] * xs[None, :] + n_c[1] * ys[:, None] + n_c[2]
                with np.errstate(divide="ignore"):
                    z = (d_c / den).astype(np.float32)
                droi = depth_out[y0:y1, x0:x1]
                np.copyto(droi, z, where=mask.astype(bool) & (z > 0))
                continue
            if opt.flat:
                pts = np.round((uv - [x0, y0]) * 16).astype(np.int32)
                cv2.fillConvexPoly(roi, pts, int(t.mean_gray), lineType=cv2.LINE_AA, shift=4)
                continue
            L = int(level[j])
            tex = t.levels[L]
            s = t.texel_m * (2 ** L)
            # level-L texture cv coords (x, y) -> canvas pixels; 3D point O + s(x+½)e_u + s(y+½)e_v
            c = t.O + 0.5 * s * (t.e_u + t.e_v) - p
            M = np.column_stack([R_CG @ (s * t.e_u), R_CG @ (s * t.e_v), R_CG @ c])
            T0[0, 2], T0[1, 2] = -x0, -y0
            Hm = T0 @ K @ M
            if not clipped:
                cv2.warpPerspective(tex, Hm, (x1 - x0, y1 - y0), dst=roi, flags=cv2.INTER_LINEAR,
                                    borderMode=cv2.BORDER_TRANSPARENT)
                continue
            tmp = roi.copy()
            cv2.warpPerspective(tex, Hm, (x1 - x0, y1 - y0), dst=tmp, flags=cv2.INTER_LINEAR,
                                borderMode=cv2.BORDER_TRANSPARENT)
            mask = np.zeros(roi.shape, dtype=np.uint8)
            pts = np.round((uv - [x0, y0]) * 16).astype(np.int32)
            cv2.fillConvexPoly(mask, pts, 255, shift=4)
            cv2.copyTo(tmp, mask, roi)


def _clip_near(P: Array, z_near: float = Z_NEAR) -> Array:
    """Sutherland-Hodgman clip of a convex polygon (K, 3) against ``z >= z_near``."""
    out = []
    n = P.shape[0]
    for i in range(n):
        a, b = P[i], P[(i + 1) % n]
        ina, inb = a[2] >= z_near, b[2] >= z_near
        if ina:
            out.append(a)
        if ina != inb:
            s = (z_near - a[2]) / (b[2] - a[2])
            out.append(a + s * (b - a))
    return np.array(out).reshape(-1, 3)


class StereoRenderer:
    """Renders all cameras of a calibration from IMU poses ``(R_GI, p_IinG)``."""

    def __init__(self, scene: Scene, cameras: dict[int, CameraModel], T_IC: dict[int, Array]) -> None:
        self.cams = {k: CameraRenderer(scene, cameras[k]) for k in sorted(cameras)}
        self.T_IC = {k: np.asarray(T_IC[k], dtype=float) for k in self.cams}

    def camera_pose(self, cam_id: int, R_GI: Array, p_GI: Array) -> tuple[Array, Array]:
        T = self.T_IC[cam_id]
        return R_GI @ T[:3, :3], R_GI @ T[:3, 3] + p_GI

    def render(self, R_GI: Array, p_GI: Array, options: RenderOptions | None = None, seed: int = 0
               ) -> dict[int, NDArray[np.uint8]]:
        out = {}
        for k, r in self.cams.items():
            R_GC, p_GC = self.camera_pose(k, R_GI, p_GI)
            out[k] = r.render(R_GC, p_GC, options, rng_seed=seed * 8 + k)
        return out
