"""The road centreline: a chain of straight and circular pieces in the ground plane, and the terrain.

Map frame (the frame the world is built in): x right, y down, z forward at the start of the road, like
a camera looking down the road. A heading angle ``theta`` (radians) gives the driving direction
``(sin theta, 0, cos theta)`` and the right-hand side ``(cos theta, 0, -sin theta)``; a positive curvature
(1/m) turns right. Road coordinates of a ground point are ``(s, d)``: arc length along the centreline and
signed offset to the right of it, both metres.

The terrain is a gentle quadric height field ``y = y_ground(x, z)`` (y down, metres), so rays meet it
in closed form and slopes vary smoothly along the route.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class RoadPiece:
    """One piece of centreline: starts at ``(x0, z0)`` with heading ``theta0``, curvature ``kappa`` (1/m, 0 =
    straight, > 0 turns right), arc length ``length`` metres, and begins at arc length ``s0`` of the road."""

    s0: float
    x0: float
    z0: float
    theta0: float
    kappa: float
    length: float

    def point(self, s_local: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Centreline ``(x, z, theta)`` at local arc lengths ``s_local`` (metres from the piece start)."""
        s_local = np.asarray(s_local, dtype=np.float64)
        theta = self.theta0 + self.kappa * s_local
        if self.kappa == 0.0:
            return self.x0 + s_local * np.sin(self.theta0), self.z0 + s_local * np.cos(self.theta0), theta
        k = self.kappa
        x = self.x0 + (np.cos(self.theta0) - np.cos(theta)) / k
        z = self.z0 + (np.sin(theta) - np.sin(self.theta0)) / k
        return x, z, theta

    def local_coordinates(self, x: np.ndarray, z: np.ndarray,
                          origin: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
        """Arc length from the piece start and signed offset ``(s_local, d)`` (metres, float32) of ground points
        ``(x, z)`` given as map coordinates minus ``origin``: the projection onto the (extended) centreline."""
        ox, oz = origin
        if self.kappa == 0.0:
            hx, hz = np.sin(self.theta0), np.cos(self.theta0)
            dx = x - np.float32(self.x0 - ox)
            dz = z - np.float32(self.z0 - oz)
            s_loc = dx * np.float32(hx)
            s_loc += dz * np.float32(hz)
            d = dx * np.float32(hz)
            d -= dz * np.float32(hx)
            return s_loc, d
        k = self.kappa
        cx = self.x0 + np.cos(self.theta0) / k
        cz = self.z0 - np.sin(self.theta0) / k
        vx = x - np.float32(cx - ox)
        vz = z - np.float32(cz - oz)
        theta = np.arctan2(vz, -vx) if k > 0 else np.arctan2(-vz, vx)
        # unwrap around the middle of the piece (floor, as np.mod is slow), then arc length = angle / curvature
        mid = self.theta0 + 0.5 * k * self.length
        theta -= np.float32(mid - np.pi)
        theta -= np.floor(theta * np.float32(0.5 / np.pi)) * np.float32(2 * np.pi)
        theta += np.float32(0.5 * k * self.length - np.pi)  # now the angle turned from theta0
        theta *= np.float32(1.0 / k)
        rho = np.sqrt(vx * vx + vz * vz)
        rho -= np.float32(1.0 / abs(k))
        rho *= np.float32(-np.sign(k))
        return theta, rho


class Road:
    """A centreline made of :class:`RoadPiece` s, with lookups by arc length and by ground position."""

    def __init__(self, pieces: list[RoadPiece]) -> None:
        self.pieces = pieces
        self.length = pieces[-1].s0 + pieces[-1].length
        self._starts = np.array([p.s0 for p in pieces])

    def piece_samples(self, i: int, step_m: float = 5.0) -> tuple[np.ndarray, np.ndarray]:
        """Centreline points ``(x, z)`` along piece ``i`` every ``step_m`` metres, ends included (cached)."""
        cache = self.__dict__.setdefault("_samples", {})
        if i not in cache:
            p = self.pieces[i]
            s = np.linspace(0.0, p.length, max(2, int(np.ceil(p.length / step_m)) + 1))
            x, z, _ = p.point(s)
            cache[i] = (x, z)
        return cache[i]

    def piece_index(self, s: np.ndarray) -> np.ndarray:
        """Index of the piece containing arc length ``s`` (clamped to the road)."""
        return np.clip(np.searchsorted(self._starts, np.asarray(s), side="right") - 1, 0, len(self.pieces) - 1)

    def pose(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centreline ``(x, z, theta, kappa)`` at road arc lengths ``s`` (metres, any shape)."""
        s = np.asarray(s, dtype=np.float64)
        idx = self.piece_index(s)
        x = np.empty_like(s)
        z = np.empty_like(s)
        th = np.empty_like(s)
        kap = np.empty_like(s)
        for i in np.unique(idx):
            m = idx == i
            piece = self.pieces[i]
            x[m], z[m], th[m] = piece.point(s[m] - piece.s0)
            kap[m] = piece.kappa
        return x, z, th, kap

    def offset_point(self, s: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Ground position ``(x, z)`` at road coordinates ``(s, d)`` and the heading there."""
        x, z, th, _ = self.pose(s)
        d = np.asarray(d, dtype=np.float64)
        return x + d * np.cos(th), z - d * np.sin(th), th

    def pieces_near(self, s_lo: float, s_hi: float) -> list[int]:
        """Indices of the pieces overlapping the arc-length interval ``[s_lo, s_hi]``."""
        lo = int(self.piece_index(np.array(s_lo)))
        hi = int(self.piece_index(np.array(s_hi)))
        return list(range(lo, hi + 1))

    def road_coordinates(self, x: np.ndarray, z: np.ndarray, piece_ids: list[int], margin_m: float = 1.0,
                         origin: tuple[float, float] = (0.0, 0.0),
                         reach_m: float | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Road coordinates ``(s, d)`` (metres) of ground points, searched among ``piece_ids``.

        Each point takes the piece whose arc-length range (extended by ``margin_m``) contains its
        projection and whose centreline is nearest. Points no piece claims get ``d = 1e4``.
        ``x, z`` are map coordinates minus ``origin`` (1-D arrays of one length; float32 in, float32 out).
        ``reach_m``: a piece is only tried on the points inside its bounding box grown by that much (faster);
        points nearer than ``reach_m`` to their piece get the same answer, farther ones ``|d| >= reach_m``.
        """
        ox, oz = origin
        dtype = np.result_type(x, np.float32)
        best_s = np.zeros(np.shape(x), dtype=dtype)
        best_d = np.full(np.shape(x), 1e4, dtype=dtype)
        n = np.size(x)
        for i in piece_ids:
            p = self.pieces[i]
            sub = None
            xs, zs = x, z
            if reach_m is not None:
                x0, x1, z0, z1 = self._bounds(i, reach_m + margin_m)
                near = (x > np.float32(x0 - ox)) & (x < np.float32(x1 - ox))
                near &= (z > np.float32(z0 - oz)) & (z < np.float32(z1 - oz))
                count = int(np.count_nonzero(near))
                if count == 0:
                    continue
                if count < 0.6 * n:
                    sub = np.flatnonzero(near)
                    xs, zs = x.take(sub), z.take(sub)
            s_loc, d = p.local_coordinates(xs, zs, (ox, oz))
            s_loc += np.float32(p.s0)
            d_best = best_d if sub is None else best_d.take(sub)
            inside = np.abs(d) < np.abs(d_best)
            inside &= s_loc >= np.float32(p.s0 - margin_m)
            inside &= s_loc <= np.float32(p.s0 + p.length + margin_m)
            if sub is None:
                np.copyto(best_s, s_loc, where=inside)
                np.copyto(best_d, d, where=inside)
            else:
                hit = np.flatnonzero(inside)
                best_s[sub.take(hit)] = s_loc.take(hit)
                best_d[sub.take(hit)] = d.take(hit)
        return best_s, best_d

    def _bounds(self, i: int, grow_m: float) -> tuple[float, float, float, float]:
        """Bounding box ``(x0, x1, z0, z1)`` (map) of piece ``i``'s centreline grown by ``grow_m`` metres (cached)."""
        cache = self.__dict__.setdefault("_bounds_cache", {})
        key = (i, grow_m)
        if key not in cache:
            xs, zs = self.piece_samples(i)
            g = grow_m + 1.0  # + the arc's sagitta between 5 m samples (< 0.3 m for any radius >= 12 m)
            cache[key] = (float(xs.min()) - g, float(xs.max()) + g, float(zs.min()) - g, float(zs.max()) + g)
        return cache[key]

    def sample(self, step_m: float = 1.0) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Centreline samples every ``step_m`` metres: ``(s, x, z, theta)``."""
        s = np.arange(0.0, self.length + 1e-9, step_m)
        x, z, th, _ = self.pose(s)
        return s, x, z, th


def generate_road(rng: np.random.Generator, length_m: float, min_radius_m: float = 12.0) -> Road:
    """A random centreline of at least ``length_m`` metres: straights alternating with bends of both signs.

    Bends are either gentle curves (radius 80-300 m, 10-45 degrees) or junction turns (radius ``min_radius_m``
    to 30 m, 60-90 degrees); the first two bends turn opposite ways and later ones tend to alternate, so
    the route does not spiral.
    """
    pieces: list[RoadPiece] = []
    s = x = z = theta = 0.0
    last_sign = float(rng.choice([-1.0, 1.0]))

    def add(kappa: float, length: float) -> None:
        nonlocal s, x, z, theta
        piece = RoadPiece(s, x, z, theta, kappa, length)
        pieces.append(piece)
        xe, ze, the = piece.point(np.array(length))
        s, x, z, theta = s + length, float(xe), float(ze), float(the)

    add(0.0, float(rng.uniform(60.0, 140.0)))
    bends = 0
    while s < length_m:
        sign = -last_sign if (bends < 2 or rng.random() < 0.7) else last_sign  # the first two: both ways
        bends += 1
        last_sign = sign
        if rng.random() < 0.5:
            radius = float(rng.uniform(min_radius_m, max(min_radius_m, 30.0)))
            angle = float(np.deg2rad(rng.uniform(60.0, 90.0)))
        else:
            radius = float(rng.uniform(80.0, 300.0))
            angle = float(np.deg2rad(rng.uniform(10.0, 45.0)))
        add(sign / radius, radius * angle)
        add(0.0, float(rng.uniform(30.0, 160.0)))
    return Road(pieces)


@dataclass(frozen=True)
class Terrain:
    """Quadric ground ``y = c + gx x + gz z + 0.5 (hxx x^2 + 2 hxz x z + hzz z^2)`` in map coordinates (y down).

    The gradient ``(gx, gz)`` is minus the uphill slope (rise per metre) because y points down.
    """

    c: float
    gx: float
    gz: float
    hxx: float
    hxz: float
    hzz: float

    def height_y(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Ground ``y`` (metres, down) at map positions ``(x, z)``."""
        return self.c + self.gx * x + self.gz * z + 0.5 * (self.hxx * x * x + 2 * self.hxz * x * z + self.hzz * z * z)

    def gradient(self, x: np.ndarray, z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(dy/dx, dy/dz)`` of the ground at ``(x, z)``."""
        return self.gx + self.hxx * x + self.hxz * z, self.gz + self.hxz * x + self.hzz * z

    def normal_up(self, x: np.ndarray, z: np.ndarray) -> np.ndarray:
        """Unit upward normal ``(..., 3)`` (pointing to -y) at ``(x, z)``."""
        dx, dz = self.gradient(np.asarray(x, dtype=np.float64), np.asarray(z, dtype=np.float64))
        n = np.stack([dx, -np.ones_like(dx), dz], axis=-1)
        return n / np.linalg.norm(n, axis=-1, keepdims=True)


def generate_terrain(rng: np.random.Generator, road: Road, max_grade: float = 0.05) -> Terrain:
    """Random gentle terrain whose grade along the whole road stays below ``max_grade`` (rise / run).

    Level at the road's start (``y = 0`` there), with a random tilt plus a saddle/bowl curvature scaled to the
    route's extent, so the route climbs and descends smoothly.
    """
    _, xs, zs, _ = road.sample(5.0)
    tilt = rng.uniform(-0.5, 0.5, size=2) * max_grade
    eig = rng.uniform(-1.0, 1.0, size=2)
    angle = rng.uniform(0, np.pi)
    c, s = np.cos(angle), np.sin(angle)
    Q = np.array([[c, -s], [s, c]])
    H = Q @ np.diag(eig) @ Q.T
    # scale the curvature so |tilt + H p| <= max_grade over the route
    hp = np.abs(H @ np.stack([xs, zs])).max() if len(xs) else 0.0
    room = max_grade - np.abs(tilt).max() * np.sqrt(2)
    scale = room / max(hp, 1e-9) if hp > 0 else 0.0
    H = H * max(scale, 0.0)
    return Terrain(0.0, float(tilt[0]), float(tilt[1]), float(H[0, 0]), float(H[0, 1]), float(H[1, 1]))
