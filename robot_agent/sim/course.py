"""Procedural course: a straw-blanket path on a dirt road between leaf ditches.

The course frame is the ``odom`` frame of every episode: its origin is the
nominal start pose (on the path centreline, heading +x, ground at z = 0).

Lateral layout, from the path centreline outwards on each side::

    | straw | dirt margin | slope | ditch bottom (leaves) | slope | grass, trees |
    0     ~0.75         ~1.3-1.7  +0.6                +1.0     +0.8

Everything is drawn from one seeded ``numpy.random.Generator`` so a seed and
:class:`CourseParams` give the same course, bit for bit. Heights live on a
regular vertex grid (``res`` metres) that becomes the MuJoCo collision height
field; ``types`` is the terrain type of each vertex. :func:`ground_texture`
paints the ground for an :class:`Appearance` (grass, sun, brightness) without
touching the physics.
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
import functools
import math
import threading

import cv2
import numpy as np

__all__ = [
    "Appearance",
    "AppearanceRanges",
    "Course",
    "CourseParams",
    "FAMILIES",
    "Obstacle",
    "TERRAIN_PHYSICS",
    "TERRAIN_TYPES",
    "TerrainPhysics",
    "TextureNoise",
    "Tree",
    "course_shape",
    "generate_course",
    "ground_texture",
    "texture_noise",
    "texture_size",
]

# Terrain codes, in priority order (a wheel or window that touches several
# reports the highest): area types first, then point features.
TERRAIN_TYPES = ("straw", "dirt", "grass", "rock", "root", "ditch", "tree")
STRAW, DIRT, GRASS, ROCK, ROOT, DITCH, TREE = range(7)


@dataclasses.dataclass(frozen=True)
class TerrainPhysics:
    """Resistance a wheel meets on a terrain (applied as a force at the wheel).

    ``rolling_resistance`` is a fraction of the wheel's share of the car's
    weight (opposing the wheel's horizontal velocity, smoothed near zero);
    ``viscous`` is N per m/s per wheel.
    """

    rolling_resistance: float
    viscous: float


# Leaves: 4 wheels x 0.45 x 34 N = 62 N > the 4 x 15 N drive limit, so a car
# with all wheels in the leaves stalls; with two wheels in, it crawls.
TERRAIN_PHYSICS: dict[int, TerrainPhysics] = {
    STRAW: TerrainPhysics(0.03, 0.5),
    DIRT: TerrainPhysics(0.05, 1.0),
    GRASS: TerrainPhysics(0.10, 3.0),
    ROCK: TerrainPhysics(0.05, 1.0),
    ROOT: TerrainPhysics(0.05, 1.0),
    DITCH: TerrainPhysics(0.45, 12.0),
    TREE: TerrainPhysics(0.10, 3.0),
}

# Small-scale roughness (m, standard deviation) per area type:
# (fine ~ one 5 cm cell, mid ~ 15 cm, lumps ~ 30 cm).
_ROUGHNESS = {
    STRAW: (0.0, 0.0028, 0.003),
    DIRT: (0.001, 0.003, 0.003),
    GRASS: (0.0028, 0.005, 0.005),
    DITCH: (0.010, 0.018, 0.030),
}


@dataclasses.dataclass(frozen=True)
class CourseParams:
    """Shape of a course. Lengths in metres."""

    length: float = 70.0  # path ahead of the start (goals at 15/25/45 m fit)
    behind: float = 6.0  # path behind the start
    path_width: float = 1.5  # the straw blanket
    dirt_margin: tuple[float, float] = (0.35, 1.0)  # dirt between straw and road edge
    edge_slope: float = 0.6  # road edge down into the ditch
    ditch_width: float = 1.0  # ditch bottom
    ditch_depth: tuple[float, float] = (0.15, 0.25)
    outer_slope: float = 0.8  # ditch back up to the field
    margin: float = 9.0  # map half-width beyond the centreline
    curviness: float = 0.35  # rad, amplitude of the heading wiggle
    wavelength: tuple[float, float] = (22.0, 60.0)  # m, range of the wiggle's three wavelengths
    straight_start: float = 6.0  # straight path after the start
    tree_spacing: float = 4.5  # mean spacing of the tree rows beyond the ditches
    edge_tree_spacing: float = 22.0  # mean spacing of trees right at the road edge
    root_spacing: float = 6.0  # mean spacing of roots crossing the road
    rock_density: float = 0.5  # rocks per metre of course
    trees: bool = True
    extra_trees: tuple[tuple[float, float, float], ...] = ()  # (x, y, radius)
    # solid objects on or beside the straw (boxes, boulders, logs; colours no
    # training world has): mean spacing along the path, 0 = none
    obstacle_spacing: float = 0.0
    obstacle_on_straw: float = 0.5  # share that reaches into the straw (the rest lie beside it)
    # small-scale roughness of the dirt between the straw and the road edge (fine, mid, lumps: m,
    # as _ROUGHNESS); None: the dirt's default, about as smooth as the straw
    dirt_roughness: tuple[float, float, float] | None = None
    # (x, y, z, radius, (r, g, b)): bright visual-only spheres, for tests
    markers: tuple[tuple[float, float, float, float, tuple[float, float, float]], ...] = ()
    res: float = 0.05  # physics height-field spacing
    texel: float = 0.025  # ground texture resolution
    tile: float = 4.0  # render tile size

    @classmethod
    def test_family(cls, **overrides) -> CourseParams:
        """The v2 benchmark's test courses (``cropnav eval nav --course test``):
        bends that take the straight line to a 25-45 m goal off the straw
        (twice the heading wiggle, 14-30 m wavelengths), a tree at the road
        edge every ~14 m per side, and a solid obstacle every ~12 m on or
        beside the straw, of shapes and colours no training world contains.
        Training worlds stay :class:`CourseParams` () (``--course train``)."""
        base = dict(
            curviness=0.6, wavelength=(14.0, 30.0), straight_start=4.0, edge_tree_spacing=8.0, obstacle_spacing=12.0
        )
        base.update(overrides)
        return cls(**base)


@dataclasses.dataclass(frozen=True)
class Appearance:
    """How the course looks, independently of its physics (the paper's
    "two months later": other grass, sun and brightness)."""

    grass_amount: float = 0.2  # 0..1: green on road edges, ditch slopes, verges
    sun_azimuth_deg: float = 135.0  # where the sunlight comes from, ccw from +x
    sun_elevation_deg: float = 50.0
    brightness: float = 1.0
    texture_seed: int = 0  # speckle that is not tied to the physics

    @classmethod
    def two_months_later(cls) -> Appearance:
        return cls(
            grass_amount=0.75,
            sun_azimuth_deg=250.0,
            sun_elevation_deg=30.0,
            brightness=0.78,
            texture_seed=1,
        )

    @classmethod
    def randomised(cls, rng: np.random.Generator | int, *, ranges: AppearanceRanges | None = None) -> Appearance:
        """A random look for a training world, drawn from ``ranges`` (default
        :class:`AppearanceRanges` ()): never within its gaps of the held-out
        look (:meth:`two_months_later`) on any parameter. Deterministic per
        generator state (an int seeds a fresh one)."""
        return (ranges or AppearanceRanges()).sample(rng)

    @classmethod
    def for_world(cls, seed: int, *, ranges: AppearanceRanges | None = None) -> Appearance:
        """The randomised look of world ``seed`` (a function of the seed and ``ranges`` only)."""
        return cls.randomised(np.random.default_rng(np.random.SeedSequence([int(seed), 0xA99E])), ranges=ranges)

    @property
    def sun_direction(self) -> np.ndarray:
        """Unit vector pointing towards the sun (course frame)."""
        az, el = math.radians(self.sun_azimuth_deg), math.radians(self.sun_elevation_deg)
        return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


# The parameters Appearance.randomised draws, in draw order.
_RANDOMISED = ("grass_amount", "sun_azimuth_deg", "sun_elevation_deg", "brightness")


@dataclasses.dataclass(frozen=True, kw_only=True)
class AppearanceRanges:
    """Where :meth:`Appearance.randomised` draws training looks from.

    Each parameter is uniform over its range less an open gap of half width
    ``*_gap`` around the ``held_out`` look's value (azimuth: on the circle),
    so that no training world looks like the test appearance in any single
    parameter, while the ranges reach past it on both sides (the model
    interpolates rather than extrapolates). ``texture_seed`` is drawn from
    [2, 2**31), never the default's 0 nor two_months_later's 1. The defaults,
    around two_months_later (grass 0.75, sun 250 deg at 30 deg, brightness 0.78):

    | parameter | range | excluded | allowed |
    |---|---|---|---|
    | grass_amount | 0-1 | 0.60-0.90 | 0-0.60, 0.90-1 |
    | sun_azimuth_deg | 0-360 | 210-290 | 290 round through 0 to 210 |
    | sun_elevation_deg | 15-70 | 24-36 | 15-24, 36-70 |
    | brightness | 0.60-1.25 | 0.70-0.86 | 0.60-0.70, 0.86-1.25 |
    """

    grass_amount: tuple[float, float] = (0.0, 1.0)
    grass_amount_gap: float = 0.15
    sun_azimuth_deg: tuple[float, float] = (0.0, 360.0)
    sun_azimuth_deg_gap: float = 40.0
    sun_elevation_deg: tuple[float, float] = (15.0, 70.0)
    sun_elevation_deg_gap: float = 6.0
    brightness: tuple[float, float] = (0.60, 1.25)
    brightness_gap: float = 0.08
    held_out: Appearance = Appearance.two_months_later()

    def __post_init__(self):
        for name in _RANDOMISED:
            lo, hi = getattr(self, name)
            gap = getattr(self, f"{name}_gap")
            if not hi > lo or gap < 0:
                raise ValueError(f"AppearanceRanges.{name}: range {lo}-{hi}, gap {gap}")
            c = getattr(self.held_out, name)
            if name == "sun_azimuth_deg":
                covered = min(hi - lo, 2 * gap) >= 360.0
            else:
                covered = c - gap <= lo and c + gap >= hi
            if covered:
                raise ValueError(f"AppearanceRanges.{name}: the gap around {c} covers the whole range {lo}-{hi}")

    def distance(self, name: str, value: float) -> float:
        """|value - held_out's| for one parameter (azimuth: the shorter way round)."""
        d = abs(float(value) - float(getattr(self.held_out, name)))
        return min(d % 360.0, 360.0 - d % 360.0) if name == "sun_azimuth_deg" else d

    def excludes(self, appearance: Appearance) -> bool:
        """True when ``appearance`` is outside the held-out look's gap on every parameter."""
        return appearance.texture_seed != self.held_out.texture_seed and all(
            self.distance(n, getattr(appearance, n)) >= getattr(self, f"{n}_gap") for n in _RANDOMISED
        )

    def sample(self, rng: np.random.Generator | int) -> Appearance:
        if not isinstance(rng, np.random.Generator):
            rng = np.random.default_rng(rng)
        values: dict[str, float] = {}
        for name in _RANDOMISED:
            lo, hi = getattr(self, name)
            gap = getattr(self, f"{name}_gap")
            for _ in range(10_000):  # rejection: uniform over the range less the gap
                v = float(rng.uniform(lo, hi))
                if self.distance(name, v) >= gap:
                    break
            else:  # pragma: no cover - __post_init__ refuses a gap that leaves nothing
                raise RuntimeError(f"no {name} outside the gap")
            values[name] = v % 360.0 if name == "sun_azimuth_deg" else v
        return Appearance(**values, texture_seed=int(rng.integers(2, 2**31)))


# Course families by name: where collection and training happen, and where the
# navigation benchmark tests (docs/NAVIGATION.md, "The v2 benchmark").
FAMILIES: dict[str, CourseParams] = {"train": CourseParams(), "test": CourseParams.test_family()}


@dataclasses.dataclass(frozen=True)
class Tree:
    x: float
    y: float
    radius: float  # trunk
    height: float  # trunk
    crown_radius: float
    crown_z: float  # crown centre height


@dataclasses.dataclass(frozen=True)
class Obstacle:
    """A solid object: ``box`` (half sizes x, y, z), ``boulder`` (a sphere
    sunk to its centre: size[0] = radius) or ``log`` (a cylinder lying on the
    ground: size[0] = radius, size[1] = half length), at (x, y) on the ground,
    turned by ``yaw``. Touching one is a collision, like a trunk."""

    kind: str
    x: float
    y: float
    z: float  # ground height under the centre
    yaw: float
    size: tuple[float, float, float]
    rgb: tuple[float, float, float]

    def footprint(self) -> np.ndarray:
        """Corners (4, 2) of its footprint rectangle (a boulder: the square around its circle)."""
        if self.kind == "boulder":
            hx = hy = self.size[0]
        elif self.kind == "log":
            hx, hy = self.size[1], self.size[0]
        else:
            hx, hy = self.size[0], self.size[1]
        c, s = math.cos(self.yaw), math.sin(self.yaw)
        loc = np.array([[hx, hy], [-hx, hy], [-hx, -hy], [hx, -hy]])
        return np.array([self.x, self.y]) + loc @ np.array([[c, s], [-s, c]])


# Saturated colours that no training world contains (its ground, trunks and
# crowns are browns, greens and greys).
_OBSTACLE_COLOURS = ((0.10, 0.35, 0.85), (0.95, 0.45, 0.05), (0.85, 0.85, 0.90), (0.60, 0.15, 0.65), (0.95, 0.85, 0.10))


@dataclasses.dataclass(eq=False)
class Course:
    """A generated course. Coordinates are in the course (= odom) frame."""

    seed: int
    params: CourseParams
    s: np.ndarray  # (N,) arc length along the centreline, 0 at the start
    centerline: np.ndarray  # (N, 2) x, y every 0.1 m
    heading: np.ndarray  # (N,) rad
    x0: float  # grid origin (vertex (0, 0))
    y0: float
    res: float
    heights: np.ndarray  # (ny, nx) float32, vertex heights (m)
    types: np.ndarray  # (ny, nx) uint8 terrain codes
    trees: tuple[Tree, ...]
    layers: dict[str, np.ndarray]  # for the texture: root/rock heights, lateral layout
    nearest: np.ndarray  # (ny, nx) int32: index of the nearest centreline sample
    path_half: np.ndarray  # (N,) half width of the straw blanket along s (before its ragged edge)
    obstacles: tuple[Obstacle, ...] = ()

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    @property
    def bounds(self) -> tuple[float, float, float, float]:
        """(xmin, xmax, ymin, ymax) of the map."""
        ny, nx = self.heights.shape
        return (self.x0, self.x0 + (nx - 1) * self.res, self.y0, self.y0 + (ny - 1) * self.res)

    @property
    def path_length(self) -> float:
        return self.params.length

    # -- along the path -------------------------------------------------
    def point_along(self, distance_m: float) -> np.ndarray:
        """The centreline point ``distance_m`` along the path from the start (x, y)."""
        return np.array(
            [np.interp(distance_m, self.s, self.centerline[:, 0]), np.interp(distance_m, self.s, self.centerline[:, 1])]
        )

    def heading_along(self, distance_m: float) -> float:
        return float(np.interp(distance_m, self.s, self.heading))

    def goals(self, distances: tuple[float, ...] = (15.0, 25.0, 45.0)) -> np.ndarray:
        return np.stack([self.point_along(d) for d in distances])

    def frenet(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        """Arc length ``s`` of the nearest centreline point and signed lateral
        offset ``d`` (+ left of the path direction) for points (x, y)."""
        x = np.asarray(x, dtype=np.float64)
        y = np.asarray(y, dtype=np.float64)
        i, j = self._cell(x, y)
        k = self.nearest[i, j]
        px = x - self.centerline[k, 0]
        py = y - self.centerline[k, 1]
        c, sn = np.cos(self.heading[k]), np.sin(self.heading[k])
        return self.s[k] + px * c + py * sn, -px * sn + py * c

    def beyond_straw(self, x, y) -> np.ndarray:
        """How far (m) points lie outside the straw blanket: |d| minus the
        blanket's half width at their s (negative on the straw). The ragged
        edge (+-3.5 cm) is ignored: this is the blanket's nominal edge."""
        s, d = self.frenet(x, y)
        return np.abs(d) - np.interp(s, self.s, self.path_half)

    # -- terrain queries -----------------------------------------------------
    def _cell(self, x, y) -> tuple[np.ndarray, np.ndarray]:
        ny, nx = self.heights.shape
        j = np.clip(np.rint((np.asarray(x) - self.x0) / self.res).astype(np.int64), 0, nx - 1)
        i = np.clip(np.rint((np.asarray(y) - self.y0) / self.res).astype(np.int64), 0, ny - 1)
        return i, j

    def terrain_code_at(self, x, y) -> np.ndarray:
        """Terrain codes (indices into TERRAIN_TYPES) at points, vectorised."""
        i, j = self._cell(x, y)
        return self.types[i, j]

    def terrain_at(self, x: float, y: float) -> str:
        """'straw' | 'dirt' | 'ditch' | 'root' | 'rock' | 'grass' | 'tree'."""
        return TERRAIN_TYPES[int(self.terrain_code_at(x, y))]

    def height_at(self, x, y) -> np.ndarray:
        """Ground height (bilinear between height-field vertices)."""
        ny, nx = self.heights.shape
        fx = np.clip((np.asarray(x, dtype=np.float64) - self.x0) / self.res, 0, nx - 1.000001)
        fy = np.clip((np.asarray(y, dtype=np.float64) - self.y0) / self.res, 0, ny - 1.000001)
        j, i = np.floor(fx).astype(np.int64), np.floor(fy).astype(np.int64)
        tx, ty = fx - j, fy - i
        h = self.heights
        return (
            h[i, j] * (1 - tx) * (1 - ty)
            + h[i, j + 1] * tx * (1 - ty)
            + h[i + 1, j] * (1 - tx) * ty
            + h[i + 1, j + 1] * tx * ty
        )

    def inside(self, x: float, y: float, margin: float = 0.0) -> bool:
        xmin, xmax, ymin, ymax = self.bounds
        return xmin + margin <= x <= xmax - margin and ymin + margin <= y <= ymax - margin

    def find(
        self, code: int, *, s_range: tuple[float, float] = (2.0, 60.0), d_range: tuple[float, float] = (-10.0, 10.0)
    ) -> np.ndarray:
        """Grid points (x, y) of one terrain code within an s and d window."""
        sel = self.types == code
        ii, jj = np.nonzero(sel)
        x = self.x0 + jj * self.res
        y = self.y0 + ii * self.res
        s, d = self.frenet(x, y)
        keep = (s >= s_range[0]) & (s <= s_range[1]) & (d >= d_range[0]) & (d <= d_range[1])
        return np.stack([x[keep], y[keep]], axis=1)


# ---------------------------------------------------------------------------
# noise helpers


def _noise2d(rng: np.random.Generator, shape: tuple[int, int], sigma: float) -> np.ndarray:
    """Gaussian-filtered white noise with unit standard deviation; ``sigma`` in cells."""
    ny, nx = shape
    if sigma >= 4.0:
        step = sigma / 2.0
        cy, cx = int(math.ceil(ny / step)) + 3, int(math.ceil(nx / step)) + 3
        small = cv2.GaussianBlur(rng.standard_normal((cy, cx)).astype(np.float32), (0, 0), 2.0)
        big = cv2.resize(small, (int(round(cx * step)), int(round(cy * step))), interpolation=cv2.INTER_CUBIC)
        out = big[:ny, :nx]
    else:
        out = rng.standard_normal(shape).astype(np.float32)
        if sigma > 0:
            out = cv2.GaussianBlur(out, (0, 0), sigma)
    out = out - out.mean()
    out /= out.std() + 1e-12  # in place: float32 already
    return out


def _noise1d(rng: np.random.Generator, n: int, sigma: float) -> np.ndarray:
    w = rng.standard_normal(n + int(6 * sigma) * 2)
    k = np.exp(-0.5 * (np.arange(-int(3 * sigma), int(3 * sigma) + 1) / sigma) ** 2)
    out = np.convolve(w, k / k.sum(), mode="same")[int(6 * sigma) : int(6 * sigma) + n]
    out -= out.mean()
    return out / (out.std() + 1e-12)


class _Along:
    """``np.interp(x, xp, fp)`` for many ``fp`` over the same ``x`` and ``xp``:
    the search is done once. Each value is computed as numpy's interp computes
    it (the same slope, the same operations in float64), so the results are
    the same bit for bit. Called with two profiles, it reads the first where
    ``left`` and the second elsewhere (the two sides of the road)."""

    def __init__(self, x: np.ndarray, xp: np.ndarray, left: np.ndarray):
        x = np.asarray(x, dtype=np.float64).ravel()
        self.shape = np.shape(left)
        n = len(xp)
        j = np.searchsorted(xp, x, side="right") - 1
        # the few points at or beyond the ends, or exactly on a sample (there
        # interp returns the sample itself): indices, not masks over every point
        self.below = np.flatnonzero(j < 0)
        self.above = np.flatnonzero(j >= n - 1)
        self.j = np.clip(j, 0, n - 2)
        at = xp[self.j]
        self.exact = np.flatnonzero(at == x)
        self.dx = x - at
        self.right = ~np.asarray(left).ravel()
        self.jr = self.j + n * self.right  # into both sides' table
        self.n = n
        self.dxp = np.diff(xp)

    def __call__(self, fp: np.ndarray, fp_right: np.ndarray | None = None) -> np.ndarray:
        slope = (fp[1:] - fp[:-1]) / self.dxp  # numpy's interp's slopes
        if fp_right is None:
            j = self.j
            first, last = fp[0], fp[self.n - 1]
        else:  # both sides in one table, indexed per point
            slope = np.concatenate([slope, [0.0], (fp_right[1:] - fp_right[:-1]) / self.dxp])
            fp = np.concatenate([fp, fp_right])
            j = self.jr
            r = self.right
            first = np.where(r[self.below], fp_right[0], fp[0])
            last = np.where(r[self.above], fp[-1], fp[self.n - 1])
        lo = fp[j]
        out = slope[j] * self.dx + lo
        out[self.exact] = lo[self.exact]
        out[self.above] = last
        out[self.below] = first
        return out.astype(np.float32).reshape(self.shape)


def _smoothstep(t):
    t = np.clip(t, 0.0, 1.0)
    return t * t * (3 - 2 * t)


def _stamp_polyline(
    field: np.ndarray, x0: float, y0: float, res: float, pts: np.ndarray, height: float, sigma: float
) -> None:
    """field = max(field, height * exp(-dist^2 / 2 sigma^2)) around a polyline."""
    ny, nx = field.shape
    pad = 3 * sigma
    jx0 = max(int((pts[:, 0].min() - pad - x0) / res), 0)
    jx1 = min(int((pts[:, 0].max() + pad - x0) / res) + 2, nx)
    iy0 = max(int((pts[:, 1].min() - pad - y0) / res), 0)
    iy1 = min(int((pts[:, 1].max() + pad - y0) / res) + 2, ny)
    if jx0 >= jx1 or iy0 >= iy1:
        return
    gx = x0 + np.arange(jx0, jx1) * res
    gy = y0 + np.arange(iy0, iy1) * res
    X, Y = np.meshgrid(gx, gy)
    best = np.full(X.shape, np.inf)
    for a, b in zip(pts[:-1], pts[1:]):
        ab = b - a
        t = np.clip(((X - a[0]) * ab[0] + (Y - a[1]) * ab[1]) / max(ab @ ab, 1e-12), 0, 1)
        dx = X - (a[0] + t * ab[0])
        dy = Y - (a[1] + t * ab[1])
        best = np.minimum(best, dx * dx + dy * dy)
    bump = (height * np.exp(-0.5 * best / sigma**2)).astype(np.float32)
    np.maximum(field[iy0:iy1, jx0:jx1], bump, out=field[iy0:iy1, jx0:jx1])


def _stamp_rock(
    field: np.ndarray,
    x0: float,
    y0: float,
    res: float,
    cx: float,
    cy: float,
    a: float,
    b: float,
    ang: float,
    height: float,
) -> None:
    ny, nx = field.shape
    r = max(a, b)
    jx0, jx1 = max(int((cx - r - x0) / res), 0), min(int((cx + r - x0) / res) + 2, nx)
    iy0, iy1 = max(int((cy - r - y0) / res), 0), min(int((cy + r - y0) / res) + 2, ny)
    if jx0 >= jx1 or iy0 >= iy1:
        return
    X, Y = np.meshgrid(x0 + np.arange(jx0, jx1) * res - cx, y0 + np.arange(iy0, iy1) * res - cy)
    c, s = math.cos(ang), math.sin(ang)
    u, v = (X * c + Y * s) / a, (-X * s + Y * c) / b
    cap = (height * np.sqrt(np.clip(1 - u * u - v * v, 0, None))).astype(np.float32)
    np.maximum(field[iy0:iy1, jx0:jx1], cap, out=field[iy0:iy1, jx0:jx1])


# ---------------------------------------------------------------------------
# generation


def generate_course(seed: int = 0, params: CourseParams | None = None) -> Course:
    """The course for ``seed`` (cached: the same seed and params give the same object)."""
    return _generate(int(seed), params or CourseParams())


def _course_rng(seed: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, 0x5EED_C0]))


