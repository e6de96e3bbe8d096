"""Exact ray casting of the synthetic street for a rectified stereo pair.

For a left-camera pose ``T_map_cam`` (camera -> map) both cameras are rendered at once: the rays of a
pixel share one direction ``D = R (x~, y~, 1)`` with ``x~ = (u - cx) / fx``, ``y~ = (v - cy) / fy`` and differ
only in their origin (the right camera sits ``baseline_m`` along the left camera's +x). Because ``D`` has a
unit z component in camera coordinates, the ray parameter ``t`` of a hit *is* its metric depth.

Visibility: the terrain quadric is solved in closed form for every pixel; each object that survives
frustum culling is intersected in closed form (slab test for boxes, quadratics for cylinders and
ellipsoids) only inside its screen rectangle (the projection of its clipped bounding box), front to back,
skipping objects already hidden behind the depth buffer. That screen binning is the spatial structure:
a pixel is tested against the few objects that can cover it.

Shading: Lambertian albedo from band-limited procedural textures (mip-mapped noise and box-filtered
stripe patterns, filtered by each pixel's footprint on the surface from ray differentials), lit by a sun,
an ambient term, optional moving cloud shadows and exposure changes, then sensor noise and 8-bit output.
Colour depends only on the surface point (and the filter width), so warping one view into another with
the true depth reproduces it up to filtering and occlusions.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from model.camera import StereoCalibration
from model.geometry import se3_inverse
from model.synthetic import scene as sc
from model.synthetic.photometric import FramePhotometry
from model.synthetic.texture import box, hash01, lattice_hash, pulse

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
            rgb = self._shade(depth, ids, frame, photometry)
        rgb *= F32(photometry.gain)
        if photometry.noise_std > 0:
            rng = np.random.default_rng(list(noise_seed or (0,)))
            noise = _gaussian_noise(rng, rgb.shape)
            noise *= F32(0.5) + rgb
            noise *= F32(photometry.noise_std)
            rgb += noise
        np.clip(rgb, 0.0, 1.0, out=rgb)
        u8 = (rgb * F32(255.0) + F32(0.5)).astype(np.uint8)
        depth = np.where(ids == SKY, F32(0.0), depth).astype(F32)
        left_depth = depth[0]
        disparity = np.where(left_depth > 0, F32(self.calib.fx * self.calib.baseline_m) / np.where(left_depth > 0, left_depth, 1), 0).astype(F32)
        flow = valid = None
        if T_map_cam_next is not None:
            flow, valid = self.flow(left_depth, se3_inverse(T) @ np.asarray(T_map_cam_next, dtype=np.float64))
        return RenderedView(u8[0], u8[1], left_depth, depth[1], disparity, flow, valid, rgb[0], rgb[1])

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

    def _draw_objects(self, frame, depth: np.ndarray, ids: np.ndarray) -> None:
        world = self.world
        jobs = []  # (near, kind, index, x0, x1, y0, y1)
        b = world.boxes
        if len(b):
            centres = np.stack([b[:, 0], 0.5 * (b[:, 5] + b[:, 6]), b[:, 1]], axis=1)
            sel = self._cull(frame, centres, self.box_radius)
            if len(sel):
                s_, c_ = self.box_sin[sel], self.box_cos[sel]
                hl, hw = b[sel, 3], b[sel, 4]
                corners = _box_corners(b[sel, 0], b[sel, 1], s_, c_, hl, hw, b[sel, 5], b[sel, 6])
                X0, X1, Y0, Y1, near = self._rects(frame, corners)
                jobs += [(near[k], 0, int(i), X0[k], X1[k], Y0[k], Y1[k]) for k, i in enumerate(sel)]
        cy = world.cylinders
        if len(cy):
            centres = np.stack([cy[:, 0], 0.5 * (cy[:, 3] + cy[:, 4]), cy[:, 1]], axis=1)
            radii = np.hypot(cy[:, 2], 0.5 * (cy[:, 4] - cy[:, 3]))
            sel = self._cull(frame, centres, radii)
            if len(sel):
                r = cy[sel, 2]
                corners = _box_corners(cy[sel, 0], cy[sel, 1], np.zeros_like(r), np.ones_like(r), r, r,
                                       cy[sel, 3], cy[sel, 4])
                X0, X1, Y0, Y1, near = self._rects(frame, corners)
                jobs += [(near[k], 1, int(i), X0[k], X1[k], Y0[k], Y1[k]) for k, i in enumerate(sel)]
        el = world.ellipsoids
        if len(el):
            centres = el[:, 0:3]
            radii = np.maximum(el[:, 3], el[:, 4])
            sel = self._cull(frame, centres, radii)
            if len(sel):
                r, ry = el[sel, 3], el[sel, 4]
                corners = _box_corners(el[sel, 0], el[sel, 2], np.zeros_like(r), np.ones_like(r), r, r,
                                       el[sel, 1] - ry, el[sel, 1] + ry)
                X0, X1, Y0, Y1, near = self._rects(frame, corners)
                jobs += [(near[k], 2, int(i), X0[k], X1[k], Y0[k], Y1[k]) for k, i in enumerate(sel)]
        jobs.sort(key=lambda j: j[0])
        Dx, Dy, Dz = frame["D"]
        inv_dy = F32(1.0) / Dy
        o_rel = frame["o_rel"]
        anchor = frame["anchor"]
        for near, kind, i, x0, x1, y0, y1 in jobs:
            if x1 <= x0 or y1 <= y0:
                continue
            zb = depth[:, y0:y1, x0:x1]
            if near > 0 and zb.max() < near:
                continue  # hidden behind what is already drawn
            dx, dy, dz = Dx[y0:y1, x0:x1], Dy[y0:y1, x0:x1], Dz[y0:y1, x0:x1]
            if kind == 0:
                t = self._hit_box(i, o_rel, anchor, dx, dy, dz, inv_dy[y0:y1, x0:x1])
                code = i
            elif kind == 1:
                t = self._hit_cylinder(i, o_rel, anchor, dx, dy, dz)
                code = _CYL_BASE + i
            else:
                t = self._hit_ellipsoid(i, o_rel, anchor, dx, dy, dz)
                code = _ELL_BASE + i
            closer = t < zb
            np.copyto(zb, t, where=closer)
            np.copyto(ids[:, y0:y1, x0:x1], np.int32(code), where=closer)

    def _hit_box(self, i, o_rel, anchor, dx, dy, dz, idy):
        """Ray parameters ``(2,h,w)`` of the first hit with upright box ``i`` (inf where missed): slab test in
        the box frame for both cameras; ``idy`` is ``1 / dy``."""
        b = self.world.boxes[i]
        s, c = self.box_sin[i], self.box_cos[i]
        m = o_rel - np.array([b[0] - anchor[0], 0.0, b[1] - anchor[2]])  # camera minus box centre (xz)
        ol = (m[:, 0] * s + m[:, 2] * c).astype(F32)[:, None, None]
        ow = (m[:, 0] * c - m[:, 2] * s).astype(F32)[:, None, None]
        oy = (o_rel[:, 1] + anchor[1]).astype(F32)[:, None, None]
        hl, hw = F32(b[3]), F32(b[4])
        il = dx * F32(s)
        il += dz * F32(c)
        np.reciprocal(il, out=il)
        iw = dx * F32(c)
        iw -= dz * F32(s)
        np.reciprocal(iw, out=iw)
        tn, tf = _slab(-hl - ol, hl - ol, il)
        t1, t2 = _slab(-hw - ow, hw - ow, iw)
        np.maximum(tn, t1, out=tn)
        np.minimum(tf, t2, out=tf)
        t1, t2 = _slab(F32(b[5]) - oy, F32(b[6]) - oy, idy)
        np.maximum(tn, t1, out=tn)
        np.minimum(tf, t2, out=tf)
        miss = tn > tf
        miss |= tn <= 0
        tn[miss] = np.inf
        return tn

    def _hit_cylinder(self, i, o_rel, anchor, dx, dy, dz):
        cy = self.world.cylinders[i]
        mx = (o_rel[:, 0] - (cy[0] - anchor[0])).astype(F32)[:, None, None]
        mz = (o_rel[:, 2] - (cy[1] - anchor[2])).astype(F32)[:, None, None]
        oy = (o_rel[:, 1] + anchor[1]).astype(F32)[:, None, None]
        a = dx * dx + dz * dz
        bb = mx * dx + mz * dz
        cc = mx * mx + mz * mz - F32(cy[2] ** 2)
        disc = bb * bb - a * cc
        t = (-bb - np.sqrt(np.maximum(disc, F32(0)))) / a
        y = oy + t * dy
        ok = (disc >= 0) & (t > 0) & (y >= F32(cy[3])) & (y <= F32(cy[4]))
        return np.where(ok, t, F32(np.inf))

    def _hit_ellipsoid(self, i, o_rel, anchor, dx, dy, dz):
        el = self.world.ellipsoids[i]
        k = F32(el[3] / el[4])
        mx = (o_rel[:, 0] - (el[0] - anchor[0])).astype(F32)[:, None, None]
        my = ((o_rel[:, 1] - (el[1] - anchor[1])) * (el[3] / el[4])).astype(F32)[:, None, None]
        mz = (o_rel[:, 2] - (el[2] - anchor[2])).astype(F32)[:, None, None]
        dyk = dy * k
        a = dx * dx + dyk * dyk + dz * dz
        bb = mx * dx + my * dyk + mz * dz
        cc = mx * mx + my * my + mz * mz - F32(el[3] ** 2)
        disc = bb * bb - a * cc
        t = (-bb - np.sqrt(np.maximum(disc, F32(0)))) / a
        return np.where((disc >= 0) & (t > 0), t, F32(np.inf))

    # ----------------------------------------------------------------------------------------- shading
    def _shade(self, depth, ids, frame, phot: FramePhotometry) -> np.ndarray:
        """Colours ``(2,H,W,3)`` float32 in [0, ~1] of every pixel.

        Pixels are sorted once by shading group (sky, ground, each box material, cylinders, ellipsoids), so
        every shader works on a contiguous slice, and scattered back at the end.
        """
        H, W = self.H, self.W
        n_pix = H * W
        flat_ids = ids.reshape(-1)
        flat_t = depth.reshape(-1)
        Dx, Dy, Dz = (d.reshape(-1) for d in frame["D"])
        key = self._group_keys(flat_ids)
        order = np.argsort(key, kind="stable").astype(np.int32)
        starts = np.concatenate([[0], np.cumsum(np.bincount(key, minlength=_N_GROUPS))])
        in_right = order >= n_pix
        p = order - in_right.astype(np.int32) * np.int32(n_pix)
        t = flat_t.take(order)
        g_ids = flat_ids.take(order)
        dx, dy, dz = Dx.take(p), Dy.take(p), Dz.take(p)
        ctx = _ShadeContext(self, frame, phot)
        out = np.empty((2 * n_pix, 3), dtype=F32)
        for group in range(_N_GROUPS):
            a, b = int(starts[group]), int(starts[group + 1])
            if a == b:
                continue
            k = a + int(np.count_nonzero(~in_right[a:b]))  # pixels a..k-1 are the left camera's
            ctx.split = k - a
            args = (ctx, t[a:b], dx[a:b], dy[a:b], dz[a:b], g_ids[a:b])
            if group == _G_SKY:
                cols = self._shade_sky(*args)
            elif group == _G_GROUND:
                cols = self._shade_ground(*args)
            elif group == _G_CYL:
                cols = self._shade_cylinders(*args)
            elif group == _G_ELL:
                cols = self._shade_ellipsoids(*args)
            else:
                cols = self._shade_boxes(*args, material=group - _G_BOX0)
            where = order[a:b]
            for c in range(3):
                out[where, c] = cols[c]
        return out.reshape(2, H, W, 3)

    def _group_keys(self, flat_ids: np.ndarray) -> np.ndarray:
        """Shading group per pixel (int8): sky, ground, box material 0..5, cylinder, ellipsoid."""
        n_box = len(self._box_group)
        table = np.concatenate([self._box_group, np.array([_G_CYL, _G_ELL, _G_SKY, _G_GROUND], np.int8)])
        # map each id to a row of `table`: boxes to their material, then cylinder, ellipsoid, sky, ground
        row = np.minimum(flat_ids, np.int32(n_box))  # any object id >= n_box -> cylinder row for now
        row = np.where(flat_ids >= _ELL_BASE, np.int32(n_box + 1), row)
        row = np.where(flat_ids < 0, np.int32(n_box + 2) - (flat_ids + 1), row)  # SKY=-1 -> +2, GROUND=-2 -> +3
        return table.take(row)

    def _shade_sky(self, ctx, t, dx, dy, dz, ids):
        look = self.world.preset.look
        norm = np.sqrt(dx * dx + dy * dy + dz * dz)
        elev = np.clip(-dy / norm, 0.0, 1.0)
        mix = np.sqrt(elev)
        up = np.maximum(-dy, F32(0.02))
        tex = self.world.textures.coarse
        cu = dx / up * F32(60.0) + F32(ctx.cloud_offset[0])
        cv = dz / up * F32(60.0) + F32(ctx.cloud_offset[1])
        cloud = tex.sample_level(cu, cv, 2)
        cover = F32(look.cloud_cover)
        amount = np.clip((cloud - (F32(1.0) - cover)) * F32(4.0), 0.0, 1.0) * np.clip(elev * F32(8.0), 0.0, 1.0)
        sun = F32(0.6 + 0.4 * ctx.phot.sun_scale)
        out = []
        for k in range(3):
            sky = F32(look.sky_horizon[k]) * (1 - mix) + F32(look.sky_zenith[k]) * mix
            out.append((sky * (1 - amount) + F32(0.92) * amount) * sun)
        return out

    def _shade_ground(self, ctx, t, dx, dy, dz, ids):
        world = self.world
        look = world.preset.look
        px, pz = ctx.points_xz(t, dx, dz)
        n = ctx.ground_normal
        f_fw, f_rt = ctx.footprints_plane(t, dx, dy, dz, n, (ctx.fw_axis, ctx.rt_axis))
        f_max = np.maximum(f_fw, f_rt)
        s, d = world.road.road_coordinates(px, pz, ctx.pieces, margin_m=2.0, origin=ctx.anchor_xz)
        f_s, f_d = f_fw, f_rt
        ad = np.abs(d)
        w_r, w_s = world.road_half_width_m, world.sidewalk_width_m
        tex = world.textures
        grain = tex.grain.sample(px, pz, f_max)
        stain = tex.coarse.sample_level(px, pz, 1)
        w_road = box(ad, -1.0, w_r, f_d)
        w_kerb = box(ad, w_r, w_r + 0.15, f_d)
        w_walk = box(ad, w_r + 0.15, w_r + w_s, f_d)
        w_verge = np.clip(F32(1.0) - w_road - w_kerb - w_walk, 0.0, 1.0)
        # road markings: centre dashes, parking-lane lines, zebra crossings
        mark = box(d, -0.07, 0.07, f_d) * pulse(s, 9.0, 3.0, f_s)
        mark = np.maximum(mark, box(ad, w_r - 2.2, w_r - 2.08, f_d))
        for s_c in ctx.crossings:
            zebra = box(s, s_c, s_c + 4.0, f_s) * pulse(d + F32(0.25), 1.0, 0.5, f_d) * box(ad, -1.0, w_r - 2.3, f_d)
            mark = np.maximum(mark, zebra)
        asphalt_l = (F32(0.7) + F32(0.6) * grain) * (F32(0.8) + F32(0.4) * stain)
        walk_l = np.zeros_like(px)
        on_walk = np.flatnonzero(w_walk > 0)
        if len(on_walk):  # paving slabs 0.6 m with joints and a little per-slab brightness variation
            sw, dw, fs, fd = s.take(on_walk), d.take(on_walk), f_s.take(on_walk), f_d.take(on_walk)
            joint = np.maximum(pulse(sw, 0.6, 0.025, fs), pulse(dw, 0.6, 0.025, fd))
            fade = np.clip(F32(1.0) - np.maximum(fs, fd) * F32(3.0), 0.0, 1.0)
            slab = F32(1.0) + F32(0.12) * (lattice_hash(np.floor(sw * F32(1 / 0.6)), np.floor(dw * F32(1 / 0.6)),
                                                        world.seed) - F32(0.5)) * fade
            walk_l[on_walk] = (F32(0.8) + F32(0.35) * grain.take(on_walk)) * (F32(1.0) - F32(0.45) * joint) * slab
        verge_l = np.zeros_like(px)
        on_verge = np.flatnonzero(w_verge > 0)
        if len(on_verge):
            leaf = tex.leaf.sample(px.take(on_verge), pz.take(on_verge), f_max.take(on_verge))
            verge_l[on_verge] = (F32(0.5) + F32(0.9) * leaf) * (F32(0.8) + F32(0.4) * stain.take(on_verge))
        light = ctx.light(px, pz, ctx.ground_ndotl)
        out = []
        for k in range(3):
            road_c = F32(look.asphalt[k]) * asphalt_l * (1 - mark) + F32(look.marking[k]) * mark * (F32(0.85) + F32(0.3) * grain)
            col = (w_road * road_c + w_kerb * F32(0.62) * (F32(0.8) + F32(0.4) * grain)
                   + w_walk * F32(look.sidewalk[k]) * walk_l + w_verge * F32(look.verge[k]) * verge_l)
            out.append(col * light)
        return out

    def _shade_boxes(self, ctx, t, dx, dy, dz, ids, material: int):
        world = self.world
        B = self._box32
        px, py, pz = ctx.points(t, dx, dy, dz)
        sn = self._box_sin32.take(ids)
        cs = self._box_cos32.take(ids)
        cx = (world.boxes[:, 0] - ctx.anchor[0]).astype(F32).take(ids)
        cz = (world.boxes[:, 1] - ctx.anchor[2]).astype(F32).take(ids)
        hl = B[:, 3].take(ids)
        hw = B[:, 4].take(ids)
        y_top = B[:, 5].take(ids)
        y_bot = B[:, 6].take(ids)
        y_ground = B[:, 7].take(ids)
        ex, ez = px - cx, pz - cz
        lc = ex * sn + ez * cs
        wc = ex * cs - ez * sn
        e_l = hl - np.abs(lc)
        e_w = hw - np.abs(wc)
        e_t = py - y_top
        on_l = (e_l <= e_w) & (e_l <= e_t)
        on_w = ~on_l & (e_w <= e_t)
        on_top = ~on_l & ~on_w
        sg_l = np.where(lc >= 0, F32(1), F32(-1))
        sg_w = np.where(wc >= 0, F32(1), F32(-1))
        # face normal (map frame) and texture coordinates: u along the face (its horizontal axis is
        # (-nz, 0, nx), left to right seen from outside), v up from the box's ground; on tops u, v = l, w
        nx = np.where(on_l, sg_l * sn, np.where(on_w, sg_w * cs, F32(0)))
        nz = np.where(on_l, sg_l * cs, np.where(on_w, -sg_w * sn, F32(0)))
        ny = np.where(on_top, F32(-1), F32(0))
        u = np.where(on_l, hw - sg_l * wc, np.where(on_w, hl + sg_w * lc, lc))
        v = np.where(on_top, wc, y_ground - py)
        f_u, f_v = ctx.footprints_vertical(t, dx, dy, dz, nx, nz)
        tops = np.flatnonzero(on_top)
        if len(tops):
            fu_top, fv_top = ctx.footprints_horizontal(t.take(tops), dx.take(tops), dy.take(tops), dz.take(tops),
                                                       sn.take(tops), cs.take(tops))
            f_u[tops] = fu_top
            f_v[tops] = fv_top
        ndotl = ctx.ndotl(nx, ny, nz)
        light = ctx.light(px, pz, ndotl)
        part = _Face(ids, u, v, f_u, f_v, on_l, on_w, on_top, hl, hw, y_ground - y_top, y_ground - y_bot,
                     (B[:, 10].take(ids), B[:, 11].take(ids), B[:, 12].take(ids)))
        cols = _MATERIAL_SHADERS[material](self, part)
        return [cols[k] * light for k in range(3)]

    def _shade_cylinders(self, ctx, t, dx, dy, dz, ids):
        world = self.world
        C = self._cyl32
        idx = ids - _CYL_BASE
        px, py, pz = ctx.points(t, dx, dy, dz)
        cx = (world.cylinders[:, 0] - ctx.anchor[0]).astype(F32).take(idx)
        cz = (world.cylinders[:, 1] - ctx.anchor[2]).astype(F32).take(idx)
        rad = C[:, 2].take(idx)
        nx = (px - cx) / rad
        nz = (pz - cz) / rad
        u = np.arctan2(nz, nx) * rad
        v = C[:, 5].take(idx) - py
        f_u, f_v = ctx.footprints_vertical(t, dx, dy, dz, nx, nz)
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
        if len(pole):  # brushed metal
            up, vp = u.take(pole), v.take(pole)
            metal = tex.sample(up + offset.take(pole), vp * F32(0.3), np.maximum(f_u.take(pole), f_v.take(pole) * F32(0.3)))
            shade[pole] = F32(0.8) + F32(0.3) * metal
        band = box(v, 1.0, 1.25, f_v) * (~is_trunk)  # reflective band on poles
        return [(C[:, 7 + k].take(idx) * shade * (1 - band) + F32(0.85) * band) * light for k in range(3)]

    def _shade_ellipsoids(self, ctx, t, dx, dy, dz, ids):
        world = self.world
        E = self._ell32
        idx = ids - _ELL_BASE
        px, py, pz = ctx.points(t, dx, dy, dz)
        cx = (world.ellipsoids[:, 0] - ctx.anchor[0]).astype(F32).take(idx)
        cy = E[:, 1].take(idx)
        cz = (world.ellipsoids[:, 2] - ctx.anchor[2]).astype(F32).take(idx)
        r = E[:, 3].take(idx)
        ry = E[:, 4].take(idx)
        gx, gy, gz = (px - cx) / (r * r), (py - cy) / (ry * ry), (pz - cz) / (r * r)
        norm = np.sqrt(gx * gx + gy * gy + gz * gz)
        nx, ny, nz = gx / norm, gy / norm, gz / norm
        u = np.arctan2(nz, nx) * r
        v = cy - py
        horiz = np.maximum(np.sqrt(nx * nx + nz * nz), F32(0.2))  # crowns: footprint of the vertical tangent plane
        f_u, f_v = ctx.footprints_vertical(t, dx, dy, dz, nx / horiz, nz / horiz)
        leaf = world.textures.leaf.sample(u + idx.astype(F32) * F32(1.7), v, np.maximum(f_u, f_v))
        light = ctx.light(px, pz, ctx.ndotl(nx, ny, nz)) * (F32(0.75) - F32(0.25) * ny)
        shade = F32(0.3) + F32(1.2) * leaf
        return [E[:, 6 + k].take(idx) * shade * light for k in range(3)]


def _slab(lo: np.ndarray, hi: np.ndarray, inv_d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Entry and exit parameters ``(t_near, t_far)`` of rays with ``1/direction`` ``inv_d`` through the slab
    between the planes at (origin-relative) offsets ``lo`` and ``hi``."""
    t1 = lo * inv_d
    t2 = hi * inv_d
    near = np.minimum(t1, t2)
    np.maximum(t1, t2, out=t2)
    return near, t2


