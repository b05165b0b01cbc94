"""The course generator: determinism, layout, terrain queries, appearance."""

from __future__ import annotations

import math

import numpy as np
import pytest

from cropnav.robot_agent.sim.course import (
    DIRT,
    DITCH,
    STRAW,
    TERRAIN_TYPES,
    Appearance,
    CourseParams,
    _generate,
    generate_course,
    ground_texture,
    texture_size,
)

SMALL = CourseParams(length=20.0)


@pytest.fixture(scope="module")
def course():
    return generate_course(0)


def test_same_seed_same_course_bit_for_bit():
    a = _generate.__wrapped__(7, SMALL)  # bypass the cache: really generate twice
    b = _generate.__wrapped__(7, SMALL)
    assert np.array_equal(a.heights, b.heights)
    assert np.array_equal(a.types, b.types)
    assert a.trees == b.trees
    c = _generate.__wrapped__(8, SMALL)
    assert a.heights.shape != c.heights.shape or not np.array_equal(a.heights, c.heights)


def test_course_is_long_enough_and_goals_lie_on_the_straw(course):
    assert course.s[-1] >= 60.0
    start = course.point_along(0.0)
    assert np.allclose(start, 0.0, atol=1e-9)
    assert abs(course.heading_along(0.0)) < 1e-9
    prev = start
    for g in (15.0, 25.0, 45.0):
        p = course.point_along(g)
        assert course.inside(*p, margin=5.0)
        assert course.terrain_at(*p) in ("straw", "root", "rock")
        s, d = course.frenet(*p)
        assert abs(float(s) - g) < 0.05 and abs(float(d)) < 0.05
        assert np.linalg.norm(p - prev) > 5.0
        prev = p
    # the ground at the start is z = 0
    assert abs(float(course.height_at(0.0, 0.0))) < 0.01


def test_cross_section_straw_dirt_ditch_grass(course):
    """Walking left from the centreline: straw ~0.75 m, dirt, then a ditch
    0.15-0.25 m below the road, then the field."""
    for s0 in (12.0, 30.0, 50.0):
        p = course.point_along(s0)
        th = course.heading_along(s0)
        n = np.array([-math.sin(th), math.cos(th)])
        for side in (1.0, -1.0):
            ds = np.arange(0.0, 7.0, 0.05)
            pts = p + side * ds[:, None] * n
            codes = course.terrain_code_at(pts[:, 0], pts[:, 1])
            h = course.height_at(pts[:, 0], pts[:, 1])
            area = course.layers["area"][course._cell(pts[:, 0], pts[:, 1])]
            # the straw blanket is about 1.5 m wide
            first_not_straw = ds[np.argmax(area != STRAW)]
            assert 0.6 < first_not_straw < 0.9
            assert DIRT in area[(ds > 0.8) & (ds < 1.2)]
            ditch = area == DITCH
            assert ditch.any()
            road = float(np.median(h[ds < 1.0]))
            e = course.layers["e"][course._cell(pts[:, 0], pts[:, 1])]
            p_ = course.params
            flat = ditch & (e > p_.edge_slope) & (e < p_.edge_slope + 0.8 * p_.ditch_width)
            bottom = float(np.median(h[flat]))  # the leaves are lumpy: not the min
            assert 0.12 < road - bottom < 0.30, (s0, side, road - bottom)
            assert TERRAIN_TYPES[int(codes[-1])] in ("grass", "rock", "root", "tree")


def test_terrain_queries(course):
    t = course.trees[0]
    assert course.terrain_at(t.x, t.y) == "tree"
    roots = course.find(TERRAIN_TYPES.index("root"), d_range=(-0.7, 0.7))
    assert len(roots) > 0, "roots cross the straw path"
    x, y = roots[0]
    assert course.terrain_at(x, y) == "root"
    assert set(np.unique(course.types)) <= set(range(len(TERRAIN_TYPES)))
    # every type is present
    assert {TERRAIN_TYPES[k] for k in np.unique(course.types)} == set(TERRAIN_TYPES)


def test_roughness_differs_per_terrain(course):
    """Straw is smoother than dirt, the leaves in the ditch are the roughest."""
    hp = course.heights.astype(np.float64)
    lap = np.abs(4 * hp[1:-1, 1:-1] - hp[:-2, 1:-1] - hp[2:, 1:-1] - hp[1:-1, :-2] - hp[1:-1, 2:])
    t = course.types[1:-1, 1:-1]
    rough = {k: float(np.median(lap[t == k])) for k in (STRAW, DIRT, DITCH)}
    assert rough[STRAW] < rough[DIRT] < rough[DITCH]


