"""Exact ray casting of the synthetic street for a rectified stereo pair.

For a left-camera pose ``T_map_cam`` (camera -> map) both cameras are rendered at once: the rays of a
pixel share one direction ``D = R (x~, y~, 1)`` with ``x~ = (u - cx) / fx``, ``y~ = (v - cy) / fy`` and differ
only in their origin (the right camera sits ``baseline_m`` along the left camera's +x). Because ``D`` has a
unit z component in camera coordinates, the ray parameter ``t`` of a hit *is* its metric depth.

Visibility: the terrain quadric is solved in closed form for every pixel; each object that survives
frustum culling is intersected in closed form (slab test for boxes, quadratics for cylinders and
ellipsoids) only inside its screen rectangle (the projection of its clipped bounding box). That screen
binning is the spatial structure: a pixel is tested against the few objects that can cover it. Objects
with large rectangles are drawn nearest first, each only on the pixels where the depth buffer is still
behind it; the many small ones are intersected in one vectorised batch of (object, pixel) pairs per kind.

Shading: Lambertian albedo from band-limited procedural textures (mip-mapped noise and box-filtered
stripe patterns, filtered by each pixel's footprint on the surface from ray differentials), lit by a sun,
an ambient term, optional moving cloud shadows and exposure changes, then sensor noise and 8-bit output.
Colour depends only on the surface point (and the filter width), so warping one view into another with
the true depth reproduces it up to filtering and occlusions. Pixels are shaded grouped by material, in
cache-sized blocks, and each pattern is evaluated only on the pixels it can reach (sidewalk slabs, road
markings, shop windows, cornices); per-pixel ray quantities that do not depend on the camera's position
are computed once for both images.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property, partial

import numpy as np

from model.camera import StereoCalibration
from model.geometry import se3_inverse
from model.synthetic import scene as sc
from model.synthetic.photometric import FramePhotometry
from model.synthetic.texture import Footprint, bands, box, hash01, lattice_hash, pulse

MAX_RANGE_M = 300.0   # objects further than this are not drawn
MAX_GROUND_M = 2000.0  # terrain hits beyond this count as sky
_ANCHOR_M = 128.0     # texture periods divide this, so re-anchoring coordinates does not move textures
GROUND = -2
SKY = -1
_CYL_BASE = 1 << 24
_ELL_BASE = 2 << 24
# shading groups: sky, ground, one per box material (scene.MAT_FACADE .. MAT_WALL), cylinders, ellipsoids
_G_SKY, _G_GROUND, _G_BOX0 = 0, 1, 2
_N_BOX_MATERIALS = sc.N_BOX_MATERIALS
_G_CYL = _G_BOX0 + _N_BOX_MATERIALS
_G_ELL = _G_CYL + 1
_N_GROUPS = _G_ELL + 1
F32 = np.float32
_PIXEL = np.dtype((np.void, 16))  # one pixel of 4 float32 channels, moved as a unit
_BIG_RECT_PX = 4096  # objects with larger screen rectangles are drawn one by one
_CHUNK = 32768  # pixels shaded at once: the temporaries of a shader stay in the CPU cache
_ROAD_REACH_M = 60.0  # ground further than this from every road piece is verge, whatever its road coordinates


@dataclass
class RenderedView:
    """One rendered stereo pair with exact geometry.

    Attributes:
        left, right: ``(H, W, 3)`` uint8 RGB images.
        depth_m: ``(H, W)`` float32 left-camera depth along the optical axis, metres; 0 for sky.
        right_depth_m: the same for the right camera.
        disparity_px: ``(H, W)`` float32 left-image disparity ``fx * baseline / depth`` (0 for sky); the pixel
            ``(u, v)`` of the left image shows the same point as ``(u - disparity, v)`` of the right image.
        flow_px: ``(H, W, 2)`` float32 optical flow ``(du, dv)`` of the left camera to the next frame, or None.
            Exact for every pixel from depth and the relative pose (sky: rotation only), occlusions included.
        flow_valid: ``(H, W)`` bool, True where the flow is of a surface point in front of the next camera.
        left_float, right_float: ``(H, W, 3)`` float32 images in [0, 1] before quantisation.
    """

    left: np.ndarray
    right: np.ndarray
    depth_m: np.ndarray
    right_depth_m: np.ndarray
    disparity_px: np.ndarray
    flow_px: np.ndarray | None
    flow_valid: np.ndarray | None
    left_float: np.ndarray
    right_float: np.ndarray


class Renderer:
    """Renders a :class:`~model.synthetic.scene.World` through one stereo calibration (caches per-rig data)."""

    def __init__(self, world: "sc.World", calibration: StereoCalibration) -> None:
        self.world = world
        self.calib = calibration
        c = calibration
        self.H, self.W = c.height, c.width
        self.xt = ((np.arange(c.width) - c.cx) / c.fx).astype(F32)   # x~ per column
        self.yt = ((np.arange(c.height) - c.cy) / c.fy).astype(F32)  # y~ per row
        # frustum side planes in camera coordinates (inward unit normals)
        planes = np.array([[c.fx, 0, c.cx], [-c.fx, 0, c.width - 1 - c.cx],
                           [0, c.fy, c.cy], [0, -c.fy, c.height - 1 - c.cy]], dtype=np.float64)
        self.planes = planes / np.linalg.norm(planes, axis=1, keepdims=True)
        b = world.boxes
        self.box_sin = np.sin(b[:, 2]) if len(b) else np.zeros(0)
        self.box_cos = np.cos(b[:, 2]) if len(b) else np.zeros(0)
        self.box_radius = np.sqrt(b[:, 3] ** 2 + b[:, 4] ** 2 + (0.5 * (b[:, 6] - b[:, 5])) ** 2) if len(b) else np.zeros(0)
        self._box32 = b.astype(F32)
        self._box_group = (b[:, 8].astype(np.int8) + np.int8(_G_BOX0)) if len(b) else np.zeros(0, np.int8)
        self._box_sin32 = self.box_sin.astype(F32)
        # per-box offset into the noise textures, so neighbouring buildings do not share a texture patch
        self._box_jitter = (hash01(b[:, 9].astype(np.int64), seed=7) * F32(8.0)) if len(b) else np.zeros(0, F32)
        self._box_cos32 = self.box_cos.astype(F32)
        # shading tables, one row per field: geometry (the centre rows are filled per frame, anchor-relative)
        # and facade parameters (floor height, window spacing, width and height, style, texture jitter)
        n_box = len(b)
        geometry = np.zeros((13, n_box), dtype=F32)
        if n_box:
            geometry[0], geometry[1] = self._box_sin32, self._box_cos32
            geometry[4:9] = self._box32[:, 3:8].T
            geometry[9:12] = self._box32[:, 10:13].T
            geometry[12] = np.arange(n_box)
        self._box_geometry = geometry
        self._facade_fields = (np.concatenate([self._box32[:, 13:17].T, self._box32[:, 9:10].T, self._box_jitter[None]])
                               if n_box else np.zeros((6, 0), F32))
        self._group_table = np.concatenate([np.array([_G_GROUND, _G_SKY], np.int8), self._box_group,
                                            np.array([_G_CYL, _G_ELL], np.int8)])
        self._shaders = ([self._shade_sky, self._shade_ground]
                         + [partial(self._shade_boxes, material=m) for m in range(_N_BOX_MATERIALS)]
                         + [self._shade_cylinders, self._shade_ellipsoids])
        self._cyl32 = world.cylinders.astype(F32)
        self._ell32 = world.ellipsoids.astype(F32)

    # ------------------------------------------------------------------------------------------ public
    def render(self, T_map_cam: np.ndarray, photometry: FramePhotometry, T_map_cam_next: np.ndarray | None = None,
               noise_seed: tuple[int, ...] | None = None) -> RenderedView:
        """Render the stereo pair for the left-camera pose ``T_map_cam`` (camera -> map, 4x4).

        ``T_map_cam_next`` (camera -> map) of the next frame adds the left camera's optical flow.
        ``noise_seed`` seeds the sensor noise (with ``photometry.noise_std``) deterministically.
        """
        T = np.asarray(T_map_cam, dtype=np.float64)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            depth, ids, frame = self._visibility(T)
            shaded = self._shade(depth, ids, frame, photometry)
        rgb, u8 = self._expose(shaded, photometry, noise_seed)
        np.copyto(depth, F32(0.0), where=ids == SKY)
        left_depth = depth[0]
        disparity = F32(self.calib.fx * self.calib.baseline_m) / np.where(left_depth > 0, left_depth, F32(np.inf))
        flow = valid = None
        if T_map_cam_next is not None:
            flow, valid = self.flow(left_depth, se3_inverse(T) @ np.asarray(T_map_cam_next, dtype=np.float64))
        return RenderedView(u8[0], u8[1], left_depth, depth[1], disparity, flow, valid, rgb[0], rgb[1])

    def _expose(self, shaded: np.ndarray, phot: FramePhotometry, noise_seed) -> tuple[np.ndarray, np.ndarray]:
        """Camera gain, sensor noise and 8-bit quantisation of the shaded colours ``(2*H*W, 4)`` (RGB and padding).

        Returns the float32 ``(2,H,W,3)`` image in [0, 1] and its uint8 version; works in blocks of pixels, so
        the temporaries stay in the CPU cache.
        """
        n = shaded.shape[0]
        rgb = np.empty((n, 3), dtype=F32)
        u8 = np.empty((n, 3), dtype=np.uint8)
        noise_idx = None
        if phot.noise_std > 0:
            rng = np.random.default_rng(list(noise_seed or (0,)))
            noise_idx = _noise_indices(rng, 3 * n)
        gain = F32(phot.gain)
        quantiles = _normal_quantiles() * F32(phot.noise_std)
        for a in range(0, n, _CHUNK):
            b = min(a + _CHUNK, n)
            out = rgb[a:b]
            np.multiply(shaded[a:b, :3], gain, out=out)
            if noise_idx is not None:  # noise of std noise_std * (0.5 + intensity)
                noise = out + F32(0.5)
                noise *= quantiles.take(noise_idx[3 * a:3 * b]).reshape(b - a, 3)
                out += noise
            np.clip(out, 0.0, 1.0, out=out)
            q = out * F32(255.0)
            q += F32(0.5)
            np.copyto(u8[a:b], q, casting="unsafe")
        shape = (2, self.H, self.W, 3)
        return rgb.reshape(shape), u8.reshape(shape)

    def flow(self, depth_m: np.ndarray, T_t_t1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Optical flow ``(H,W,2)`` of the left camera from frame t to t+1 given its depth (0 = sky, at infinity)
        and the relative motion ``T_t_t1`` (frame t+1 -> frame t). Returns ``(flow, valid)``."""
        T_t1_t = se3_inverse(T_t_t1)
        R = T_t1_t[:3, :3].astype(F32)
        tr = T_t1_t[:3, 3].astype(F32)
        xt = self.xt[None, :]
        yt = self.yt[:, None]
        sky = depth_m <= 0
        z = np.where(sky, F32(1.0), depth_m)
        trans = np.where(sky, F32(0.0), F32(1.0))  # points at infinity move with the rotation only
        X = (R[0, 0] * xt + R[0, 1] * yt + R[0, 2]) * z + tr[0] * trans
        Y = (R[1, 0] * xt + R[1, 1] * yt + R[1, 2]) * z + tr[1] * trans
        Z = (R[2, 0] * xt + R[2, 1] * yt + R[2, 2]) * z + tr[2] * trans
        c = self.calib
        with np.errstate(divide="ignore", invalid="ignore"):
            u1 = F32(c.fx) * X / Z + F32(c.cx)
            v1 = F32(c.fy) * Y / Z + F32(c.cy)
        u0 = np.arange(self.W, dtype=F32)[None, :]
        v0 = np.arange(self.H, dtype=F32)[:, None]
        flow = np.stack([u1 - u0, v1 - v0], axis=-1).astype(F32)
        valid = (~sky) & (Z > 1e-3) & np.all(np.isfinite(flow), axis=-1)
        flow[~np.isfinite(flow)] = 0.0
        return flow, valid

    # -------------------------------------------------------------------------------------- visibility
    def _visibility(self, T: np.ndarray):
        """Depth ``(2,H,W)`` float32 (inf = nothing), primitive ids ``(2,H,W)`` int32 and per-frame facts."""
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            return self._visibility_unguarded(T)

    def primitive_ids(self, T_map_cam: np.ndarray) -> np.ndarray:
        """Which primitive each pixel of both cameras shows, ``(2,H,W)`` int32: ``SKY``, ``GROUND`` or an object code
        (box index, ``_CYL_BASE + i``, ``_ELL_BASE + i``), for the left-camera pose ``T_map_cam`` (camera -> map)."""
        return self._visibility(np.asarray(T_map_cam, dtype=np.float64))[1]

    def _visibility_unguarded(self, T: np.ndarray):
        world = self.world
        R = T[:3, :3]
        o = T[:3, 3]
        anchor = np.round(o / _ANCHOR_M) * _ANCHOR_M
        origins = np.stack([o, o + R[:, 0] * self.calib.baseline_m])  # (2,3) map, left and right
        o_rel = origins - anchor
        xt, yt = self.xt[None, :], self.yt[:, None]
        R32 = R.astype(F32)
        Dx = R32[0, 0] * xt + R32[0, 1] * yt + R32[0, 2]
        Dy = R32[1, 0] * xt + R32[1, 1] * yt + R32[1, 2]
        Dz = R32[2, 0] * xt + R32[2, 1] * yt + R32[2, 2]
        H, W = self.H, self.W
        depth = np.full((2, H, W), np.inf, dtype=F32)
        ids = np.full((2, H, W), SKY, dtype=np.int32)

        # terrain: y = y_g(x, z); along the ray F(t) = c + b t + a t^2 with a = -q/2
        ter = world.terrain
        q = (F32(ter.hxx) * Dx * Dx + F32(2 * ter.hxz) * Dx * Dz + F32(ter.hzz) * Dz * Dz)
        for v in range(2):
            ox, oy, oz = origins[v]
            gx, gz = ter.gradient(ox, oz)
            c0 = F32(oy - ter.height_y(ox, oz))  # < 0: camera above ground
            lin = Dy - F32(gx) * Dx - F32(gz) * Dz
            disc = lin * lin + F32(2.0) * q * c0
            denom = lin + np.sqrt(np.maximum(disc, F32(0.0)))
            t = F32(-2.0) * c0 / denom
            hit = (disc >= 0) & (denom > 1e-7) & (t > 0) & (t < MAX_GROUND_M)
            depth[v] = np.where(hit, t, np.inf)
            ids[v][hit] = GROUND

        frame = {"R": R, "o": o, "anchor": anchor, "o_rel": o_rel, "D": (Dx, Dy, Dz)}
        self._draw_objects(frame, depth, ids)
        return depth, ids, frame

    def _cull(self, frame, centres: np.ndarray, radii: np.ndarray) -> np.ndarray:
        """Indices of bounding spheres (map centres ``(N,3)``, radii) inside the stereo frustum and range."""
        if len(centres) == 0:
            return np.zeros(0, dtype=np.int64)
        p = (centres - frame["o"]) @ frame["R"]  # camera coordinates of the left camera
        r = radii + self.calib.baseline_m
        ok = (p[:, 2] > -r) & (p[:, 2] < MAX_RANGE_M + r)
        for n in self.planes:
            ok &= p @ n > -r
        return np.flatnonzero(ok)

    def _rects(self, frame, corners: np.ndarray):
        """Screen rectangles of convex hulls given by 8 corners ``(N,8,3)`` map, clipped at the near plane.

        Returns ``(x0, x1, y0, y1, near)`` integer pixel bounds (half-open) covering both cameras, and the
        nearest depth of each hull (for occlusion skipping).
        """
        R, c = frame["R"], self.calib
        rects = []
        nears = []
        for v in range(2):
            origin = frame["o"] + R[:, 0] * (c.baseline_m * v)
            p = (corners - origin) @ R  # (N,8,3) camera coordinates
            near = 0.05
            edges = _BOX_EDGES
            a, b = p[:, edges[:, 0]], p[:, edges[:, 1]]
            za, zb = a[..., 2], b[..., 2]
            cross = (za - near) * (zb - near) < 0
            w = np.where(cross, (near - za) / np.where(cross, zb - za, 1.0), 0.0)
            pc = a + w[..., None] * (b - a)
            pts = np.concatenate([p, pc], axis=1)
            valid = np.concatenate([p[..., 2] >= near, cross], axis=1)
            z = np.where(valid, pts[..., 2], 1.0)
            u = c.fx * pts[..., 0] / z + c.cx
            vv = c.fy * pts[..., 1] / z + c.cy
            inf = np.inf
            x0 = np.where(valid, u, inf).min(axis=1)
            x1 = np.where(valid, u, -inf).max(axis=1)
            y0 = np.where(valid, vv, inf).min(axis=1)
            y1 = np.where(valid, vv, -inf).max(axis=1)
            rects.append((x0, x1, y0, y1))
            nears.append(np.where(valid, pts[..., 2], inf).min(axis=1))
        x0 = np.minimum(rects[0][0], rects[1][0])
        x1 = np.maximum(rects[0][1], rects[1][1])
        y0 = np.minimum(rects[0][2], rects[1][2])
        y1 = np.maximum(rects[0][3], rects[1][3])
        ok = np.isfinite(x0) & np.isfinite(x1)
        X0 = np.clip(np.floor(np.where(ok, x0, 0)) - 1, 0, self.W).astype(np.int64)
        X1 = np.clip(np.ceil(np.where(ok, x1, 0)) + 2, 0, self.W).astype(np.int64)
        Y0 = np.clip(np.floor(np.where(ok, y0, 0)) - 1, 0, self.H).astype(np.int64)
        Y1 = np.clip(np.ceil(np.where(ok, y1, 0)) + 2, 0, self.H).astype(np.int64)
        X1 = np.where(ok, X1, X0)
        return X0, X1, Y0, Y1, np.minimum(nears[0], nears[1])

    def _jobs(self, frame):
        """Culled objects with their screen rectangles, nearest first.

        Returns ``(kinds, local, rects, near, params)``: per job its kind (0 box, 1 cylinder, 2 ellipsoid), its
        position among that kind's culled objects, ``(x0, x1, y0, y1)`` half-open pixel bounds (int64 arrays) and
        nearest depth; ``params[kind]`` is ``(table indices, hit parameters)``, the parameters ``(K, n)`` float32
        with one column per culled object (rows: see :meth:`_hits`).
        """
        world, o_rel, anchor = self.world, frame["o_rel"], frame["anchor"]
        per_kind = []
        b = world.boxes
        if len(b):
            centres = np.stack([b[:, 0], 0.5 * (b[:, 5] + b[:, 6]), b[:, 1]], axis=1)
            sel = self._cull(frame, centres, self.box_radius)
            s_, c_ = self.box_sin[sel], self.box_cos[sel]
            corners = _box_corners(b[sel, 0], b[sel, 1], s_, c_, b[sel, 3], b[sel, 4], b[sel, 5], b[sel, 6])
            # camera minus box centre (map x, z) for both cameras, then in the box frame (long and wide axes)
            mx = o_rel[:, 0, None] - (b[sel, 0] - anchor[0])[None]
            mz = o_rel[:, 2, None] - (b[sel, 1] - anchor[2])[None]
            oy = np.broadcast_to((o_rel[:, 1] + anchor[1]).astype(F32)[:, None], (2, len(sel)))
            B = self._box32
            params = np.concatenate([(mx * s_ + mz * c_).astype(F32), (mx * c_ - mz * s_).astype(F32), oy,
                                     self._box_sin32[sel][None], self._box_cos32[sel][None], B[sel, 3:7].T])
            per_kind.append((sel, corners, params))
        else:
            per_kind.append(None)
        cy = world.cylinders
        if len(cy):
            centres = np.stack([cy[:, 0], 0.5 * (cy[:, 3] + cy[:, 4]), cy[:, 1]], axis=1)
            sel = self._cull(frame, centres, np.hypot(cy[:, 2], 0.5 * (cy[:, 4] - cy[:, 3])))
            r = cy[sel, 2]
            corners = _box_corners(cy[sel, 0], cy[sel, 1], np.zeros_like(r), np.ones_like(r), r, r,
                                   cy[sel, 3], cy[sel, 4])
            C = self._cyl32
            mx = (o_rel[:, 0, None] - (cy[sel, 0] - anchor[0])[None]).astype(F32)
            mz = (o_rel[:, 2, None] - (cy[sel, 1] - anchor[2])[None]).astype(F32)
            oy = np.broadcast_to((o_rel[:, 1] + anchor[1]).astype(F32)[:, None], (2, len(sel)))
            r2 = (cy[sel, 2] ** 2).astype(F32)
            per_kind.append((sel, corners, np.concatenate([mx, mz, oy, mx * mx + mz * mz - r2, C[sel, 3:5].T])))
        else:
            per_kind.append(None)
        el = world.ellipsoids
        if len(el):
            sel = self._cull(frame, el[:, 0:3], np.maximum(el[:, 3], el[:, 4]))
            r, ry = el[sel, 3], el[sel, 4]
            corners = _box_corners(el[sel, 0], el[sel, 2], np.zeros_like(r), np.ones_like(r), r, r,
                                   el[sel, 1] - ry, el[sel, 1] + ry)
            mx = (o_rel[:, 0, None] - (el[sel, 0] - anchor[0])[None]).astype(F32)
            my = ((o_rel[:, 1, None] - (el[sel, 1] - anchor[1])[None]) * (r / ry)[None]).astype(F32)
            mz = (o_rel[:, 2, None] - (el[sel, 2] - anchor[2])[None]).astype(F32)
            r2 = (r ** 2).astype(F32)
            per_kind.append((sel, corners, np.concatenate([mx, my, mz, mx * mx + my * my + mz * mz - r2,
                                                           (r / ry).astype(F32)[None]])))
        else:
            per_kind.append(None)
        kinds, local, rects, nears, params = [], [], [], [], []
        for kind, entry in enumerate(per_kind):
            if entry is None or len(entry[0]) == 0:
                params.append(None)
                continue
            sel, corners, p = entry
            X0, X1, Y0, Y1, near = self._rects(frame, corners)
            kinds.append(np.full(len(sel), kind))
            local.append(np.arange(len(sel)))
            rects.append(np.stack([X0, X1, Y0, Y1]))
            nears.append(near)
            params.append((sel, p))
        if not kinds:
            return np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros((4, 0), np.int64), np.zeros(0), params
        near = np.concatenate(nears)
        order = np.argsort(near, kind="stable")
        return (np.concatenate(kinds)[order], np.concatenate(local)[order], np.concatenate(rects, axis=1)[:, order],
                near[order], params)

    def _draw_objects(self, frame, depth: np.ndarray, ids: np.ndarray) -> None:
        """Z-buffer the objects in view into ``depth`` and ``ids`` (both ``(2,H,W)``, updated in place).

        Objects with a large screen rectangle are drawn one at a time, nearest first, each only on the pixels
        where the depth buffer is still behind the object's nearest point. The many small ones (distant cars,
        poles, signs, crowns) are intersected together as (object, pixel) pairs, one batch per primitive kind,
        after the large ones. The z-buffer keeps the nearest hit, so the result does not depend on the order.
        """
        kinds, local, rects, nears, params = self._jobs(frame)
        Dx, Dy, Dz = frame["D"]
        inv_dy = F32(1.0) / Dy
        D_flat = (Dx.reshape(-1), Dy.reshape(-1), Dz.reshape(-1), inv_dy.reshape(-1))
        W = self.W
        X0, X1, Y0, Y1 = rects
        area = np.maximum(X1 - X0, 0) * np.maximum(Y1 - Y0, 0)
        big = area >= _BIG_RECT_PX
        for j in np.flatnonzero(big):
            kind, k, near = int(kinds[j]), int(local[j]), _below(float(nears[j]))
            x0, x1, y0, y1 = int(X0[j]), int(X1[j]), int(Y0[j]), int(Y1[j])
            zb = depth[:, y0:y1, x0:x1]
            open_px = zb[0] > near
            open_px |= zb[1] > near
            n_open = int(np.count_nonzero(open_px))
            if n_open == 0:
                continue  # hidden behind what is already drawn
            sel, p = params[kind]
            code = self._code(kind, int(sel[k]))
            if n_open > 0.75 * open_px.size:  # test the whole rectangle
                D = (Dx[y0:y1, x0:x1], Dy[y0:y1, x0:x1], Dz[y0:y1, x0:x1], inv_dy[y0:y1, x0:x1])
                t = self._hits(kind, p[:, k, None, None], D)
                closer = t < zb
                np.copyto(zb, t, where=closer)
                np.copyto(ids[:, y0:y1, x0:x1], np.int32(code), where=closer)
            else:  # only the open pixels
                loc = np.flatnonzero(open_px)
                row = loc // (x1 - x0)
                pix = (row + y0) * W + (loc - row * (x1 - x0) + x0)
                t = self._hits(kind, p[:, k, None], tuple(d.take(pix) for d in D_flat))
                self._scatter(depth, ids, pix, t, np.int32(code), unique=True)
        small = np.flatnonzero(~big & (area > 0))
        for kind in range(3):
            jobs = small[kinds[small] == kind]
            if len(jobs):
                self._draw_batch(depth, ids, kind, local[jobs], rects[:, jobs], nears[jobs], params[kind], D_flat)

    def _draw_batch(self, depth, ids, kind, local, rects, nears, params, D_flat) -> None:
        """Intersect many small objects of one kind at once: every pixel of each object's rectangle that is
        open (depth buffer behind the object's nearest point) in either camera becomes one (object, pixel) pair."""
        W = self.W
        x0, x1, y0, y1 = rects
        w = x1 - x0
        h = y1 - y0
        # one entry per rectangle row, then one per pixel: pix = row start + position in the row
        row_job = np.repeat(np.arange(len(h)), h)
        row_y = np.arange(len(row_job)) - np.repeat(np.cumsum(h) - h, h) + y0.take(row_job)
        row_w = w.take(row_job)
        row_start = row_y * W + x0.take(row_job) - (np.cumsum(row_w) - row_w)
        pix = np.repeat(row_start, row_w)
        pix += np.arange(len(pix))
        job = np.repeat(row_job, row_w)
        near = _below(nears).astype(F32).take(job)
        keep = np.flatnonzero(np.maximum(depth[0], depth[1]).reshape(-1).take(pix) > near)
        if len(keep) == 0:
            return
        pix, job = pix.take(keep), job.take(keep)
        obj = local.take(job)
        sel, p = params
        t = self._hits(kind, p.take(obj, axis=1), tuple(d.take(pix) for d in D_flat))
        codes = self._code(kind, sel.take(obj)).astype(np.int32)
        self._scatter(depth, ids, pix, t, codes, unique=False)

    def _scatter(self, depth, ids, pix, t, code, unique: bool) -> None:
        """Write hits ``t`` ``(2,n)`` at flat pixels ``pix`` ``(n,)`` (of object ``code``, scalar or ``(n,)``) where
        they are nearer than the depth buffer. ``unique``: no pixel appears twice in ``pix``."""
        n_pix = self.H * self.W
        flat_depth = depth.reshape(-1)
        flat_ids = ids.reshape(-1)
        where = pix[None, :] + np.array([[0], [n_pix]], dtype=pix.dtype)
        closer = t < flat_depth[where]
        where, t = where[closer], t[closer]
        code = code if np.ndim(code) == 0 else np.broadcast_to(code, closer.shape)[closer]
        if unique:
            flat_depth[where] = t
            flat_ids[where] = code
            return
        np.minimum.at(flat_depth, where, t)
        won = t == flat_depth[where]
        flat_ids[where[won]] = code if np.ndim(code) == 0 else code[won]

    @staticmethod
    def _code(kind: int, index):
        """Primitive id of object ``index`` of ``kind`` (0 box, 1 cylinder, 2 ellipsoid)."""
        return index + (0, _CYL_BASE, _ELL_BASE)[kind]

    @staticmethod
    def _hits(kind: int, p, D):
        """Ray parameters ``(2, ...)`` (inf where missed) of both cameras' rays against objects of one kind.

        ``p`` are the hit parameters from :meth:`_jobs`, rows first (two per camera-dependent parameter), the
        rest broadcastable against the ray directions ``D = (dx, dy, dz, 1/dy)``. Rows: boxes: origin in the box
        frame along its length and width (2 each), camera y (2), sin, cos, half length, half width, y_top,
        y_bot; cylinders: origin minus axis x, z (2 each), camera y (2), ``|m|^2 - r^2`` (2), y_top, y_bot;
        ellipsoids: origin minus centre x, y (scaled), z (2 each), ``|m|^2 - r^2`` (2), vertical scale.
        """
        dx, dy, dz, idy = D
        if kind == 0:  # upright box: slab test in the box frame
            ol, ow, oy, (s, c, hl, hw, y_top, y_bot) = p[0:2], p[2:4], p[4:6], p[6:12]
            il = dx * s
            il += dz * c
            np.reciprocal(il, out=il)
            iw = dx * c
            iw -= dz * s
            np.reciprocal(iw, out=iw)
            tn, tf = _slab(-hl - ol, hl - ol, il)
            t1, t2 = _slab(-hw - ow, hw - ow, iw)
            np.maximum(tn, t1, out=tn)
            np.minimum(tf, t2, out=tf)
            t1, t2 = _slab(y_top - oy, y_bot - oy, idy)
            np.maximum(tn, t1, out=tn)
            np.minimum(tf, t2, out=tf)
            miss = tn > tf
            miss |= tn <= 0
            tn[miss] = np.inf
            return tn
        if kind == 1:  # upright cylinder between y_top and y_bot
            mx, mz, oy, cc, (y_top, y_bot) = p[0:2], p[2:4], p[4:6], p[6:8], p[8:10]
            a = dx * dx + dz * dz
            bb = mx * dx + mz * dz
            disc = bb * bb - a * cc
            t = (-bb - np.sqrt(np.maximum(disc, F32(0)))) / a
            y = oy + t * dy
            ok = (disc >= 0) & (t > 0) & (y >= y_top) & (y <= y_bot)
            return np.where(ok, t, F32(np.inf))
        mx, my, mz, cc, k = p[0:2], p[2:4], p[4:6], p[6:8], p[8]  # ellipsoid, scaled vertically by k into a sphere
        dyk = dy * k
        a = dx * dx + dyk * dyk + dz * dz
        bb = mx * dx + my * dyk + mz * dz
        disc = bb * bb - a * cc
        t = (-bb - np.sqrt(np.maximum(disc, F32(0)))) / a
        return np.where((disc >= 0) & (t > 0), t, F32(np.inf))

    # ----------------------------------------------------------------------------------------- shading
    def _shade(self, depth, ids, frame, phot: FramePhotometry) -> np.ndarray:
        """Colours ``(2*H*W, 4)`` float32 in [0, ~1] of every pixel of both cameras (RGB and padding).

        Pixels are sorted once by shading group (sky, ground, each box material, cylinders, ellipsoids; the left
        camera's first within a group), so every shader works on contiguous slices of at most ``_CHUNK`` pixels,
        and the colours are scattered back at the end.
        """
        H, W = self.H, self.W
        n_pix = H * W
        flat_ids = ids.reshape(-1)
        key = self._group_keys(flat_ids)
        order = np.argsort(key, kind="stable")
        starts = np.searchsorted(key.take(order), np.arange(_N_GROUPS + 1))
        # within a group the left camera's pixels come first (stable sort): count them
        n_left = [int(np.searchsorted(order[starts[g]:starts[g + 1]], n_pix)) for g in range(_N_GROUPS)]
        pix = order.copy()  # pixel index within its camera's image
        t = depth.reshape(-1).take(order)
        g_ids = flat_ids.take(order)
        ctx = _ShadeContext(self, frame, phot)
        shaded = np.empty((2 * n_pix, 4), dtype=F32)  # RGB and padding: one 16-byte record per pixel
        for group in range(_N_GROUPS):
            g0, g1 = int(starts[group]), int(starts[group + 1])
            split = g0 + int(n_left[group])
            pix[split:g1] -= n_pix
            n_chunks = -(-(g1 - g0) // _CHUNK)
            bounds = [g0 + (g1 - g0) * j // max(n_chunks, 1) for j in range(n_chunks + 1)]
            for a, b in zip(bounds[:-1], bounds[1:]):
                ctx.split = min(max(split - a, 0), b - a)
                cols = self._shaders[group](ctx, t[a:b], pix[a:b], g_ids[a:b])
                for c in range(3):
                    shaded[a:b, c] = cols[c]
        out = np.empty_like(shaded)
        out.view(_PIXEL).reshape(-1)[order] = shaded.view(_PIXEL).reshape(-1)
        return out

    def _group_keys(self, flat_ids: np.ndarray) -> np.ndarray:
        """Shading group per pixel (int8): sky, ground, box material 0..6, cylinder, ellipsoid."""
        n_box = len(self._box_group)
        # rows of the table: ground, sky, the boxes' materials, then cylinders and ellipsoids (unsigned wrap-around)
        row = flat_ids.view(np.uint32) + np.uint32(2)
        np.minimum(row, np.uint32(n_box + 2), out=row)
        row += flat_ids >= _ELL_BASE
        return self._group_table.take(row)

    def _shade_sky(self, ctx, t, pix, ids):
        look = self.world.preset.look
        dx, dy, dz = ctx.rays(pix)
        norm = dx * dx
        norm += dy * dy
        norm += dz * dz
        np.sqrt(norm, out=norm)
        elev = np.clip(-dy / norm, 0.0, 1.0)
        mix = np.sqrt(elev)
        scale = F32(60.0) / np.maximum(-dy, F32(0.02))
        tex = self.world.textures.coarse
        cloud = tex.sample_level(dx * scale + F32(ctx.cloud_offset[0]), dz * scale + F32(ctx.cloud_offset[1]), 2)
        cloud -= F32(1.0 - look.cloud_cover)
        cloud *= F32(4.0)
        np.clip(cloud, 0.0, 1.0, out=cloud)
        elev *= F32(8.0)
        np.clip(elev, 0.0, 1.0, out=elev)
        amount = cloud * elev
        sun = F32(0.6 + 0.4 * ctx.phot.sun_scale)
        clear = (F32(1.0) - amount) * sun  # colour = sky * clear + 0.92 * sun * amount
        amount *= F32(0.92) * sun
        out = []
        for k in range(3):
            col = mix * F32(look.sky_zenith[k] - look.sky_horizon[k])
            col += F32(look.sky_horizon[k])
            col *= clear
            col += amount
            out.append(col)
        return out

    def _shade_ground(self, ctx, t, pix, ids):
        world = self.world
        look = world.preset.look
        dx, _, dz = ctx.rays(pix)
        px, pz = ctx.points_xz(t, dx, dz)
        f_fw, f_rt = ctx.ground_footprints(t, pix)
        f_max = np.maximum(f_fw, f_rt)
        s, d = world.road.road_coordinates(px, pz, ctx.pieces, margin_m=2.0, origin=ctx.anchor_xz,
                                           reach_m=_ROAD_REACH_M)
        fs, fd = Footprint(f_fw), Footprint(f_rt)  # along the road and across it
        ad = np.abs(d)
        w_r, w_s = world.road_half_width_m, world.sidewalk_width_m
        tex = world.textures
        grain = tex.grain.sample(px, pz, f_max)
        stain = tex.coarse.sample_level(px, pz, 1)
        w_road, w_kerb, w_walk, w_verge = bands(ad, (-1.0, w_r, w_r + 0.15, w_r + w_s), fd)
        # road markings: parking-lane lines, centre dashes, zebra crossings (patterns only where they can show)
        mark = box(ad, w_r - 2.2, w_r - 2.08, fd)
        centre = box(d, -0.07, 0.07, fd)
        on = np.flatnonzero(centre > 0)
        if len(on):
            dash = centre.take(on) * pulse(s.take(on), 9.0, 3.0, fs.take(on))
            mark[on] = np.maximum(mark.take(on), dash)
        for s_c in ctx.crossings:
            on = np.flatnonzero((s + fs.half > s_c) & (s - fs.half < s_c + 4.0))
            if len(on):
                fs_c, fd_c = fs.take(on), fd.take(on)
                zebra = box(s.take(on), s_c, s_c + 4.0, fs_c) * pulse(d.take(on) + F32(0.25), 1.0, 0.5, fd_c)
                zebra *= box(ad.take(on), -1.0, w_r - 2.3, fd_c)
                mark[on] = np.maximum(mark.take(on), zebra)
        light = ctx.light(px, pz, ctx.ground_ndotl)
        lit = F32(1.0) if np.ndim(light) else F32(light)  # a constant light is folded into the colours
        # colour = asphalt * road + marking * paint + kerb + sidewalk * walk + verge colour * verge
        road = (F32(0.7) + F32(0.6) * grain) * (F32(0.8) + F32(0.4) * stain)
        road *= w_road
        paint = F32(0.85) + F32(0.3) * grain
        paint *= mark
        paint *= w_road
        road -= road * mark
        kerb = F32(0.8) + F32(0.4) * grain
        kerb *= w_kerb * (F32(0.62) * lit)
        out = []
        for k in range(3):
            col = road * F32(look.asphalt[k] * lit)
            col += paint * F32(look.marking[k] * lit)
            col += kerb
            out.append(col)
        on_walk = np.flatnonzero(w_walk > 0)
        if len(on_walk):  # paving slabs 0.6 m with joints and a little per-slab brightness variation
            sw, dw, fs_w, fd_w = s.take(on_walk), d.take(on_walk), fs.take(on_walk), fd.take(on_walk)
            joint = np.maximum(pulse(sw, 0.6, 0.025, fs_w), pulse(dw, 0.6, 0.025, fd_w))
            fade = np.clip(F32(1.0) - f_max.take(on_walk) * F32(3.0), 0.0, 1.0)
            slab = F32(1.0) + F32(0.12) * (lattice_hash(np.floor(sw * F32(1 / 0.6)), np.floor(dw * F32(1 / 0.6)),
                                                        world.seed) - F32(0.5)) * fade
            walk = (F32(0.8) + F32(0.35) * grain.take(on_walk)) * (F32(1.0) - F32(0.45) * joint) * slab
            walk *= w_walk.take(on_walk)
            for k in range(3):
                out[k][on_walk] += walk * F32(look.sidewalk[k] * lit)
        on_verge = np.flatnonzero(w_verge > 0)
        if len(on_verge):
            leaf = tex.leaf.sample(px.take(on_verge), pz.take(on_verge), f_max.take(on_verge))
            verge = (F32(0.5) + F32(0.9) * leaf) * (F32(0.8) + F32(0.4) * stain.take(on_verge))
            verge *= w_verge.take(on_verge)
            for k in range(3):
                out[k][on_verge] += verge * F32(look.verge[k] * lit)
        if np.ndim(light):
            for col in out:
                col *= light
        return out

    def _shade_boxes(self, ctx, t, pix, ids, material: int):
        ids = ids.astype(np.intp)
        sn, cs, cx, cz, hl, hw, y_top, y_bot, y_ground, r, g, b, fid = ctx.box_geometry.take(ids, axis=1)
        dx, dy, dz = ctx.rays(pix)
        px, py, pz = ctx.points(t, dx, dy, dz)
        ex, ez = px - cx, pz - cz
        lc = ex * sn  # box frame: along its length and across it
        lc += ez * cs
        wc = ex * cs
        wc -= ez * sn
        e_l = hl - np.abs(lc)
        e_w = hw - np.abs(wc)
        e_t = py - y_top
        on_l = (e_l <= e_w) & (e_l <= e_t)
        on_w = (e_w <= e_t) & (e_w < e_l)
        on_top = ~(on_l | on_w)
        sg_l = np.where(lc >= 0, F32(1), F32(-1))
        sg_w = np.where(wc >= 0, F32(1), F32(-1))
        # face normal (map frame) and texture coordinates: u along the face (its horizontal axis is
        # (-nz, 0, nx), left to right seen from outside), v up from the box's ground; on tops u, v = l, w
        nx = np.where(on_l, sg_l * sn, sg_w * cs)
        nz = np.where(on_l, sg_l * cs, -sg_w * sn)
        n_top = int(np.count_nonzero(on_top))
        if n_top:
            nx[on_top] = 0.0
            nz[on_top] = 0.0
        u = np.where(on_l, hw - sg_l * wc, hl + sg_w * lc)
        v = y_ground - py
        f_u, f_v = ctx.footprints_vertical(t, pix, dx, dy, dz, nx, nz)
        ndotl = nx * ctx.L[0]
        ndotl += nz * ctx.L[2]
        if n_top:
            tops = np.flatnonzero(on_top)
            u[tops] = lc.take(tops)
            v[tops] = wc.take(tops)
            ndotl[tops] = -ctx.L[1]
            f_u[tops], f_v[tops] = ctx.footprints_horizontal(t.take(tops), dx.take(tops), dy.take(tops),
                                                             dz.take(tops), sn.take(tops), cs.take(tops))
        np.maximum(ndotl, F32(0.0), out=ndotl)
        part = _Face(ids, fid, u, v, Footprint(f_u), Footprint(f_v), np.maximum(f_u, f_v), on_l, on_w,
                     on_top if n_top else None, hl, hw, y_ground - y_top, y_ground - y_bot, (r, g, b),
                     ctx.light(px, pz, ndotl))
        return _MATERIAL_SHADERS[material](self, part)

    def _shade_cylinders(self, ctx, t, pix, ids):
        world = self.world
        C = self._cyl32
        idx = (ids - _CYL_BASE).astype(np.intp)
        dx, dy, dz = ctx.rays(pix)
        px, py, pz = ctx.points(t, dx, dy, dz)
        inv_r = ctx.cyl_inv_radius.take(idx)
        nx = (px - ctx.cyl_x.take(idx)) * inv_r
        nz = (pz - ctx.cyl_z.take(idx)) * inv_r
        rad = C[:, 2].take(idx)
        u = np.arctan2(nz, nx) * rad
        v = C[:, 5].take(idx) - py
        f_u, f_v = ctx.footprints_vertical(t, pix, dx, dy, dz, nx, nz)
        light = ctx.light(px, pz, ctx.ndotl(nx, F32(0), nz))
        is_trunk = C[:, 6].take(idx) == sc.MAT_TRUNK
        tex = world.textures.grain
        shade = np.empty_like(u)
        offset = idx.astype(F32) * F32(0.37)
        trunk = np.flatnonzero(is_trunk)
        pole = np.flatnonzero(~is_trunk)
        if len(trunk):  # bark: grain stretched along the trunk
            ut, vt = u.take(trunk), v.take(trunk)
            bark = tex.sample(ut * F32(4.0) + offset.take(trunk), vt,
                              np.maximum(f_u.take(trunk) * F32(4.0), f_v.take(trunk)))
            shade[trunk] = F32(0.4) + F32(1.1) * bark
        if len(pole):  # brushed metal with a reflective band
            up, vp = u.take(pole), v.take(pole)
            metal = tex.sample(up + offset.take(pole), vp * F32(0.3), np.maximum(f_u.take(pole), f_v.take(pole) * F32(0.3)))
            band = box(vp, 1.0, 1.25, f_v.take(pole))
            shade[pole] = (F32(0.8) + F32(0.3) * metal) * (F32(1.0) - band)
            band *= F32(0.85)
            lit_band = np.zeros_like(u)
            lit_band[pole] = band
            lit_band *= light
        shade *= light
        out = []
        for k in range(3):
            col = C[:, 7 + k].take(idx) * shade
            if len(pole):
                col += lit_band
            out.append(col)
        return out

    def _shade_ellipsoids(self, ctx, t, pix, ids):
        world = self.world
        E = self._ell32
        idx = (ids - _ELL_BASE).astype(np.intp)
        dx, dy, dz = ctx.rays(pix)
        px, py, pz = ctx.points(t, dx, dy, dz)
        cy = E[:, 1].take(idx)
        r = E[:, 3].take(idx)
        inv_r2 = ctx.ell_inv_r2.take(idx)
        gx = (px - ctx.ell_x.take(idx)) * inv_r2
        gy = (py - cy) * ctx.ell_inv_ry2.take(idx)
        gz = (pz - ctx.ell_z.take(idx)) * inv_r2
        inv_norm = gx * gx
        inv_norm += gy * gy
        inv_norm += gz * gz
        np.sqrt(inv_norm, out=inv_norm)
        np.reciprocal(inv_norm, out=inv_norm)
        nx, ny, nz = gx * inv_norm, gy * inv_norm, gz * inv_norm
        u = np.arctan2(nz, nx) * r
        v = cy - py
        # crowns: footprint of the vertical tangent plane
        inv_h = F32(1.0) / np.maximum(np.sqrt(nx * nx + nz * nz), F32(0.2))
        f_u, f_v = ctx.footprints_vertical(t, pix, dx, dy, dz, nx * inv_h, nz * inv_h)
        u += idx.astype(F32) * F32(1.7)
        leaf = world.textures.leaf.sample(u, v, np.maximum(f_u, f_v))
        light = ctx.light(px, pz, ctx.ndotl(nx, ny, nz)) * (F32(0.75) - F32(0.25) * ny)
        shade = F32(0.3) + F32(1.2) * leaf
        shade *= light
        return [E[:, 6 + k].take(idx) * shade for k in range(3)]


def _below(near):
    """A depth safely below ``near`` (metres, float or array): pixels whose depth buffer is not beyond it cannot
    be hit by an object whose nearest point is at ``near``, float32 rounding of the hit included."""
    return near * (1.0 - 1e-4) - 1e-3


def _slab(lo: np.ndarray, hi: np.ndarray, inv_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit parameters ``(t_near, t_far)`` of rays with ``1/direction`` ``inv_d`` through the slab
    between the planes at (origin-relative) offsets ``lo`` and ``hi``."""
    t1 = lo * inv_d
    t2 = hi * inv_d
    near = np.minimum(t1, t2)
    np.maximum(t1, t2, out=t2)
    return near, t2


_NORMAL_QUANTILES: np.ndarray | None = None


def _normal_quantiles() -> np.ndarray:
    """256 quantiles of the standard normal distribution (float32), computed once."""
    global _NORMAL_QUANTILES
    if _NORMAL_QUANTILES is None:
        from statistics import NormalDist

        nd = NormalDist()
        _NORMAL_QUANTILES = np.array([nd.inv_cdf((i + 0.5) / 256) for i in range(256)], dtype=F32)
    return _NORMAL_QUANTILES


def _noise_indices(rng: np.random.Generator, n: int) -> np.ndarray:
    """``n`` random indices (uint8) into :func:`_normal_quantiles`: standard normal noise as
    ``_normal_quantiles().take(idx)``, several times faster than ``standard_normal`` and, at the few grey levels
    of sensor noise, indistinguishable from it."""
    return np.frombuffer(rng.bytes(n), dtype=np.uint8)


_BOX_EDGES = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7],
                       [0, 4], [1, 5], [2, 6], [3, 7]])


def _box_corners(x, z, s, c, hl, hw, y_top, y_bot) -> np.ndarray:
    """Corners ``(N,8,3)`` (map) of upright boxes; corner bits: 1 = +l, 2 = +w, 4 = bottom."""
    sl = np.array([-1, 1, -1, 1, -1, 1, -1, 1], dtype=np.float64)
    sw = np.array([-1, -1, 1, 1, -1, -1, 1, 1], dtype=np.float64)
    by = np.array([0, 0, 0, 0, 1, 1, 1, 1], dtype=np.float64)
    X = x[:, None] + sl * hl[:, None] * s[:, None] + sw * hw[:, None] * c[:, None]
    Z = z[:, None] + sl * hl[:, None] * c[:, None] - sw * hw[:, None] * s[:, None]
    Y = y_top[:, None] + by * (y_bot - y_top)[:, None]
    return np.stack([X, Y, Z], axis=-1)


class _ShadeContext:
    """Per-frame shading facts: camera, rays, light, footprints, road pieces in view, object tables."""

    def __init__(self, renderer: Renderer, frame, phot: FramePhotometry) -> None:
        world = renderer.world
        self.renderer = renderer
        self.phot = phot
        self.R = frame["R"]
        self.anchor = frame["anchor"]
        self.anchor_xz = (float(self.anchor[0]), float(self.anchor[2]))
        o_rel = frame["o_rel"]
        # camera origins (2,3): x and z relative to the anchor, y absolute (map, metres)
        self.origins = np.stack([o_rel[:, 0], o_rel[:, 1] + self.anchor[1], o_rel[:, 2]], axis=1).astype(F32)
        self.D = tuple(d.reshape(-1) for d in frame["D"])
        c = renderer.calib
        self.e_i = (self.R[:, 0] / c.fx).astype(F32)  # ray change per pixel column (map)
        self.e_j = (self.R[:, 1] / c.fy).astype(F32)  # per pixel row
        o = frame["o"]
        self.ground_normal = world.terrain.normal_up(o[0], o[2]).astype(F32)
        lighting = world.preset.lighting
        L = np.asarray(lighting.sun_dir, dtype=np.float64)
        self.L = (L / np.linalg.norm(L)).astype(F32)
        self.ground_ndotl = F32(max(float(self.ground_normal @ self.L), 0.0))
        fw = self.R[:, 2].copy()
        fw[1] = 0.0
        fw /= max(np.linalg.norm(fw), 1e-9)
        self.fw_axis = fw.astype(F32)
        self.rt_axis = np.array([fw[2], 0.0, -fw[0]], dtype=F32)
        s_cam, _ = world.road.road_coordinates(np.array([o[0]]), np.array([o[2]]), list(range(len(world.road.pieces))),
                                               margin_m=5.0)
        s_cam = float(s_cam[0])
        self.pieces = self._pieces_in_view(world, o, s_cam)
        cr = world.crossings_s
        self.crossings = [float(v) for v in cr[(cr > s_cam - 60.0) & (cr < s_cam + MAX_RANGE_M)]]
        self.cloud_offset = (float(np.mod(phot.cloud_offset_m[0], 128.0)), float(np.mod(phot.cloud_offset_m[1], 128.0)))
        self.shadow_offset = (float(np.mod(phot.shadow_offset_m[0], 128.0)), float(np.mod(phot.shadow_offset_m[1], 128.0)))
        self.world = world
        self.split = 0

    def _pieces_in_view(self, world, o: np.ndarray, s_cam: float) -> list[int]:
        """Road pieces near the camera's arc length whose street (plus a margin) can be in front of it."""
        margin = world.road_half_width_m + world.sidewalk_width_m + 40.0
        keep = []
        for i in world.road.pieces_near(s_cam - 60.0, s_cam + MAX_RANGE_M + 60.0):
            xs, zs = world.road.piece_samples(i)
            rel = np.stack([xs - o[0], np.zeros_like(xs), zs - o[2]], axis=1) @ self.R
            ahead = rel[:, 2] > -margin
            near = np.hypot(rel[:, 0], rel[:, 2]) < MAX_RANGE_M + margin
            if np.any(ahead & near):
                keep.append(i)
        return keep

    # ---- per-frame tables, built on first use
    @cached_property
    def box_geometry(self) -> np.ndarray:
        """``(13, N)`` float32 box table for this frame: sin, cos, centre x and z (anchor-relative), half length,
        half width, y_top, y_bot, y_ground, r, g, b and the box index (see :meth:`Renderer._box_geometry`)."""
        table = self.renderer._box_geometry.copy()
        boxes = self.world.boxes
        table[2] = boxes[:, 0] - self.anchor[0]
        table[3] = boxes[:, 1] - self.anchor[2]
        return table

    @cached_property
    def cyl_x(self) -> np.ndarray:
        return (self.world.cylinders[:, 0] - self.anchor[0]).astype(F32)

    @cached_property
    def cyl_z(self) -> np.ndarray:
        return (self.world.cylinders[:, 1] - self.anchor[2]).astype(F32)

    @cached_property
    def cyl_inv_radius(self) -> np.ndarray:
        return (1.0 / self.world.cylinders[:, 2]).astype(F32)

    @cached_property
    def ell_x(self) -> np.ndarray:
        return (self.world.ellipsoids[:, 0] - self.anchor[0]).astype(F32)

    @cached_property
    def ell_z(self) -> np.ndarray:
        return (self.world.ellipsoids[:, 2] - self.anchor[2]).astype(F32)

    @cached_property
    def ell_inv_r2(self) -> np.ndarray:
        return (1.0 / self.world.ellipsoids[:, 3] ** 2).astype(F32)

    @cached_property
    def ell_inv_ry2(self) -> np.ndarray:
        return (1.0 / self.world.ellipsoids[:, 4] ** 2).astype(F32)

    @cached_property
    def _ray_cross(self) -> tuple[np.ndarray, np.ndarray]:
        """``e_i x D`` per image row ``(H,3)`` and ``e_j x D`` per image column ``(W,3)`` (map frame).

        With ``D = R (x~, y~, 1)``, ``e_i = R e_x / fx`` and ``e_j = R e_y / fy``: ``e_i x D = R (0, -1, y~) / fx``
        and ``e_j x D = R (1, 0, -x~) / fy``, so these ray-differential terms depend on the row or the column only.
        """
        r = self.renderer
        R, c = self.R, r.calib
        rows = np.stack([np.zeros(r.H), -np.ones(r.H), r.yt.astype(np.float64)], axis=1) @ R.T / c.fx
        cols = np.stack([np.ones(r.W), np.zeros(r.W), -r.xt.astype(np.float64)], axis=1) @ R.T / c.fy
        return rows, cols

    @cached_property
    def _vertical_u_numerator(self) -> np.ndarray:
        """``|(e_i x D)_y| + |(e_j x D)_y|`` per pixel ``(H*W,)``: see :meth:`footprints_vertical`."""
        rows, cols = self._ray_cross
        return (np.abs(rows[:, 1])[:, None] + np.abs(cols[:, 1])[None, :]).astype(F32).reshape(-1)

    @cached_property
    def _ground_scale(self) -> tuple[np.ndarray, np.ndarray]:
        """Ground footprints per metre of depth along the forward and right axes, per pixel ``(H*W,)`` each."""
        rows, cols = self._ray_cross
        n = self.ground_normal.astype(np.float64)
        Dx, Dy, Dz = self.D
        inv_nD = Dx * F32(n[0])
        inv_nD += Dy * F32(n[1])
        inv_nD += Dz * F32(n[2])
        np.abs(inv_nD, out=inv_nD)
        np.maximum(inv_nD, F32(1e-6), out=inv_nD)
        np.reciprocal(inv_nD, out=inv_nD)
        inv_nD = inv_nD.reshape(self.renderer.H, self.renderer.W)
        out = []
        for a in (self.fw_axis, self.rt_axis):
            m = np.cross(a.astype(np.float64), n)
            num = np.abs(rows @ m).astype(F32)[:, None] + np.abs(cols @ m).astype(F32)[None, :]
            num *= inv_nD
            out.append(num.reshape(-1))
        return out[0], out[1]

    # ---- per-pixel quantities
    def rays(self, pix: np.ndarray):
        """Ray directions ``(dx, dy, dz)`` (map, unit camera z) of pixels ``pix`` (flat indices in one image)."""
        Dx, Dy, Dz = self.D
        return Dx.take(pix), Dy.take(pix), Dz.take(pix)

    def points(self, t, dx, dy, dz):
        """Hit points ``(x, y, z)`` of a group's pixels: x and z relative to the anchor, y absolute (map, metres).
        The first ``self.split`` pixels belong to the left camera, the rest to the right one."""
        k = self.split
        out = []
        for axis, d in enumerate((dx, dy, dz)):
            p = t * d
            p[:k] += self.origins[0, axis]
            p[k:] += self.origins[1, axis]
            out.append(p)
        return out

    def points_xz(self, t, dx, dz):
        """Like :meth:`points`, the anchor-relative x and z only."""
        k = self.split
        out = []
        for axis, d in ((0, dx), (2, dz)):
            p = t * d
            p[:k] += self.origins[0, axis]
            p[k:] += self.origins[1, axis]
            out.append(p)
        return out

    def ndotl(self, nx, ny, nz):
        """Clamped cosine of the sun on normals (map)."""
        L = self.L
        out = nx * L[0]
        out += ny * L[1]
        out += nz * L[2]
        return np.maximum(out, F32(0.0), out=out)

    def light(self, px, pz, ndotl):
        """Irradiance factor at anchor-relative points: ambient + sun * cos * (cloud shadow). A scalar when
        ``ndotl`` is one and there are no shadows."""
        lighting = self.world.preset.lighting
        sun = F32(lighting.sun * self.phot.sun_scale) * ndotl
        if self.phot.shadows:
            tex = self.world.textures.coarse
            sh = tex.sample_level(px * F32(0.5) + F32(self.shadow_offset[0]),
                                  pz * F32(0.5) + F32(self.shadow_offset[1]), 0)
            shadow = np.clip((sh - F32(0.5)) * F32(6.0), 0.0, 1.0)
            sun = sun * (F32(1.0) - F32(lighting.shadow_depth) * shadow)
        return F32(lighting.ambient) + sun

    def ground_footprints(self, t, pix):
        """Footprints (metres) on the ground plane along the forward and right axes (ray differentials)."""
        fw, rt = self._ground_scale
        return t * fw.take(pix), t * rt.take(pix)

    def footprints_vertical(self, t, pix, dx, dy, dz, nx, nz):
        """Footprints ``(f_u, f_v)`` (metres) on vertical surfaces with horizontal unit normals ``(nx, 0, nz)``:
        along the horizontal texture axis ``a = (-nz, 0, nx)`` and along up ``(0, -1, 0)`` (ray differentials).

        ``f_u = t (|a.e_i - k n.e_i| + |a.e_j - k n.e_j|)`` with ``k = a.D / n.D``; as
        ``(a.e)(n.D) - (a.D)(n.e) = (a x n).(e x D)`` and ``a x n = (0, 1, 0)``, that is
        ``t (|(e_i x D)_y| + |(e_j x D)_y|) / |n.D|``, whose numerator depends on the pixel only.
        """
        ei, ej = self.e_i, self.e_j
        nD = nx * dx
        nD += nz * dz
        np.copyto(nD, F32(1e-6), where=np.abs(nD) < 1e-6)
        inv = F32(1.0) / nD
        f_u = self._vertical_u_numerator.take(pix)
        f_u *= np.abs(inv)
        f_u *= t
        ni = nx * ei[0]
        ni += nz * ei[2]
        nj = nx * ej[0]
        nj += nz * ej[2]
        k = dy * inv  # -(up . D) / (n . D)
        ni *= k
        ni -= ei[1]
        f_v = np.abs(ni)
        nj *= k
        nj -= ej[1]
        f_v += np.abs(nj)
        f_v *= t
        return f_u, f_v

    def footprints_horizontal(self, t, dx, dy, dz, sn, cs):
        """Footprints on upward-facing horizontal surfaces along ``(sin, 0, cos)`` and ``(cos, 0, -sin)``."""
        ei, ej = self.e_i, self.e_j
        inv = F32(-1.0) / np.where(np.abs(dy) > 1e-6, dy, F32(-1e-6))  # 1 / (n . D) with n = (0, -1, 0)
        ni, nj = -ei[1], -ej[1]
        out = []
        for ax, az in ((sn, cs), (cs, -sn)):
            k = (ax * dx + az * dz) * inv
            out.append(t * (np.abs(ax * ei[0] + az * ei[2] - k * ni) + np.abs(ax * ej[0] + az * ej[2] - k * nj)))
        return out


@dataclass
class _Face:
    """Box-face pixels of one material: box indices (intp and float32), texture coordinates ``u`` (along the
    face) and ``v`` (height above the box's ground), footprints (metres; prepared, and the larger raw one),
    face flags (``on_top`` None when no pixel is on a top), half sizes, the heights of the box's top and bottom
    above its ground (metres), the box colours and the light on each pixel."""

    ids: np.ndarray
    fid: np.ndarray
    u: np.ndarray
    v: np.ndarray
    fu: Footprint
    fv: Footprint
    f_max: np.ndarray
    on_l: np.ndarray
    on_w: np.ndarray
    on_top: np.ndarray | None
    hl: np.ndarray
    hw: np.ndarray
    height: np.ndarray
    bottom: np.ndarray
    rgb: tuple
    light: np.ndarray


def _colours(f: _Face, scale: np.ndarray, offset=None, tint=None, tint_amount=None) -> list[np.ndarray]:
    """``(box colour * scale + offset + tint * tint_amount) * light`` per channel (offset, tint_amount: arrays or
    None; tint: an RGB triple)."""
    scale = scale * f.light
    if offset is not None:
        offset = offset * f.light
    if tint_amount is not None:
        tint_amount = tint_amount * f.light
    out = []
    for k in range(3):
        col = f.rgb[k] * scale
        if offset is not None:
            col += offset
        if tint_amount is not None:
            col += tint_amount * F32(tint[k])
        out.append(col)
    return out


def _facade(renderer: Renderer, f: _Face, brick: bool = False):
    """Plaster or brick wall with a window grid (first floor up), shop windows, cornice and plinth."""
    floor_h, spacing, win_w, win_h, style, jitter = renderer._facade_fields.take(f.ids, axis=1)
    tex = renderer.world.textures.grain
    u, v, fu, fv = f.u, f.v, f.fu, f.fv
    width = np.where(f.on_l, f.hw, f.hl)
    width *= F32(2)
    grain = tex.sample(u + jitter, v + jitter, f.f_max)
    if brick:  # 0.24 x 0.075 m courses with 12 mm mortar, alternate courses offset by half a brick
        odd = pulse(v, 0.15, 0.075, fv)
        mortar_v = pulse(v, 0.075, 0.012, fv)
        mortar_u = pulse(u, 0.24, 0.012, fu)
        mortar_u += odd * (pulse(u + F32(0.12), 0.24, 0.012, fu) - mortar_u)
        mortar = mortar_u * mortar_v
        np.subtract(mortar_u + mortar_v, mortar, out=mortar)  # 1 - (1 - mortar_v) (1 - mortar_u)
        row = np.floor(v / F32(0.075))
        odd_row = row - F32(2) * np.floor(row * F32(0.5))  # 1 on odd courses (floor: np.mod is slow)
        col = np.floor((u + F32(0.12) * odd_row) / F32(0.24))
        brick_var = (lattice_hash(row, col, 3) - F32(0.5)) * np.clip(F32(1) - f.f_max * F32(8.0), 0, 1)
        wall = (F32(0.75) + F32(0.5) * grain + F32(0.35) * brick_var) * (1 - mortar) + F32(1.25) * mortar
    else:
        wall = F32(0.82) + F32(0.36) * grain
    # windows: a grid of floor_h x spacing cells from the first floor up, shop windows on the ground floor
    inv_sp = F32(1) / spacing
    inv_fh = F32(1) / floor_h
    margin = box(u, 0.6, width - F32(0.6), fu) * box(v, floor_h, f.height - F32(0.9), fv)
    u_win = u - (spacing - win_w) * F32(0.5)
    v_win = v - F32(0.9)
    win = pulse(u_win, spacing, win_w, fu, inv_sp) * pulse(v_win, floor_h, win_h, fv, inv_fh)
    win *= margin
    u_win += F32(0.08)
    v_win += F32(0.08)
    frame = pulse(u_win, spacing, win_w + F32(0.16), fu, inv_sp) * pulse(v_win, floor_h, win_h + F32(0.16), fv, inv_fh)
    frame *= margin
    frame -= win
    np.clip(frame, 0, 1, out=frame)
    shop_top = np.minimum(floor_h - F32(0.5), F32(2.8))
    low = np.flatnonzero((v - fv.half < shop_top) & (v + fv.half > F32(0.5)))
    if len(low):  # shop windows only where the ground-floor band can show
        ul, fu_l, sp_l = u.take(low), fu.take(low), spacing.take(low)
        shop = box(ul, 0.8, width.take(low) - F32(0.8), fu_l) * box(v.take(low), 0.5, shop_top.take(low), fv.take(low))
        shop *= pulse(ul - F32(0.8), sp_l * 2, sp_l * 2 - F32(0.5), fu_l, inv_sp.take(low) * F32(0.5))
        win[low] = np.maximum(win.take(low), shop)
    cell = lattice_hash(np.floor(u * inv_sp), np.floor(v * inv_fh), style)
    glass = F32(0.07) + F32(0.14) * cell + F32(0.1) * grain
    # colour = box colour * scale + offset, with scale = wall * (1 - win - frame) * cornice and plinth shading
    scale = F32(1) - win - frame
    scale *= wall
    ends = np.flatnonzero((v + fv.half > f.height - F32(0.45)) | (v - fv.half < F32(0.45)))
    if len(ends):  # cornice along the top, plinth along the bottom
        ve, fv_e, he = v.take(ends), fv.take(ends), f.height.take(ends)
        shading = (F32(1) - F32(0.25) * box(ve, he - F32(0.45), he + F32(1.0), fv_e)) * (
            F32(1) - F32(0.3) * box(ve, -2.0, 0.45, fv_e))
        scale[ends] *= shading
    offset = glass * win
    offset += F32(0.82) * frame
    if f.on_top is not None:
        scale[f.on_top] = 0.0
        offset[f.on_top] = 0.3
    return _colours(f, scale, offset)


def _car_body(renderer: Renderer, f: _Face):
    tex = renderer.world.textures.grain
    u, v = f.u, f.v
    grain = tex.sample(u * F32(0.25) + f.fid, v * F32(0.25), f.f_max * F32(0.25))
    length = F32(2) * f.hl
    # wheels on the long sides: discs of radius 0.33 m, 0.8 m in from the ends
    rw = F32(0.33)
    vc = F32(0.33) - F32(0.12)
    dv2 = (v - vc) ** 2
    d1 = np.sqrt((u - F32(0.85)) ** 2 + dv2)
    d2 = np.sqrt((u - (length - F32(0.85))) ** 2 + dv2)
    dist = np.minimum(d1, d2)
    inv_fr = F32(1) / np.maximum(f.f_max, F32(1e-3))
    wheel = np.clip((rw - dist) * inv_fr + F32(0.5), 0, 1) * f.on_w
    hub = np.clip((F32(0.14) - dist) * inv_fr + F32(0.5), 0, 1) * f.on_w
    sill = box(v, -1.0, 0.3, f.fv)
    # lights and number plate on the ends
    lamp = (box(u, 0.12, 0.38, f.fu) + box(u, 2 * f.hw - F32(0.38), 2 * f.hw - F32(0.12), f.fu)) * box(
        v, 0.55, 0.72, f.fv) * f.on_l
    plate = box(u, f.hw - F32(0.26), f.hw + F32(0.26), f.fu) * box(v, 0.3, 0.42, f.fv) * f.on_l
    uncovered = F32(1) - lamp - plate
    # paint * (1 - sill) * (1 - wheel) * uncovered, + wheel (tyre, hub) * uncovered + plate, + lamp colour
    scale = (F32(0.85) + F32(0.3) * grain) * (F32(1) - F32(0.6) * sill) * (F32(1) - wheel) * uncovered
    offset = wheel * (F32(0.05) + F32(0.4) * hub) * uncovered + F32(0.9) * plate
    return _colours(f, scale, offset, (0.8, 0.15, 0.1), lamp)


def _car_cabin(renderer: Renderer, f: _Face):
    width = np.where(f.on_l, f.hw, f.hl)
    width *= F32(2)
    glass = box(f.u, 0.08, width - F32(0.08), f.fu) * box(f.v - f.bottom, 0.06, f.height - f.bottom - F32(0.06), f.fv)
    if f.on_top is not None:
        glass *= ~f.on_top
    tex = renderer.world.textures.grain
    refl = tex.sample(f.u * F32(0.5) + f.fid * F32(3.1), f.v, f.f_max * F32(0.5))
    return _colours(f, F32(1) - glass, (F32(0.05) + F32(0.12) * refl) * glass)


def _sign(renderer: Renderer, f: _Face):
    face = f.on_l  # the plate's large faces look along the road
    size = f.height - f.bottom
    v = f.v - f.bottom
    width = F32(2) * f.hw
    inner = box(f.u, 0.06, width - F32(0.06), f.fu) * box(v, 0.06, size - F32(0.06), f.fv)
    bar = box(f.u, 0.15, width - F32(0.15), f.fu) * box(v, size * F32(0.5) - F32(0.06), size * F32(0.5) + F32(0.06), f.fv)
    scale = inner * (F32(1) - bar) * face
    offset = np.where(face, F32(0.92) * (F32(1) - inner) + F32(0.9) * bar, F32(0.5))
    return _colours(f, scale, offset)


def _hedge(renderer: Renderer, f: _Face):
    leaf = renderer.world.textures.leaf.sample(f.u + f.fid * F32(2.3), f.v, f.f_max)
    return _colours(f, F32(0.35) + F32(1.1) * leaf)


def _wall(renderer: Renderer, f: _Face):
    grain = renderer.world.textures.grain.sample(f.u + f.fid * F32(1.3), f.v, f.f_max)
    joint = pulse(f.u, 2.0, 0.02, f.fu)
    cap = box(f.v, f.height - F32(0.12), f.height + F32(1.0), f.fv)
    return _colours(f, (F32(0.8) + F32(0.4) * grain) * (F32(1) - F32(0.5) * joint) * (F32(1) + F32(0.2) * cap))


def _brick_facade(renderer: Renderer, f: _Face):
    return _facade(renderer, f, brick=True)


_MATERIAL_SHADERS = {sc.MAT_FACADE: _facade, sc.MAT_BRICK: _brick_facade, sc.MAT_CAR_BODY: _car_body,
                     sc.MAT_CAR_CABIN: _car_cabin, sc.MAT_SIGN: _sign, sc.MAT_HEDGE: _hedge, sc.MAT_WALL: _wall}
