"""The procedural street: road surface zones, buildings, parked cars, poles, signs, hedges and trees.

Everything is placed in road coordinates ``(s, d)`` (see :mod:`model.synthetic.road`) along one random
centreline, so the street follows the road through its bends. Objects are stored as flat float64 tables,
one row per object, which the renderer culls per frame and intersects in closed form:

* boxes (buildings, car bodies and cabins, sign plates, hedges and walls): an upright box with a heading
  ``theta`` (its long axis ``(sin theta, 0, cos theta)`` in the map frame), half length ``hl`` along it,
  half width ``hw`` across it and the vertical extent ``y_top < y_bot`` (map y points down);
* cylinders (poles, tree trunks): upright, centre ``(x, z)``, radius, ``y_top``, ``y_bot``;
* ellipsoids (tree crowns): centre ``(x, y, z)``, horizontal radius, vertical radius.

Materials are integers (``MAT_*``) with per-object style numbers (colour, window layout) in the tables.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from model.synthetic.presets import Preset, get_preset
from model.synthetic.road import Road, Terrain, generate_road, generate_terrain
from model.synthetic.texture import MipTexture, fourier_noise, squash

# materials of box faces / cylinders / ellipsoids
MAT_FACADE = 0      # plaster facade with windows
MAT_CAR_BODY = 1
MAT_CAR_CABIN = 2
MAT_SIGN = 3
MAT_HEDGE = 4
MAT_WALL = 5
MAT_BRICK = 6       # brick facade with windows
N_BOX_MATERIALS = 7
MAT_POLE = 7
MAT_TRUNK = 8
MAT_CROWN = 9

BOX_FIELDS = ("x", "z", "theta", "hl", "hw", "y_top", "y_bot", "y_ground", "material", "style",
              "r", "g", "b", "p0", "p1", "p2", "p3", "p4")
"""Columns of the box table. ``p0..p4`` are material parameters: for facades floor height, window
spacing, window width, window height (metres) and brick (1) or plaster (0), for facades."""
CYL_FIELDS = ("x", "z", "radius", "y_top", "y_bot", "y_ground", "material", "r", "g", "b")
ELL_FIELDS = ("x", "y", "z", "radius", "radius_y", "material", "r", "g", "b")


@dataclass
class Textures:
    """The baked noise textures of one world (see :class:`~model.synthetic.texture.MipTexture`)."""

    grain: MipTexture   # fine isotropic grain, 8 m tile: asphalt, concrete, plaster, bark
    leaf: MipTexture    # blotchy high-contrast, 4 m tile: foliage, grass
    coarse: MipTexture  # large-scale variation, 128 m tile: stains, cloud shadows, sky


@dataclass
class World:
    """A procedural street along a road.

    Attributes:
        preset: the :class:`~model.synthetic.presets.Preset` (looks, lighting defaults, camera rig).
        seed: the seed it was built from.
        road, terrain: centreline and ground height field.
        road_half_width_m, sidewalk_width_m: street cross-section (metres), constant along the road.
        boxes, cylinders, ellipsoids: object tables ``(N, len(*_FIELDS))`` float64, map frame.
        box_s, cyl_s, ell_s: road arc length of each object (for culling along the road).
        textures: baked textures.
        crossings_s: arc lengths of zebra crossings.
        T_map_world: the world frame of the trajectories rendered in this world, as a map pose
            (world -> map); identity unless a drive set it to its first camera.
    """

    preset: Preset
    seed: int
    road: Road
    terrain: Terrain
    road_half_width_m: float
    sidewalk_width_m: float
    boxes: np.ndarray
    cylinders: np.ndarray
    ellipsoids: np.ndarray
    box_s: np.ndarray
    cyl_s: np.ndarray
    ell_s: np.ndarray
    textures: Textures
    crossings_s: np.ndarray = field(default_factory=lambda: np.zeros(0))
    T_map_world: np.ndarray = field(default_factory=lambda: np.eye(4))

    @property
    def n_objects(self) -> int:
        """Number of primitives (boxes + cylinders + ellipsoids)."""
        return len(self.boxes) + len(self.cylinders) + len(self.ellipsoids)


def _bake_textures(rng: np.random.Generator, size: int = 1024) -> Textures:
    grain_field = 0.6 * fourier_noise(rng, size, beta=1.2, low_cut=2.0) + 0.8 * fourier_noise(rng, size, beta=2.2)
    grain = MipTexture(squash(grain_field / grain_field.std(), 1.6), period_m=8.0)
    leaf_field = fourier_noise(rng, size // 2, beta=1.4, low_cut=3.0)
    leaf = MipTexture(squash(leaf_field, 3.0), period_m=4.0)
    coarse_field = fourier_noise(rng, 256, beta=2.6, low_cut=1.0)
    coarse = MipTexture(squash(coarse_field, 1.5), period_m=128.0)
    return Textures(grain, leaf, coarse)


class _Tables:
    """Row builders for the object tables."""

    def __init__(self) -> None:
        self.boxes: list[list[float]] = []
        self.box_s: list[float] = []
        self.cyl: list[list[float]] = []
        self.cyl_s: list[float] = []
        self.ell: list[list[float]] = []
        self.ell_s: list[float] = []

    def box(self, s, x, z, theta, hl, hw, y_top, y_bot, y_ground, material, style=0, rgb=(0.5, 0.5, 0.5),
            params=(0, 0, 0, 0, 0)):
        self.boxes.append([x, z, theta, hl, hw, y_top, y_bot, y_ground, material, style, *rgb, *params])
        self.box_s.append(s)

    def cylinder(self, s, x, z, radius, y_top, y_bot, y_ground, material, rgb):
        self.cyl.append([x, z, radius, y_top, y_bot, y_ground, material, *rgb])
        self.cyl_s.append(s)

    def ellipsoid(self, s, x, y, z, radius, radius_y, material, rgb):
        self.ell.append([x, y, z, radius, radius_y, material, *rgb])
        self.ell_s.append(s)

    def arrays(self):
        def arr(rows, n):
            return np.array(rows, dtype=np.float64).reshape(-1, n)
        return (arr(self.boxes, len(BOX_FIELDS)), arr(self.cyl, len(CYL_FIELDS)), arr(self.ell, len(ELL_FIELDS)),
                np.array(self.box_s), np.array(self.cyl_s), np.array(self.ell_s))


def _clear_of_road(road: Road, xs: np.ndarray, zs: np.ndarray, min_d: float) -> bool:
    """True when every point ``(xs, zs)`` is at least ``min_d`` metres from the centreline (all pieces)."""
    _, d = road.road_coordinates(xs.astype(np.float64), zs.astype(np.float64), list(range(len(road.pieces))),
                                 margin_m=min_d)
    return bool(np.all(np.abs(d) >= min_d))


def _box_outline(x, z, theta, hl, hw) -> tuple[np.ndarray, np.ndarray]:
    """Points on the footprint outline of a box (corners and edge midpoints)."""
    a = np.array([-1, -1, 1, 1, 0, 0, -1, 1, -0.5, 0.5, -0.5, 0.5])
    b = np.array([-1, 1, -1, 1, -1, 1, 0, 0, -1, -1, 1, 1])
    lx, lz = np.sin(theta), np.cos(theta)
    wx, wz = np.cos(theta), -np.sin(theta)
    return x + a * hl * lx + b * hw * wx, z + a * hl * lz + b * hw * wz


def make_world(preset: str | Preset = "kitti-like", seed: int = 0, length_m: float = 1000.0) -> World:
    """Build a street world of at least ``length_m`` metres of road from ``seed`` (deterministic).

    Args:
        preset: a preset name (``kitti-like``, ``malaga-like``) or a :class:`Preset`.
        seed: any int; the same seed and preset give the same world.
        length_m: road length to populate (the drive must fit, plus the view range ahead).
    """
    preset = get_preset(preset) if isinstance(preset, str) else preset
    rng = np.random.default_rng([seed, 1])
    road = generate_road(rng, length_m)
    terrain = generate_terrain(rng, road, max_grade=preset.max_grade)
    textures = _bake_textures(np.random.default_rng([seed, 2]))
    w_r = float(rng.uniform(5.0, 6.2))
    w_s = float(rng.uniform(2.5, 4.0))
    tables = _Tables()
    look = preset.look

    def ground_y(s, d):
        x, z, _ = road.offset_point(np.asarray(s, float), np.asarray(d, float))
        return terrain.height_y(x, z)

    for side in (-1.0, 1.0):
        # ---- buildings, hedges and walls
        s = float(rng.uniform(-20.0, 5.0))
        while s < road.length:
            frontage = float(rng.uniform(7.0, 24.0))
            s_mid = s + 0.5 * frontage
            kind = rng.random()
            if kind < look.lot_gap_prob:  # an open lot with a hedge or a wall along the sidewalk
                hw = 0.35
                d_mid = side * (w_r + w_s + 0.6 + hw)
                x, z, th = (float(v) for v in road.offset_point(np.array(s_mid), np.array(d_mid)))
                hx, hz = _box_outline(x, z, th, 0.5 * frontage, hw)
                if _clear_of_road(road, hx, hz, w_r + w_s):
                    y_g = float(np.max(terrain.height_y(hx, hz)))
                    hedge = rng.random() < 0.6
                    height = float(rng.uniform(0.9, 1.8))
                    rgb = look.hedge_rgb(rng) if hedge else look.wall_rgb(rng)
                    tables.box(s_mid, x, z, th, 0.5 * frontage, hw, y_g - height, y_g + 0.5, y_g,
                               MAT_HEDGE if hedge else MAT_WALL, rgb=rgb)
            else:
                setback = float(rng.uniform(0.0, look.max_setback_m)) if rng.random() < 0.6 else 0.0
                depth = float(rng.uniform(8.0, 16.0))
                floors = int(rng.integers(look.floors[0], look.floors[1] + 1))
                floor_h = float(rng.uniform(2.9, 3.6))
                height = floors * floor_h + float(rng.uniform(0.3, 1.5))
                d_mid = side * (w_r + w_s + setback + 0.5 * depth)
                pushed = False
                for _ in range(4):  # on the inside of bends push the block back until it clears the street
                    x, z, th = (float(v) for v in road.offset_point(np.array(s_mid), np.array(d_mid)))
                    hx, hz = _box_outline(x, z, th, 0.5 * frontage, 0.5 * depth)
                    if _clear_of_road(road, hx, hz, w_r + w_s):
                        pushed = True
                        break
                    d_mid += side * 4.0
                if pushed:
                    y_g = float(np.max(terrain.height_y(hx, hz)))
                    spacing = float(rng.uniform(2.4, 4.0))
                    win_w = float(rng.uniform(0.9, min(1.8, spacing - 0.6)))
                    win_h = float(rng.uniform(1.2, min(2.0, floor_h - 0.8)))
                    brick = 1.0 if rng.random() < look.brick_prob else 0.0
                    rgb = look.facade_rgb(rng, brick > 0)
                    tables.box(s_mid, x, z, th, 0.5 * frontage, 0.5 * depth, y_g - height, y_g + 1.0, y_g,
                               MAT_BRICK if brick else MAT_FACADE, style=int(rng.integers(0, 1 << 20)), rgb=rgb,
                               params=(floor_h, spacing, win_w, win_h, brick))
            s += frontage + (float(rng.uniform(0.0, 3.0)) if rng.random() < 0.5 else 0.0)

        # ---- parked cars in the parking lane (not within 8 m of a tight bend)
        s = float(rng.uniform(0.0, 10.0)) + (15.0 if side > 0 else 0.0)
        while s < road.length:
            if rng.random() < look.car_prob:
                _, _, _, kappa = road.pose(np.array([s - 8.0, s, s + 8.0]))
                if np.all(np.abs(kappa) < 1.0 / 60.0):  # no parking in or near junction turns
                    length = float(rng.uniform(3.8, 4.8))
                    width = float(rng.uniform(1.7, 1.9))
                    d = side * (w_r - 1.05)
                    x, z, th = (float(v) for v in road.offset_point(np.array(s), np.array(d)))
                    if side < 0:
                        th += np.pi
                    th += float(rng.normal(0.0, 0.015))
                    y_g = float(terrain.height_y(x, z))
                    body_h = float(rng.uniform(0.85, 1.0))
                    cabin_h = float(rng.uniform(0.45, 0.6))
                    rgb = look.car_rgb(rng)
                    tables.box(s, x, z, th, 0.5 * length, 0.5 * width, y_g - body_h, y_g + 0.05, y_g,
                               MAT_CAR_BODY, rgb=rgb)
                    shift = float(rng.uniform(-0.3, 0.1)) * length
                    tables.box(s, x + shift * np.sin(th), z + shift * np.cos(th), th, 0.27 * length,
                               0.46 * width, y_g - body_h - cabin_h, y_g - body_h, y_g,
                               MAT_CAR_CABIN, rgb=rgb)
            s += float(rng.uniform(5.0, 9.0))

        # ---- street lights and signs at the kerb, trees in the sidewalk
        s = float(rng.uniform(0.0, 25.0))
        while s < road.length:
            d = side * (w_r + 0.45)
            x, z, _ = (float(v) for v in road.offset_point(np.array(s), np.array(d)))
            y_g = float(terrain.height_y(x, z))
            tables.cylinder(s, x, z, 0.09, y_g - float(rng.uniform(6.0, 8.5)), y_g + 0.3, y_g, MAT_POLE,
                            look.pole_rgb)
            s += float(rng.uniform(18.0, 35.0))
        s = float(rng.uniform(5.0, 60.0))
        while s < road.length:
            d = side * (w_r + 0.35)
            x, z, th = (float(v) for v in road.offset_point(np.array(s), np.array(d)))
            y_g = float(terrain.height_y(x, z))
            top = y_g - float(rng.uniform(2.2, 2.8))
            tables.cylinder(s, x, z, 0.035, top + 0.1, y_g + 0.3, y_g, MAT_POLE, look.pole_rgb)
            tables.box(s, x, z, th, 0.03, 0.35, top - 0.7, top, y_g, MAT_SIGN, rgb=look.sign_rgb(rng))
            s += float(rng.uniform(40.0, 120.0))
        s = float(rng.uniform(0.0, 15.0))
        while s < road.length:
            if rng.random() < look.tree_prob:
                d = side * (w_r + w_s - float(rng.uniform(0.7, 1.1)))
                x, z, _ = (float(v) for v in road.offset_point(np.array(s), np.array(d)))
                y_g = float(terrain.height_y(x, z))
                trunk_h = float(rng.uniform(2.0, 3.2))
                tables.cylinder(s, x, z, float(rng.uniform(0.12, 0.22)), y_g - trunk_h - 0.5, y_g + 0.3, y_g,
                                MAT_TRUNK, look.trunk_rgb(rng))
                r = float(rng.uniform(1.4, 2.6))
                ry = float(rng.uniform(1.6, 3.2))
                tables.ellipsoid(s, x, y_g - trunk_h - ry * 0.8, z, r, ry, MAT_CROWN, look.crown_rgb(rng))
            s += float(rng.uniform(7.0, 14.0))

    crossings = []
    s = float(rng.uniform(40.0, 120.0))
    while s < road.length:
        crossings.append(s)
        s += float(rng.uniform(120.0, 300.0))
    boxes, cyl, ell, box_s, cyl_s, ell_s = tables.arrays()
    return World(preset, seed, road, terrain, w_r, w_s, boxes, cyl, ell, box_s, cyl_s, ell_s, textures,
                 np.array(crossings))


def with_origin(world: World, T_map_world: np.ndarray) -> World:
    """The same world with its trajectory frame set to ``T_map_world`` (world -> map)."""
    from dataclasses import replace

    return replace(world, T_map_world=np.asarray(T_map_world, dtype=np.float64))