_NORMAL_QUANTILES: np.ndarray | None = None


def _gaussian_noise(rng: np.random.Generator, shape: tuple[int, ...]) -> np.ndarray:
    """Standard normal float32 noise (4096-level quantile table indexed by random bytes: ~4x faster than
    ``standard_normal`` and indistinguishable for sensor noise)."""
    global _NORMAL_QUANTILES
    if _NORMAL_QUANTILES is None:
        from statistics import NormalDist

        nd = NormalDist()
        _NORMAL_QUANTILES = np.array([nd.inv_cdf((i + 0.5) / 4096) for i in range(4096)], dtype=F32)
    n = int(np.prod(shape))
    idx = np.frombuffer(rng.bytes(2 * n), dtype=np.uint16) & np.uint16(4095)
    return _NORMAL_QUANTILES.take(idx).reshape(shape)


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
    """Per-frame shading facts: camera, light, footprints, road pieces in view."""

    def __init__(self, renderer: Renderer, frame, phot: FramePhotometry) -> None:
        world = renderer.world
        self.phot = phot
        self.R = frame["R"]
        self.anchor = frame["anchor"]
        self.anchor_xz = (float(self.anchor[0]), float(self.anchor[2]))
        self.o_rel = frame["o_rel"].astype(F32)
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

    def points(self, t, dx, dy, dz):
        """Hit points ``(x, y, z)`` of a group's pixels: x and z relative to the anchor, y absolute (map, metres).
        The first ``self.split`` pixels belong to the left camera, the rest to the right one."""
        k = self.split
        out = []
        for axis, d in enumerate((dx, dy, dz)):
            p = t * d
            p[:k] += self.o_rel[0, axis]
            p[k:] += self.o_rel[1, axis]
            out.append(p)
        out[1] += F32(self.anchor[1])
        return out

    def points_xz(self, t, dx, dz):
        """Like :meth:`points`, the anchor-relative x and z only."""
        k = self.split
        out = []
        for axis, d in ((0, dx), (2, dz)):
            p = t * d
            p[:k] += self.o_rel[0, axis]
            p[k:] += self.o_rel[1, axis]
            out.append(p)
        return out

    def ndotl(self, nx, ny, nz):
        """Clamped cosine of the sun on normals (map)."""
        L = self.L
        return np.maximum(nx * L[0] + ny * L[1] + nz * L[2], F32(0.0))

    def light(self, px, pz, ndotl):
        """Irradiance factor at anchor-relative points: ambient + sun * cos * (cloud shadow)."""
        lighting = self.world.preset.lighting
        sun = F32(lighting.sun * self.phot.sun_scale) * ndotl
        if self.phot.shadows:
            tex = self.world.textures.coarse
            sh = tex.sample_level(px * F32(0.5) + F32(self.shadow_offset[0]),
                                  pz * F32(0.5) + F32(self.shadow_offset[1]), 0)
            shadow = np.clip((sh - F32(0.5)) * F32(6.0), 0.0, 1.0)
            sun = sun * (F32(1.0) - F32(lighting.shadow_depth) * shadow)
        return F32(lighting.ambient) + sun

    def footprints_plane(self, t, dx, dy, dz, n, axes):
        """Footprints (metres) along fixed unit ``axes`` on a plane of constant normal ``n`` (ray differentials)."""
        nD = n[0] * dx + n[1] * dy + n[2] * dz
        ni = F32(n @ self.e_i)
        nj = F32(n @ self.e_j)
        inv = F32(1.0) / np.where(np.abs(nD) > 1e-6, nD, F32(1e-6))
        out = []
        for a in axes:
            aD = a[0] * dx + a[1] * dy + a[2] * dz
            ai = F32(a @ self.e_i)
            aj = F32(a @ self.e_j)
            k = aD * inv
            out.append(t * (np.abs(ai - k * ni) + np.abs(aj - k * nj)))
        return out

    def footprints_vertical(self, t, dx, dy, dz, nx, nz):
        """Footprints ``(f_u, f_v)`` (metres) on vertical surfaces with horizontal unit normals ``(nx, 0, nz)``:
        along the horizontal texture axis ``(-nz, 0, nx)`` and along up ``(0, -1, 0)`` (ray differentials)."""
        ei, ej = self.e_i, self.e_j
        nD = nx * dx + nz * dz
        np.copyto(nD, F32(1e-6), where=np.abs(nD) < 1e-6)
        inv = F32(1.0) / nD
        ni = nx * ei[0] + nz * ei[2]
        nj = nx * ej[0] + nz * ej[2]
        k = (nx * dz - nz * dx) * inv  # (a_u . D) / (n . D)
        f_u = np.abs(nx * ei[2] - nz * ei[0] - k * ni)
        f_u += np.abs(nx * ej[2] - nz * ej[0] - k * nj)
        f_u *= t
        k = dy * inv  # -(up . D) / (n . D)
        f_v = np.abs(k * ni - ei[1])
        f_v += np.abs(k * nj - ej[1])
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
    """Box-face pixels of one material: box ids, texture coordinates ``u`` (along the face) and ``v`` (height
    above the box's ground), footprints (metres), face flags, half sizes, and the heights of the box's top
    and bottom above its ground (metres)."""

    ids: np.ndarray
    u: np.ndarray
    v: np.ndarray
    f_u: np.ndarray
    f_v: np.ndarray
    on_l: np.ndarray
    on_w: np.ndarray
    on_top: np.ndarray
    hl: np.ndarray
    hw: np.ndarray
    height: np.ndarray
    bottom: np.ndarray
    rgb: tuple