def _centreline(rng: np.random.Generator, p: CourseParams):
    """The course's first draws: arc length, heading and centreline every ``ds``."""
    ds = 0.1
    s = np.arange(-p.behind, p.length + 12.0 + 1e-9, ds)
    wiggle = np.zeros_like(s)
    for _ in range(3):
        lam = rng.uniform(*p.wavelength)
        wiggle += rng.uniform(0.4, 1.0) * np.sin(2 * np.pi * s / lam + rng.uniform(0, 2 * np.pi))
    wiggle *= p.curviness / max(np.abs(wiggle).max(), 1e-9)
    ramp = _smoothstep((s - p.straight_start) / 10.0)
    heading = wiggle * ramp
    k0 = int(round(p.behind / ds))
    cx = np.concatenate([[0.0], np.cumsum(np.cos(heading[:-1]) * ds)])
    cy = np.concatenate([[0.0], np.cumsum(np.sin(heading[:-1]) * ds)])
    cx -= cx[k0]
    cy -= cy[k0]
    s = s - s[k0]
    return ds, s, heading, cx, cy


def _grid_box(p: CourseParams, cx: np.ndarray, cy: np.ndarray) -> tuple[float, float, float, float, int, int]:
    """The map around a centreline: (xmin, xmax, ymin, ymax) on tile multiples, and its vertices (nx, ny)."""
    T = p.tile
    xmin = math.floor((cx.min() - p.margin) / T) * T
    xmax = math.ceil((cx.max() + p.margin * 0.25) / T) * T
    ymin = math.floor((cy.min() - p.margin) / T) * T
    ymax = math.ceil((cy.max() + p.margin) / T) * T
    nx = int(round((xmax - xmin) / p.res)) + 1
    ny = int(round((ymax - ymin) / p.res)) + 1
    return xmin, xmax, ymin, ymax, nx, ny