def test_appearance_changes_the_look_not_the_physics():
    c = generate_course(3, SMALL)
    h0 = c.heights.copy()
    a = ground_texture(c, Appearance())
    b = ground_texture(c, Appearance.two_months_later())
    assert a.shape == b.shape and a.dtype == np.uint8
    assert a.shape[0] == round((c.heights.shape[0] - 1) * c.res / c.params.texel)
    assert np.abs(a.astype(int) - b.astype(int)).mean() > 5
    assert np.array_equal(c.heights, h0)
    # more green in the variant (grass amount)
    green = lambda img: float((img[..., 1].astype(int) - img[..., 0]).mean())  # noqa: E731
    assert green(b) > green(a)
    # straw and dirt look alike; the leaves differ more
    area = c.layers["area"]
    tex = c.params.texel
    mean = {}
    for code in (STRAW, DIRT, DITCH):
        i, j = np.nonzero(area == code)
        ti = np.clip((i * c.res / tex).astype(int), 0, a.shape[0] - 1)
        tj = np.clip((j * c.res / tex).astype(int), 0, a.shape[1] - 1)
        mean[code] = a[ti, tj].reshape(-1, 3).astype(float).mean(0)
    assert np.linalg.norm(mean[STRAW] - mean[DIRT]) < 0.4 * np.linalg.norm(mean[STRAW] - mean[DITCH])


# Digests of worlds made by the implementation before the vectorised texture
# and profile interpolation (issue 15 item 4): the faster code must paint and
# shape the same worlds bit for bit. numpy's and OpenCV's float kernels may
# round differently in other versions, so the check needs the versions the
# digests were taken with.
_DIGEST_VERSIONS = ("2.4.6", "5.1.0")
_DIGESTS = {
    ("train", 0): ("005269fc04182831", "5d329067c308111d", "4fde770d0457e373"),
    ("test", 1): ("b9e2860256722108", "ceddf6b48804e02e", "86a00d15c02799ec"),
}


@pytest.mark.parametrize("family, seed", list(_DIGESTS))
def test_worlds_are_the_same_bit_for_bit_as_before_the_speed_up(family, seed):
    import hashlib

    import cv2

    from cropnav.robot_agent.sim.course import FAMILIES, _texture

    if (np.__version__, cv2.__version__) != _DIGEST_VERSIONS:
        pytest.skip(f"digests taken with numpy {_DIGEST_VERSIONS[0]}, OpenCV {_DIGEST_VERSIONS[1]}")

    def digest(a):
        return hashlib.sha256(np.ascontiguousarray(a).tobytes()).hexdigest()[:16]

    c = _generate.__wrapped__(seed, FAMILIES[family])
    ap = Appearance() if family == "train" else Appearance.two_months_later()
    tex = _texture.__wrapped__(c, ap)
    assert tex.shape == (*reversed(texture_size(c)), 3) and tex.dtype == np.uint8
    assert (digest(c.heights), digest(c.types), digest(tex)) == _DIGESTS[(family, seed)]


def test_texture_from_noise_drawn_beforehand_is_the_same():
    """The texture's random fields drawn ahead (course.texture_noise, as the
    driver does on a second thread while the course is generated), given as
    they are or as a future, paint the same texture bit for bit; noise of
    another world or look is refused."""
    import concurrent.futures

    from cropnav.robot_agent.sim.course import _texture, course_shape, texture_noise

    c = generate_course(5, SMALL)
    assert course_shape(5, SMALL) == c.shape
    ap = Appearance.two_months_later()
    want = _texture.__wrapped__(c, ap)
    _texture.cache_clear()
    assert np.array_equal(ground_texture(c, ap, noise=texture_noise(5, ap, SMALL)), want)
    _texture.cache_clear()
    with concurrent.futures.ThreadPoolExecutor(1) as pool:
        fut = pool.submit(texture_noise, 5, ap, SMALL)
        assert np.array_equal(ground_texture(c, ap, noise=fut), want)
    _texture.cache_clear()
    with pytest.raises(ValueError, match="texture noise"):
        ground_texture(c, ap, noise=texture_noise(6, ap, SMALL))
    with pytest.raises(ValueError, match="texture noise"):
        ground_texture(c, ap, noise=texture_noise(5, Appearance(), SMALL))
    assert np.array_equal(ground_texture(c, ap), want)  # nothing left behind