def _facade(renderer: Renderer, f: _Face, brick: bool = False):
    """Plaster or brick wall with a window grid (first floor up), shop windows, cornice and plinth."""
    B = renderer._box32
    ids = f.ids
    floor_h = B[:, 13].take(ids)
    spacing = B[:, 14].take(ids)
    win_w = B[:, 15].take(ids)
    win_h = B[:, 16].take(ids)
    style = B[:, 9].take(ids)
    tex = renderer.world.textures.grain
    f_max = np.maximum(f.f_u, f.f_v)
    u, v, fu, fv = f.u, f.v, f.f_u, f.f_v
    width = np.where(f.on_l, F32(2) * f.hw, F32(2) * f.hl)
    jitter = renderer._box_jitter.take(ids)
    grain = tex.sample(u + jitter, v + jitter, f_max)
    if brick:  # 0.24 x 0.075 m courses with 12 mm mortar, alternate courses offset by half a brick
        course = F32(0.075)
        odd = pulse(v, 0.15, 0.075, fv)
        mortar_v = pulse(v, 0.075, 0.012, fv)
        mortar_u = odd * pulse(u + F32(0.12), 0.24, 0.012, fu) + (1 - odd) * pulse(u, 0.24, 0.012, fu)
        mortar = 1 - (1 - mortar_v) * (1 - mortar_u)
        row = np.floor(v / course)
        col = np.floor((u + np.where(np.mod(row, 2) > 0, F32(0.12), F32(0))) / F32(0.24))
        brick_var = (lattice_hash(row, col, 3) - F32(0.5)) * np.clip(
            F32(1) - f_max * F32(8.0), 0, 1)
        wall = (F32(0.75) + F32(0.5) * grain + F32(0.35) * brick_var) * (1 - mortar) + F32(1.25) * mortar
    else:
        wall = F32(0.82) + F32(0.36) * grain
    # windows: a grid of floor_h x spacing cells from the first floor up, shop windows on the ground floor
    margin = box(u, 0.6, width - 0.6, fu) * box(v, floor_h, f.height - 0.9, fv)
    wu = pulse(u - (spacing - win_w) * F32(0.5), spacing, win_w, fu)
    wv = pulse(v - F32(0.9), floor_h, win_h, fv)
    win = wu * wv * margin
    frame_u = pulse(u - (spacing - win_w) * F32(0.5) + F32(0.08), spacing, win_w + F32(0.16), fu)
    frame_v = pulse(v - F32(0.9) + F32(0.08), floor_h, win_h + F32(0.16), fv)
    frame = np.clip(frame_u * frame_v * margin - win, 0, 1)
    shop = box(u, 0.8, width - 0.8, fu) * box(v, 0.5, np.minimum(floor_h - 0.5, 2.8), fv) * pulse(
        u - F32(0.8), spacing * 2, spacing * 2 - 0.5, fu)
    win = np.maximum(win, shop)
    cell = lattice_hash(np.floor(u / spacing), np.floor(v / floor_h), style)
    glass = F32(0.07) + F32(0.14) * cell + F32(0.1) * grain
    cornice = box(v, f.height - 0.45, f.height + 1.0, fv)
    plinth = box(v, -2.0, 0.45, fv)
    roof = f.on_top
    out = []
    for k in range(3):
        base = f.rgb[k] * wall * (1 - F32(0.25) * cornice) * (1 - F32(0.3) * plinth)
        col = base * (1 - win - frame) + glass * win + F32(0.82) * frame
        out.append(np.where(roof, F32(0.3), col))
    return out