def course_shape(seed: int, params: CourseParams | None = None) -> tuple[int, int]:
    """(ny, nx): the height field's shape of course ``seed``, from its centreline
    alone (a few milliseconds, without generating the course)."""
    p = params or CourseParams()
    _, _, _, cx, cy = _centreline(_course_rng(int(seed)), p)
    return _grid_box(p, cx, cy)[5:3:-1]


@functools.lru_cache(maxsize=4)
def _generate(seed: int, p: CourseParams) -> Course:
    rng = _course_rng(seed)

    # -- centreline -----------------------------------------------------------
    ds, s, heading, cx, cy = _centreline(rng, p)
    centerline = np.stack([cx, cy], axis=1)

    # -- grid -------------------------------------------------------------
    xmin, xmax, ymin, ymax, nx, ny = _grid_box(p, cx, cy)
    res = p.res
    gx = xmin + np.arange(nx) * res
    gy = ymin + np.arange(ny) * res

    # nearest centreline sample for every vertex (distance transform with labels)
    seed_img = np.ones((ny, nx), np.uint8)
    jj = np.clip(np.rint((cx - xmin) / res).astype(int), 0, nx - 1)
    ii = np.clip(np.rint((cy - ymin) / res).astype(int), 0, ny - 1)
    seed_img[ii, jj] = 0
    _, labels = cv2.distanceTransformWithLabels(seed_img, cv2.DIST_L2, 5, labelType=cv2.DIST_LABEL_PIXEL)
    lab2k = np.zeros(int(labels.max()) + 1, np.int32)
    lab2k[labels[ii, jj]] = np.arange(len(s), dtype=np.int32)
    nearest = lab2k[labels]
    del labels
    X = gx[None, :].astype(np.float32)
    Y = gy[:, None].astype(np.float32)
    # per centreline sample, then gathered (the same values as computed per vertex)
    px = X - cx.astype(np.float32)[nearest]
    py = Y - cy.astype(np.float32)[nearest]
    hc = np.cos(heading).astype(np.float32)[nearest]
    hs = np.sin(heading).astype(np.float32)[nearest]
    S = s.astype(np.float32)[nearest] + px * hc + py * hs
    D = -px * hs + py * hc
    del px, py, hc, hs

    # -- along-path profiles (per side: 0 = left, 1 = right) -------------------
    n = len(s)
    sig = 40  # samples (4 m)
    path_half = 0.5 * p.path_width + 0.04 * _noise1d(rng, n, sig)
    margins, depths, ditch_w = [], [], []
    for _ in range(2):
        lo, hi = p.dirt_margin
        margins.append(lo + (hi - lo) * (0.5 + 0.5 * np.tanh(_noise1d(rng, n, 60))))
        dlo, dhi = p.ditch_depth
        depths.append(np.clip(0.5 * (dlo + dhi) + 0.35 * (dhi - dlo) * _noise1d(rng, n, 60), dlo, dhi))
        ditch_w.append(p.ditch_width * (1 + 0.2 * _noise1d(rng, n, 60)))

    left = D >= 0
    along = _Along(S, s, left)  # one search for the seven profiles below
    absd = np.abs(D)
    ph = along(path_half)
    edge = along(path_half + margins[0], path_half + margins[1])
    depth = along(depths[0], depths[1])
    dw = along(ditch_w[0], ditch_w[1])
    del along
    e = absd - edge  # distance beyond the road edge (< 0 on the road)
    e += 0.05 * _noise2d(rng, (ny, nx), 6.0)  # ragged edges
    sl, ol = p.edge_slope, p.outer_slope
    prof = np.where(
        e <= 0,
        0.0,
        np.where(
            e < sl,
            -depth * _smoothstep(e / sl),
            np.where(e < sl + dw, -depth, -depth * (1 - _smoothstep((e - sl - dw) / ol))),
        ),
    ).astype(np.float32)

    # area types
    straw_edge = ph + 0.035 * _noise2d(rng, (ny, nx), 1.5)
    area = np.full((ny, nx), GRASS, np.uint8)
    area[e < sl + dw + 0.55 * ol] = DITCH
    area[e < 0.06] = DIRT
    area[absd < straw_edge] = STRAW
    del straw_edge

    # -- heights --------------------------------------------------------------
    h = 0.08 * _noise2d(rng, (ny, nx), 12.0 / res)  # gentle undulation
    h += 0.015 * _noise2d(rng, (ny, nx), 3.0 / res)
    h += prof
    h += np.where(area == STRAW, 0.012, 0.0).astype(np.float32)  # the blanket's thickness
    h = cv2.GaussianBlur(h, (0, 0), 1.0)
    rough_of = np.zeros((256, 3), np.float32)  # a lookup by area code: one pass, not one per type
    for code, rough in _ROUGHNESS.items():
        rough_of[code] = rough
    if p.dirt_roughness is not None:
        rough_of[DIRT] = p.dirt_roughness
    amp = cv2.GaussianBlur(rough_of[area], (0, 0), 1.5)
    h += amp[..., 0] * _noise2d(rng, (ny, nx), 0.7)
    h += amp[..., 1] * _noise2d(rng, (ny, nx), 2.5)
    h += amp[..., 2] * _noise2d(rng, (ny, nx), 5.0)
    del amp

    # -- trees ----------------------------------------------------------------
    trees: list[Tree] = []

    def edge_at(k: int, side: int) -> float:
        return path_half[k] + margins[side][k]

    def add_tree(x, y, r):
        trees.append(
            Tree(
                float(x),
                float(y),
                float(r),
                float(rng.uniform(3.5, 6.0)),
                float(rng.uniform(1.2, 2.4)),
                float(rng.uniform(3.0, 4.5)),
            )
        )

    if p.trees:
        for side, sgn in ((0, 1.0), (1, -1.0)):
            # rows beyond the ditches
            si = -p.behind + rng.uniform(0, p.tree_spacing)
            while si < s[-1]:
                k = int(np.clip(round((si - s[0]) / ds), 0, n - 1))
                base = edge_at(k, side) + sl + ditch_w[side][k] + ol
                d = sgn * (base + rng.uniform(0.3, 4.5))
                th = heading[k]
                add_tree(cx[k] - d * math.sin(th), cy[k] + d * math.cos(th), rng.uniform(0.1, 0.25))
                si += rng.exponential(p.tree_spacing) + 1.0
            # trees right at the road edge (can be hit from the road)
            si = rng.uniform(8.0, p.edge_tree_spacing)
            while si < p.length + 5:
                k = int(np.clip(round((si - s[0]) / ds), 0, n - 1))
                r = rng.uniform(0.12, 0.22)
                d = sgn * (edge_at(k, side) + r + rng.uniform(-0.05, 0.3))
                th = heading[k]
                add_tree(cx[k] - d * math.sin(th), cy[k] + d * math.cos(th), r)
                si += rng.exponential(p.edge_tree_spacing) + 6.0
    for x, y, r in p.extra_trees:
        add_tree(x, y, r)

    # -- roots ----------------------------------------------------------------
    root_h = np.zeros((ny, nx), np.float32)
    si = rng.uniform(3.0, 3.0 + p.root_spacing)
    while si < p.length + 5:
        k = int(np.clip(round((si - s[0]) / ds), 0, n - 1))
        th = heading[k] + math.pi / 2 + rng.uniform(-0.5, 0.5)
        d0 = -(edge_at(k, 1) + rng.uniform(0.0, 0.8))
        d1 = edge_at(k, 0) + rng.uniform(0.0, 0.8)
        ts = np.linspace(d0, d1, 12)
        wob = 0.06 * np.cumsum(rng.standard_normal(12))
        base = np.array([cx[k], cy[k]])
        dirv = np.array([math.cos(th), math.sin(th)])
        nrm = np.array([-dirv[1], dirv[0]])
        pts = base + ts[:, None] * dirv + wob[:, None] * nrm
        _stamp_polyline(root_h, xmin, ymin, res, pts, rng.uniform(0.035, 0.06), rng.uniform(0.03, 0.045))
        si += rng.exponential(p.root_spacing) + 1.5
    for t in trees:  # radial roots around trunks
        for _ in range(rng.integers(2, 5)):
            a = rng.uniform(0, 2 * math.pi)
            L = rng.uniform(0.8, 2.0)
            ts = np.linspace(t.radius * 0.8, L, 6)
            pts = np.stack([t.x + ts * math.cos(a), t.y + ts * math.sin(a)], axis=1)
            pts += 0.05 * np.cumsum(rng.standard_normal((6, 2)), axis=0)
            _stamp_polyline(root_h, xmin, ymin, res, pts, rng.uniform(0.03, 0.055), 0.035)

    # -- rocks ----------------------------------------------------------------
    rock_h = np.zeros((ny, nx), np.float32)
    for _ in range(int(p.rock_density * (p.length + p.behind))):
        si = rng.uniform(-p.behind, p.length + 5)
        k = int(np.clip(round((si - s[0]) / ds), 0, n - 1))
        side = int(rng.integers(0, 2))
        u = rng.random()
        if u < 0.05:
            d = rng.uniform(0.0, path_half[k])
        elif u < 0.55:
            d = rng.uniform(path_half[k], edge_at(k, side))
        elif u < 0.8:
            d = edge_at(k, side) + rng.uniform(-0.1, sl)
        else:
            d = edge_at(k, side) + sl + ditch_w[side][k] + ol + rng.uniform(0, 5)
        d *= 1.0 if side == 0 else -1.0
        th = heading[k]
        a = rng.uniform(0.05, 0.14)
        _stamp_rock(
            rock_h,
            xmin,
            ymin,
            res,
            cx[k] - d * math.sin(th),
            cy[k] + d * math.cos(th),
            a,
            a * rng.uniform(0.6, 1.0),
            rng.uniform(0, math.pi),
            rng.uniform(0.025, 0.075),
        )

    h += root_h + rock_h
    types = area.copy()
    types[rock_h > 0.01] = ROCK
    types[root_h > 0.012] = ROOT
    for t in trees:
        j0, j1 = int((t.x - t.radius - 0.05 - xmin) / res), int((t.x + t.radius + 0.05 - xmin) / res) + 2
        i0, i1 = int((t.y - t.radius - 0.05 - ymin) / res), int((t.y + t.radius + 0.05 - ymin) / res) + 2
        j0, i0 = max(j0, 0), max(i0, 0)
        j1, i1 = min(j1, nx), min(i1, ny)
        if j0 >= j1 or i0 >= i1:
            continue
        XX, YY = np.meshgrid(gx[j0:j1], gy[i0:i1])
        inside = (XX - t.x) ** 2 + (YY - t.y) ** 2 <= (t.radius + 0.05) ** 2
        types[i0:i1, j0:j1][inside] = TREE

    # ground at the start is z = 0
    k = np.abs(gx) <= 0.5
    m = np.abs(gy) <= 0.3
    h -= float(h[np.ix_(m, k)].mean())

    obstacles = (
        _obstacles(seed, p, cx, cy, heading, s, path_half, trees, h, float(xmin), float(ymin), res)
        if p.obstacle_spacing > 0
        else ()
    )

    layers = {
        "area": area,
        "root_h": root_h,
        "rock_h": rock_h,
        "e": e.astype(np.float32),  # distance beyond the road edge
        "absd": absd.astype(np.float32),
    }
    return Course(
        seed=seed,
        params=p,
        s=s,
        centerline=centerline,
        heading=heading,
        x0=float(xmin),
        y0=float(ymin),
        res=res,
        heights=np.ascontiguousarray(h, dtype=np.float32),
        types=types,
        trees=tuple(trees),
        layers=layers,
        nearest=nearest,
        path_half=path_half.astype(np.float64),
        obstacles=obstacles,
    )


