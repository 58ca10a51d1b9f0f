import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tactile_bb import geometry as g
from tactile_bb.models import reference as ref


def test_wrap_angle_square_period():
    assert float(g.wrap_angle(math.pi / 2 + 0.1, math.pi / 2)) == pytest.approx(0.1)
    assert float(g.wrap_angle(-math.pi / 4 - 0.01, math.pi / 2)) == pytest.approx(math.pi / 4 - 0.01)
    assert float(g.wrap_angle(3 * math.pi)) == pytest.approx(-math.pi)


def test_rect_corners_axis_aligned():
    c = np.asarray(g.rect_corners(jnp.array([1.0, 2.0, 0.0]), 4.0, 2.0))
    np.testing.assert_allclose(c, [[3, 3], [-1, 3], [-1, 1], [3, 1]])


def test_rect_corners_rotated_quarter_turn():
    c = np.asarray(g.rect_corners(jnp.array([0.0, 0.0, math.pi / 2]), 4.0, 2.0))
    np.testing.assert_allclose(c[0], [-1, 2], atol=1e-12)


def test_rect_corners_of_a_numpy_pose_are_numpy_and_compile_nothing():
    """The arena's geometry runs on the host: the same corners as JAX's, in float64,
    without a compiled program."""
    import jax.monitoring

    from tactile_bb.mapping.stages import COMPILE_EVENTS

    rng = np.random.default_rng(0)
    poses = np.column_stack([rng.uniform(-20, 20, (50, 2)), rng.uniform(-math.pi, math.pi, 50)])
    compiled = []

    def listen(event, duration, **_):
        if event in COMPILE_EVENTS:
            compiled.append(event)

    jax.monitoring.register_event_duration_secs_listener(listen)
    try:
        host = [g.rect_corners(pose, 6.0, 4.0) for pose in poses]
    finally:
        jax.monitoring.unregister_event_duration_listener(listen)
    assert not compiled
    assert all(isinstance(c, np.ndarray) and c.dtype == np.float64 and c.shape == (4, 2) for c in host)
    traced = np.asarray(jax.vmap(lambda p: g.rect_corners(p, 6.0, 4.0))(jnp.asarray(poses)))
    np.testing.assert_allclose(np.stack(host), traced, rtol=0, atol=1e-12)


@pytest.mark.parametrize(
    "point, dist, side",
    [((1.0, 0.0), 0.75, 0), ((0.0, 2.0), 1.75, 1), ((-0.1, 0.0), 0.15, 2), ((0.0, -0.25), 0.0, 3), ((1.25, 1.25), math.sqrt(2), 0)],
)
def test_square_perimeter_distance_cases(point, dist, side):
    d, m = g.square_perimeter_distance(jnp.array(point), jnp.array([0.0, 0.0, 0.0]), 0.5)
    assert float(d) == pytest.approx(dist)
    if point != (1.25, 1.25):  # a corner region has two nearest sides
        assert int(m) == side


@pytest.mark.parametrize("dtype", [jnp.float32, jnp.float64])
def test_perimeter_distance_gradient_finite_inside_and_outside(dtype):
    # A point inside the square once gave NaN gradients in float32 (sqrt'(0) in the
    # unselected branch), which silently stopped every polish of such a board.
    def dist(pose, point):
        return g.square_perimeter_distance(point, pose, 0.5)[0]

    pose = jnp.zeros(3, dtype)
    inside = jax.grad(dist)(pose, jnp.array([0.1, 0.0], dtype))
    np.testing.assert_allclose(np.asarray(inside), [1.0, 0.0, 0.0], atol=1e-6)
    outside = jax.grad(dist)(pose, jnp.array([1.0, 0.0], dtype))
    np.testing.assert_allclose(np.asarray(outside), [-1.0, 0.0, 0.0], atol=1e-6)


def test_perimeter_distance_matches_reference_random():
    rng = np.random.default_rng(0)
    f = jax.jit(g.square_perimeter_distance)
    for _ in range(200):
        p, pose, side = rng.normal(0, 1, 2), np.array([*rng.normal(0, 1, 2), rng.uniform(-4, 4)]), rng.uniform(0.1, 1)
        d, m = f(jnp.array(p), jnp.array(pose), side)
        rd, rm = ref.perimeter_distance(*p, *pose, side)
        assert float(d) == pytest.approx(rd, abs=1e-12)
        assert int(m) == rm


def test_overlap_matches_reference_random():
    rng = np.random.default_rng(1)
    f = jax.jit(g.rects_overlap)
    hits = 0
    for _ in range(300):
        pa, pb = np.array([*rng.normal(0, 1.5, 2), rng.uniform(-4, 4)]), np.array([*rng.normal(0, 1.5, 2), rng.uniform(-4, 4)])
        sa, sb = rng.uniform(0.2, 2, 2), rng.uniform(0.2, 2, 2)
        got = bool(f(jnp.array(pa), jnp.array(sa), jnp.array(pb), jnp.array(sb)))
        assert got == ref.overlap(pa, sa, pb, sb)
        hits += got
    assert 30 < hits < 270  # both outcomes exercised


def test_overlap_rotated_square_inside_gap():
    # A diamond whose tip reaches into the gap between two aligned squares only when rotated.
    a = jnp.array([0.0, 0.0, 0.0])
    b_aligned = jnp.array([1.1, 0.0, 0.0])
    b_diamond = jnp.array([1.1, 0.0, math.pi / 4])
    assert not bool(g.rects_overlap(a, jnp.array([1.0, 1.0]), b_aligned, jnp.array([1.0, 1.0])))
    assert bool(g.rects_overlap(a, jnp.array([1.0, 1.0]), b_diamond, jnp.array([1.0, 1.0])))