def _car_body(renderer: Renderer, f: _Face):
    tex = renderer.world.textures.grain
    f_max = np.maximum(f.f_u, f.f_v)
    u, v = f.u, f.v
    grain = tex.sample(u * F32(0.25) + f.ids.astype(F32), v * F32(0.25), f_max * F32(0.25))
    length = F32(2) * f.hl
    # wheels on the long sides: discs of radius 0.33 m, 0.8 m in from the ends
    rw = F32(0.33)
    vc = F32(0.33) - F32(0.12)
    d1 = np.sqrt((u - F32(0.85)) ** 2 + (v - vc) ** 2)
    d2 = np.sqrt((u - (length - F32(0.85))) ** 2 + (v - vc) ** 2)
    dist = np.minimum(d1, d2)
    fr = np.maximum(f_max, F32(1e-3))
    wheel = np.clip((rw - dist) / fr + F32(0.5), 0, 1) * f.on_w
    hub = np.clip((F32(0.14) - dist) / fr + F32(0.5), 0, 1) * f.on_w
    sill = box(v, -1.0, 0.3, f.f_v)
    # lights and number plate on the ends
    lamp = (box(u, 0.12, 0.38, f.f_u) + box(u, 2 * f.hw - 0.38, 2 * f.hw - 0.12, f.f_u)) * box(v, 0.55, 0.72, f.f_v) * f.on_l
    plate = box(u, f.hw - 0.26, f.hw + 0.26, f.f_u) * box(v, 0.3, 0.42, f.f_v) * f.on_l
    paint = F32(0.85) + F32(0.3) * grain
    lamp_rgb = (0.8, 0.15, 0.1)
    out = []
    for k in range(3):
        col = f.rgb[k] * paint * (1 - F32(0.6) * sill)
        col = col * (1 - wheel) + wheel * (F32(0.05) * (1 - hub) + F32(0.45) * hub)
        col = col * (1 - lamp - plate) + F32(lamp_rgb[k]) * lamp + F32(0.9) * plate
        out.append(col)
    return out