def _obstacles(
    seed: int,
    p: CourseParams,
    cx: np.ndarray,
    cy: np.ndarray,
    heading: np.ndarray,
    s: np.ndarray,
    path_half: np.ndarray,
    trees: list[Tree],
    h: np.ndarray,
    xmin: float,
    ymin: float,
    res: float,
) -> tuple[Obstacle, ...]:
    """Obstacles from their own random stream (a course without them is the same bit for bit)."""
    rng = np.random.default_rng(np.random.SeedSequence([seed, 0x0B57AC1E]))
    ny, nx = h.shape
    out: list[Obstacle] = []
    si = rng.uniform(5.0, 5.0 + p.obstacle_spacing)
    while si < p.length + 5:
        k = int(np.clip(np.searchsorted(s, si), 0, len(s) - 1))
        kind = ("box", "boulder", "log")[int(rng.integers(0, 3))]
        th = float(heading[k])
        if kind == "box":
            size = (float(rng.uniform(0.15, 0.3)), float(rng.uniform(0.15, 0.3)), float(rng.uniform(0.15, 0.3)))
            yaw = th + float(rng.uniform(-0.4, 0.4))
            half_w = size[1]
        elif kind == "boulder":
            size = (float(rng.uniform(0.2, 0.35)), 0.0, 0.0)
            yaw = 0.0
            half_w = size[0]
        else:
            size = (float(rng.uniform(0.1, 0.16)), float(rng.uniform(0.5, 1.0)), 0.0)
            yaw = th + float(rng.uniform(-0.35, 0.35))
            half_w = size[0] + abs(math.sin(yaw - th)) * size[1]
        # the inner edge reaches 0.1-0.35 m into the straw, or lies 0-0.3 m beside it
        inner = -rng.uniform(0.1, 0.35) if rng.random() < p.obstacle_on_straw else rng.uniform(0.0, 0.3)
        side = 1.0 if rng.random() < 0.5 else -1.0
        d = side * (path_half[k] + inner + half_w)
        x, y = cx[k] - d * math.sin(th), cy[k] + d * math.cos(th)
        rgb = _OBSTACLE_COLOURS[int(rng.integers(0, len(_OBSTACLE_COLOURS)))]
        si += p.obstacle_spacing * rng.uniform(0.6, 1.4)
        if any(math.hypot(t.x - x, t.y - y) < t.radius + half_w + 0.8 for t in trees):
            continue  # not jammed against a trunk (a trunk at the edge is the hazard there already)
        j = int(np.clip(round((x - xmin) / res), 0, nx - 1))
        i = int(np.clip(round((y - ymin) / res), 0, ny - 1))
        out.append(
            Obstacle(
                kind=kind,
                x=float(x),
                y=float(y),
                z=float(h[i, j]),
                yaw=float(yaw),
                size=size,
                rgb=tuple(float(c) for c in rgb),
            )
        )
    return tuple(out)


# ---------------------------------------------------------------------------
# appearance


_COLORS = {
    "straw": np.array([0.70, 0.60, 0.42], np.float32),
    "dirt": np.array([0.67, 0.565, 0.42], np.float32),
    "leaf_a": np.array([0.46, 0.29, 0.14], np.float32),
    "leaf_b": np.array([0.60, 0.40, 0.17], np.float32),
    "leaf_c": np.array([0.33, 0.24, 0.15], np.float32),
    "grass": np.array([0.30, 0.46, 0.17], np.float32),
    "dry_grass": np.array([0.55, 0.55, 0.30], np.float32),
    "root": np.array([0.33, 0.23, 0.14], np.float32),
    "rock": np.array([0.56, 0.55, 0.52], np.float32),
}


def _remap(field: np.ndarray, mx: np.ndarray, my: np.ndarray, nearest: bool = False) -> np.ndarray:
    return cv2.remap(field, mx, my, cv2.INTER_NEAREST if nearest else cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)


@dataclasses.dataclass(frozen=True, eq=False)
class TextureNoise:
    """The random fields :func:`ground_texture` paints with: a function of the
    course's seed, the look's ``texture_seed`` and the texture's size only, so
    they can be drawn while the course is generated (:func:`texture_noise`)."""

    seed: int
    texture_seed: int
    size: tuple[int, int]  # (width, height) in texels
    fields: tuple[np.ndarray, ...]  # n1, n2, n4, n8 (flat, float32), white (height, width)