def _car_cabin(renderer: Renderer, f: _Face):
    width = np.where(f.on_l, F32(2) * f.hw, F32(2) * f.hl)
    u = f.u
    glass = box(u, 0.08, width - 0.08, f.f_u) * box(f.v - f.bottom, 0.06, f.height - f.bottom - 0.06, f.f_v) * (1 - f.on_top)
    tex = renderer.world.textures.grain
    refl = tex.sample(u * F32(0.5) + f.ids.astype(F32) * F32(3.1), f.v, np.maximum(f.f_u, f.f_v) * F32(0.5))
    out = []
    for k in range(3):
        out.append(f.rgb[k] * (1 - glass) + (F32(0.05) + F32(0.12) * refl) * glass)
    return out


def _sign(renderer: Renderer, f: _Face):
    face = f.on_l  # the plate's large faces look along the road
    size = f.height - f.bottom
    v = f.v - f.bottom
    width = F32(2) * f.hw
    inner = box(f.u, 0.06, width - 0.06, f.f_u) * box(v, 0.06, size - 0.06, f.f_v)
    bar = box(f.u, 0.15, width - 0.15, f.f_u) * box(v, size * 0.5 - 0.06, size * 0.5 + 0.06, f.f_v)
    out = []
    for k in range(3):
        front = F32(0.92) * (1 - inner) + f.rgb[k] * inner * (1 - bar) + F32(0.9) * bar
        out.append(np.where(face, front, F32(0.5)))
    return out


def _hedge(renderer: Renderer, f: _Face):
    leaf = renderer.world.textures.leaf.sample(f.u + f.ids.astype(F32) * F32(2.3), f.v, np.maximum(f.f_u, f.f_v))
    return [f.rgb[k] * (F32(0.35) + F32(1.1) * leaf) for k in range(3)]


def _wall(renderer: Renderer, f: _Face):
    grain = renderer.world.textures.grain.sample(f.u + f.ids.astype(F32) * F32(1.3), f.v, np.maximum(f.f_u, f.f_v))
    joint = pulse(f.u, 2.0, 0.02, f.f_u)
    cap = box(f.v, f.height - 0.12, f.height + 1.0, f.f_v)
    return [f.rgb[k] * (F32(0.8) + F32(0.4) * grain) * (1 - F32(0.5) * joint) * (1 + F32(0.2) * cap) for k in range(3)]


def _brick_facade(renderer: Renderer, f: _Face):
    return _facade(renderer, f, brick=True)


_MATERIAL_SHADERS = {sc.MAT_FACADE: _facade, sc.MAT_BRICK: _brick_facade, sc.MAT_CAR_BODY: _car_body,
                     sc.MAT_CAR_CABIN: _car_cabin, sc.MAT_SIGN: _sign, sc.MAT_HEDGE: _hedge, sc.MAT_WALL: _wall}