def texture_noise(seed: int, appearance: Appearance | None = None, params: CourseParams | None = None) -> TextureNoise:
    """The ground texture's random fields for course ``seed`` (``params``) and
    ``appearance``, without the course (its size comes from the centreline)."""
    p = params or CourseParams()
    ny, nx = course_shape(seed, p)
    return _draw_texture_noise(int(seed), (appearance or Appearance()).texture_seed, _texture_size(nx, ny, p))


def _draw_texture_noise(seed: int, texture_seed: int, size: tuple[int, int]) -> TextureNoise:
    W, H = size
    rng = np.random.default_rng(np.random.SeedSequence([seed, texture_seed, 0x7E47]))
    shape = (H, W)
    n1 = rng.standard_normal(shape).astype(np.float32).ravel()
    n2 = _noise2d(rng, shape, 2.0).ravel()
    n4 = _noise2d(rng, shape, 5.0).ravel()
    n8 = _noise2d(rng, shape, 14.0).ravel()
    white = rng.standard_normal(shape).astype(np.float32)
    return TextureNoise(seed, texture_seed, (W, H), (n1, n2, n4, n8, white))


_given_noise = threading.local()  # ground_texture's noise, for _texture on this thread


def ground_texture(
    course: Course,
    appearance: Appearance | None = None,
    *,
    noise: TextureNoise | concurrent.futures.Future | None = None,
) -> np.ndarray:
    """The ground colour, (ny_t, nx_t, 3) uint8, row i / column j covering
    y0 + (i + 0.5) * texel, x0 + (j + 0.5) * texel (row 0 is the map's y min).
    ``noise``: its random fields drawn beforehand (:func:`texture_noise`, or a
    future of them; waited for after the layers are resampled), the same
    texture as without. Cached: the last few courses and looks."""
    _given_noise.value = noise
    try:
        return _texture(course, appearance or Appearance())
    finally:
        _given_noise.value = None


def texture_size(course: Course) -> tuple[int, int]:
    """(width, height) in texels of :func:`ground_texture` (known before it is painted)."""
    ny, nx = course.shape
    return _texture_size(nx, ny, course.params)


def _texture_size(nx: int, ny: int, p: CourseParams) -> tuple[int, int]:
    return int(round((nx - 1) * p.res / p.texel)), int(round((ny - 1) * p.res / p.texel))


@functools.lru_cache(maxsize=4)
def _texture(course: Course, ap: Appearance) -> np.ndarray:
    # Colours are painted channel by channel (col[c] is one plane of H * W
    # texels): 1-D gathers and scatters are several times cheaper than rows of
    # an (H * W, 3) array. Every texel goes through the same float32 (or, for
    # the dirt, float64) operations in the same order as before, so the
    # texture is the same bit for bit (tests/test_sim_course.py).
    p = course.params
    tex = p.texel
    W, H = texture_size(course)
    mx, my = _texel_maps(W, H, tex / course.res)
    L = course.layers
    area = _remap(L["area"], mx, my, nearest=True).ravel()
    root_h = _remap(L["root_h"], mx, my).ravel()
    rock_h = _remap(L["rock_h"], mx, my).ravel()
    e = _remap(L["e"], mx, my).ravel()
    hz = _remap(course.heights, mx, my)
    del mx, my

    shape = (H, W)
    noise = getattr(_given_noise, "value", None)
    if isinstance(noise, concurrent.futures.Future):
        noise = noise.result()
    if noise is None:
        noise = _draw_texture_noise(course.seed, ap.texture_seed, (W, H))
    elif (noise.seed, noise.texture_seed, noise.size) != (course.seed, ap.texture_seed, (W, H)):
        raise ValueError(
            f"texture noise of seed {noise.seed}, texture seed {noise.texture_seed}, size {noise.size} "
            f"for course {course.seed}, texture seed {ap.texture_seed}, size {(W, H)}"
        )
    n1, n2, n4, n8, white = noise.fields
    del noise
    col = np.empty((3, H * W), np.float32)

    def paint(idx, base, f):
        for c in range(3):
            col[c, idx] = base[c] * f

    # straw blanket: fibrous strands along a few directions
    idx = np.flatnonzero(area == STRAW)
    strands = np.zeros(shape, np.float32)
    for k in _STRAND_KERNELS:
        strands += cv2.filter2D(white, -1, k)
    del white
    strands = strands.ravel()[idx]
    strands /= strands.std() + 1e-9
    paint(idx, _COLORS["straw"], 1.0 + (0.10 * strands + 0.05 * n4[idx] + 0.04 * n8[idx]))
    del strands
    # dirt: like the straw, a little darker, speckled with pebbles (float64, as it always was)
    idx = np.flatnonzero(area == DIRT)
    n1i = n1[idx]
    paint(idx, _COLORS["dirt"], 1.0 + (0.06 * n2[idx] + 0.07 * n8[idx] + 0.04 * n1i - 0.25 * (n1i > 2.3)))
    # leaves: blotches of three browns
    idx = np.flatnonzero(area == DITCH)
    pick = n2[idx] + 0.5 * n8[idx]
    f = 1 + 0.12 * n1[idx] + 0.08 * n4[idx]
    hi, lo = pick > 0.45, pick < -0.45
    a_, b_, c_ = _COLORS["leaf_a"], _COLORS["leaf_b"], _COLORS["leaf_c"]
    for c in range(3):
        col[c, idx] = np.where(hi, b_[c], np.where(lo, c_[c], a_[c])) * f
    have_leaves = len(idx) > 0
    # the field: green and dry grass
    idx = np.flatnonzero(area == GRASS)
    field_green = 0.45 + 0.5 * ap.grass_amount
    mix = np.clip(0.5 + 0.8 * (n8[idx] + 2.0 * (field_green - 0.5)), 0, 1)
    rest = 1 - mix
    f = 1 + 0.15 * n1[idx] + 0.08 * n2[idx]
    g_, d_ = _COLORS["grass"], _COLORS["dry_grass"]
    for c in range(3):
        col[c, idx] = (mix * g_[c] + rest * d_[c]) * f
    del mix, rest, f

    # green speckle on the road edges and ditch slopes (appearance only)
    near = np.flatnonzero((e > -1.2) & (e < p.edge_slope + 0.3) & (area != GRASS))
    cover = ap.grass_amount * np.exp(-np.maximum(-e[near], 0.0) / 0.35) * np.where(area[near] == STRAW, 0.3, 1.0)
    z = (n2[near] + 0.7 * n8[near]) / 1.22  # ~ N(0, 1): a fraction `cover` is green
    sp = near[0.5 * (1.0 + np.tanh(0.7978845608 * (z + 0.044715 * z**3))) < cover]
    f = 1 + 0.2 * n1[sp]
    g65 = 0.65 * _COLORS["grass"]
    for c in range(3):
        col[c, sp] = 0.35 * col[c, sp] + g65[c] * f
    # a few leaves blown onto the road near the ditches
    bl = np.flatnonzero((n1 > 1.6) & (e > -0.25) & (area == DIRT))
    if have_leaves:
        paint(bl, _COLORS["leaf_a"], 1 + 0.12 * n1[bl])

    # roots and rocks
    for layer, depth, colour, f_of in (
        (root_h, 0.018, _COLORS["root"], lambda i: 1 + 0.08 * n2[i]),
        (rock_h, 0.012, _COLORS["rock"], lambda i: 1 + 0.06 * n4[i] + 0.04 * n1[i]),
    ):
        idx = np.flatnonzero(layer > 1e-3)
        a = np.clip(layer[idx] / depth, 0, 1)
        rest, f = 1 - a, f_of(idx)
        for c in range(3):
            col[c, idx] = col[c, idx] * rest + a * colour[c] * f

    # one light factor: hill shading of the physics height field for this
    # sun, tree shadows, brightness
    gy_, gx_ = np.gradient(hz, tex)
    sun = ap.sun_direction.astype(np.float32)
    lam = np.clip((sun[2] - gx_ * sun[0] - gy_ * sun[1]) / np.sqrt(1.0 + gx_ * gx_ + gy_ * gy_), 0, None)
    del gx_, gy_
    amb = 0.45
    light = np.clip((amb + (1 - amb) * lam) / (amb + (1 - amb) * sun[2]), 0.3, 1.6)

    shadow = np.zeros(shape, np.float32)
    el = math.radians(max(ap.sun_elevation_deg, 5.0))
    away = -sun[:2] / (np.linalg.norm(sun[:2]) + 1e-9)
    stretch = 1.0 / math.sin(el)
    for t in course.trees:
        off = t.crown_z / math.tan(el)
        cxp = (t.x + away[0] * off - course.x0) / tex
        cyp = (t.y + away[1] * off - course.y0) / tex
        ang = math.degrees(math.atan2(away[1], away[0]))
        axes = (int(t.crown_radius * stretch / tex), int(t.crown_radius / tex))
        if -200 < cxp < W + 200 and -200 < cyp < H + 200:
            cv2.ellipse(shadow, (int(cxp), int(cyp)), axes, ang, 0, 360, 0.75, -1)
            bx, by = (t.x - course.x0) / tex, (t.y - course.y0) / tex
            ex = bx + away[0] * (t.crown_z - t.crown_radius) / math.tan(el) / tex
            ey = by + away[1] * (t.crown_z - t.crown_radius) / math.tan(el) / tex
            cv2.line(shadow, (int(bx), int(by)), (int(ex), int(ey)), 1.0, max(1, int(2 * t.radius / tex)))
    shadow = cv2.GaussianBlur(shadow, (0, 0), 5.0)
    shadow *= np.clip(0.8 + 0.35 * n8.reshape(shape), 0, 1)  # dappled: gaps in the crowns
    light *= 1 - 0.5 * np.clip(shadow, 0, 1)
    light *= ap.brightness * 255.0
    col *= light.reshape(1, -1)
    np.clip(col, 0, 255, out=col)
    return cv2.merge([plane.reshape(H, W) for plane in col.astype(np.uint8)])


@functools.lru_cache(maxsize=4)
def _texel_maps(W: int, H: int, scale: float) -> tuple[np.ndarray, np.ndarray]:
    """Texel centres in grid-vertex coordinates (the same for every course of a size)."""
    mx1 = ((np.arange(W) + 0.5) * scale).astype(np.float32)
    my1 = ((np.arange(H) + 0.5) * scale).astype(np.float32)
    mx, my = np.meshgrid(mx1, my1)
    mx.flags.writeable = my.flags.writeable = False
    return mx, my


def _strand_kernels() -> tuple[np.ndarray, ...]:
    out = []
    for ang in (0.3, 1.3, 2.4):
        k = np.zeros((9, 9), np.float32)
        c, sn = math.cos(ang), math.sin(ang)
        for t in np.linspace(-4, 4, 17):
            k[int(round(4 + t * sn)), int(round(4 + t * c))] = 1.0
        out.append(k / k.sum())
    return tuple(out)


_STRAND_KERNELS = _strand_kernels()  # the straw's strands: short lines in three directions
