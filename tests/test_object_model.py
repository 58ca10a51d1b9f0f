import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

import tactile_bb as tbb
from tactile_bb.models import LegRow, TableRow, leg_row, log_joint, set_leg, table_row
from tactile_bb.models.reference import reference_log_joint
from tactile_bb.models.synthetic import random_scene

P = tbb.ModelParams.paper()
lj = jax.jit(log_joint)


def scenes(n, seed=0, **kw):
    rng = np.random.default_rng(seed)
    return [random_scene(rng, **kw) for _ in range(n)]


def test_log_joint_matches_reference_on_200_boards():
    cases = scenes(200, seed=0, max_tables=6, max_legs=24, extent=8.0)
    boards = jax.tree.map(lambda *x: np.stack(x), *[b for b, _ in cases])
    shapelets = jax.tree.map(lambda *x: np.stack(x), *[s for _, s in cases])
    got = np.asarray(tbb.evaluate_log_joint(P, boards, shapelets))
    want = np.array([reference_log_joint(P, b, s) for b, s in cases])
    assert got.dtype == np.float64
    np.testing.assert_allclose(got, want, rtol=1e-9, atol=0)
    # The random scenes exercise every factor group.
    terms = jax.jit(jax.vmap(tbb.log_joint_terms, in_axes=(None, 0, 0)))(P, boards, shapelets)
    assert np.any(np.asarray(terms.overlaps) < 0)
    assert np.ptp(np.asarray(terms.shapelets)) > 1


def test_inactive_slots_contribute_nothing():
    board, shapelets = scenes(1, seed=3, max_tables=8, max_legs=32)[0]
    base = float(lj(P, board, shapelets))
    rng = np.random.default_rng(9)
    junk = eqx.tree_at(
        lambda b: (b.table_pose, b.leg_pose, b.leg_parent, b.leg_corner),
        board,
        (jnp.where(board.table_active[:, None], board.table_pose, rng.normal(0, 3, board.table_pose.shape)),
         jnp.where(board.leg_active[:, None], board.leg_pose, rng.normal(0, 3, board.leg_pose.shape)),
         jnp.where(board.leg_active, board.leg_parent, 0),
         jnp.where(board.leg_active, board.leg_corner, 2)),
    )
    junk_shapelets = eqx.tree_at(lambda s: s.xy, shapelets, jnp.where(shapelets.mask[:, None], shapelets.xy, 1e3))
    assert float(lj(P, junk, junk_shapelets)) == base
    assert float(lj(P, Board_empty := tbb.Board.empty(4, 8), tbb.Shapelets.from_list([]))) == 0.0
    assert Board_empty.num_legs == 0


def test_permuting_slots_changes_nothing():
    rng = np.random.default_rng(4)
    for board, shapelets in scenes(20, seed=5, max_tables=6, max_legs=24):
        perm_t = rng.permutation(board.max_tables)
        perm_l = rng.permutation(board.max_legs)
        inverse_t = np.argsort(perm_t)
        parent = np.asarray(board.leg_parent)
        new_parent = np.where(parent >= 0, inverse_t[np.maximum(parent, 0)], -1)
        permuted = eqx.tree_at(
            lambda b: (b.table_pose, b.table_size, b.table_texture, b.table_active, b.leg_parent),
            board,
            (board.table_pose[perm_t], board.table_size[perm_t], board.table_texture[perm_t],
             board.table_active[perm_t], jnp.asarray(new_parent, jnp.int32)),
        )
        permuted = eqx.tree_at(
            lambda b: (b.leg_pose, b.leg_width, b.leg_texture, b.leg_parent, b.leg_corner, b.leg_active),
            permuted,
            tuple(x[perm_l] for x in (permuted.leg_pose, permuted.leg_width, permuted.leg_texture,
                                      permuted.leg_parent, permuted.leg_corner, permuted.leg_active)),
        )
        sperm = rng.permutation(shapelets.capacity)
        pshapelets = jax.tree.map(lambda x: x[sperm], shapelets)
        assert float(lj(P, permuted, pshapelets)) == pytest.approx(float(lj(P, board, shapelets)), rel=1e-12, abs=1e-12)


def test_rigid_motion_of_the_whole_scene_changes_nothing():
    for board, shapelets in scenes(20, seed=6, max_tables=6, max_legs=24):
        phi, shift = 0.7, jnp.array([3.0, -2.0])
        R = tbb.geometry.rotation(phi)

        def move(pose):
            return jnp.concatenate([pose[..., :2] @ R.T + shift, pose[..., 2:] + phi], -1)

        moved = eqx.tree_at(lambda b: (b.table_pose, b.leg_pose), board, (move(board.table_pose), move(board.leg_pose)))
        ms = eqx.tree_at(lambda s: (s.xy, s.theta), shapelets, (shapelets.xy @ R.T + shift, shapelets.theta + phi))
        assert float(lj(P, moved, ms)) == pytest.approx(float(lj(P, board, shapelets)), rel=1e-9, abs=1e-9)


def test_leg_at_corner_scores_higher_than_off_it():
    shapelets = tbb.Shapelets.from_list([])
    on = tbb.Board.from_lists([(0, 0, 0)], [(3, 2, 0, 0, 0)], max_tables=2, max_legs=4)
    off = tbb.Board.from_lists([(0, 0, 0)], [(3.5, 2.3, 0, 0, 0)], max_tables=2, max_legs=4)
    assert float(lj(P, on, shapelets)) > float(lj(P, off, shapelets)) + 1.0


def test_shapelet_on_side_scores_higher_than_a_leg_width_away():
    board = tbb.Board.from_lists([], [(0, 0, 0)], max_tables=2, max_legs=4)
    on_side = tbb.Shapelets.from_list([(0.25, 0.0, 0.0)])
    away = tbb.Shapelets.from_list([(0.75, 0.0, 0.0)])
    wrong_angle = tbb.Shapelets.from_list([(0.25, 0.0, math.pi / 4)])
    assert float(lj(P, board, on_side)) > float(lj(P, board, away)) + 1.0
    assert float(lj(P, board, on_side)) > float(lj(P, board, wrong_angle)) + 1.0


def test_gradients_are_finite():
    board, shapelets = scenes(1, seed=7, max_tables=6, max_legs=24)[0]

    def f(table_pose, leg_pose, xy):
        b = eqx.tree_at(lambda b: (b.table_pose, b.leg_pose), board, (table_pose, leg_pose))
        return log_joint(P, b, eqx.tree_at(lambda s: s.xy, shapelets, xy))

    grads = jax.jit(jax.grad(f, argnums=(0, 1, 2)))(board.table_pose, board.leg_pose, shapelets.xy)
    for g in grads:
        assert np.all(np.isfinite(np.asarray(g)))
    assert np.any(np.asarray(grads[1]) != 0)


# ----------------------------------------------------------------- local deltas
def _random_leg_change(rng, board):
    j = int(rng.integers(board.max_legs))
    old = leg_row(board, j)
    kind = rng.choice(["birth_or_death", "move", "reparent"])
    active = jnp.asarray(not bool(old.active)) if kind == "birth_or_death" else old.active
    pose = old.pose + jnp.asarray(rng.normal(0, 0.3, 3)) if kind != "reparent" else old.pose
    parent, corner = old.parent, old.corner
    if kind == "reparent" or (kind == "birth_or_death" and rng.uniform() < 0.5):
        parent = jnp.asarray(int(rng.integers(-1, board.max_tables)), jnp.int32)
        corner = jnp.asarray(int(rng.integers(4)), jnp.int32)
    return j, LegRow(pose, old.width, old.texture, parent, corner, active)


def test_delta_leg_equals_difference_of_full_log_joints():
    rng = np.random.default_rng(11)
    dl = jax.jit(tbb.delta_leg)
    # Compiled: op by op, each scene's sums and edit ran hundreds of small programs.
    cause_sums, edit = jax.jit(tbb.shapelet_cause_sums), jax.jit(set_leg)
    for board, shapelets in scenes(150, seed=12, max_tables=6, max_legs=24, extent=6.0):
        j, new = _random_leg_change(rng, board)
        sums = cause_sums(P, board, shapelets)
        delta, new_sums = dl(P, board, shapelets, sums, j, new)
        after = edit(board, j, new)
        want = float(lj(P, after, shapelets)) - float(lj(P, board, shapelets))
        assert float(delta) == pytest.approx(want, rel=1e-9, abs=1e-9)
        np.testing.assert_allclose(new_sums, cause_sums(P, after, shapelets), rtol=1e-9)


def test_delta_table_birth_death_move_equals_full_difference():
    rng = np.random.default_rng(13)
    dt = jax.jit(tbb.delta_table)
    for board, shapelets in scenes(100, seed=14, max_tables=6, max_legs=24, extent=6.0):
        k = int(rng.integers(board.max_tables))
        old = table_row(board, k)
        parent = np.asarray(board.leg_parent).copy()
        corner = np.asarray(board.leg_corner).copy()
        mode = rng.choice(["move", "toggle"])
        if mode == "toggle" and bool(old.active):  # death: orphan the children
            corner[parent == k] = -1
            parent[parent == k] = -1
            new = TableRow(old.pose, old.size, old.texture, jnp.asarray(False))
        elif mode == "toggle":  # birth: adopt some orphans
            adopt = (parent == -1) & (rng.uniform(size=parent.shape) < 0.5)
            parent[adopt] = k
            corner[adopt] = rng.integers(0, 4, adopt.sum())
            new = TableRow(old.pose + jnp.asarray(rng.normal(0, 1, 3)), old.size, old.texture, jnp.asarray(True))
        else:
            new = TableRow(old.pose + jnp.asarray(rng.normal(0, 0.2, 3)), old.size, old.texture, old.active)
        delta = dt(P, board, k, new, jnp.asarray(parent, jnp.int32), jnp.asarray(corner, jnp.int32))
        after = tbb.models.set_table(board, k, new)
        after = eqx.tree_at(lambda b: (b.leg_parent, b.leg_corner), after, (jnp.asarray(parent, jnp.int32), jnp.asarray(corner, jnp.int32)))
        want = float(lj(P, after, shapelets)) - float(lj(P, board, shapelets))
        assert float(delta) == pytest.approx(want, rel=1e-9, abs=1e-9)


# ----------------------------------------------------------------- bad input
def test_bad_shapelets_raise_value_errors():
    with pytest.raises(ValueError, match="finite"):
        tbb.Shapelets.from_list([(float("nan"), 0, 0)])
    with pytest.raises(ValueError, match="finite"):
        tbb.Shapelets.from_list([(0, float("inf"), 0)])
    with pytest.raises(ValueError, match="queue holds 7"):
        tbb.Shapelets.from_list([(0, 0, 0)] * 8)
    with pytest.raises(ValueError, match="xy must have shape"):
        tbb.Shapelets.from_arrays(np.zeros((3, 3)), np.zeros(3))


def test_bad_boards_raise_value_errors():
    with pytest.raises(ValueError, match="leg_parent"):
        tbb.Board.from_lists([(0, 0, 0)], [(0, 0, 0, 5, 0)], max_tables=2, max_legs=2)
    with pytest.raises(ValueError, match="leg_corner"):
        tbb.Board.from_lists([(0, 0, 0)], [(0, 0, 0, 0, 4)], max_tables=2, max_legs=2)
    with pytest.raises(ValueError, match="tables"):
        tbb.Board.from_lists([(0, 0, 0)] * 3, [], max_tables=2)
    with pytest.raises(ValueError, match=r"tables\[0\]"):
        tbb.Board.from_lists([(0, 0)], [], max_tables=2)
    board = tbb.Board.empty(2, 4)
    wrong = eqx.tree_at(lambda b: b.leg_pose, board, jnp.zeros((4, 2)))
    with pytest.raises(ValueError, match="leg_pose"):
        tbb.evaluate_log_joint(P, wrong, tbb.Shapelets.from_list([]))


def test_bad_params_raise_value_errors():
    with pytest.raises(ValueError, match="sigma_r"):
        tbb.ModelParams.paper(sigma_r=-0.1)
    with pytest.raises(ValueError, match="eps_o"):
        tbb.ModelParams.paper(eps_o=1.5)
    with pytest.raises(ValueError, match="eps_a"):
        tbb.ModelParams.paper(eps_a=0.0)
    assert float(tbb.ModelParams.paper().replace(sigma_r=0.5).sigma_r) == 0.5


def _with_spreads(shapelets, rng, scale=(0.05, 0.6), angle=(0.03, 0.5)):
    sigma = np.stack([rng.uniform(*scale, shapelets.theta.shape), rng.uniform(*angle, shapelets.theta.shape)], -1)
    return eqx.tree_at(lambda s: s.sigma, shapelets, jnp.asarray(sigma), is_leaf=lambda x: x is None)


def test_per_report_spreads_match_the_reference_and_the_models_own():
    """Reports that carry their own (sigma_r, sigma_theta): the log-joint agrees with
    the loop reference; reports that carry the model's spreads score as reports
    without any."""
    rng = np.random.default_rng(11)
    cases = [(b, _with_spreads(s, rng)) for b, s in scenes(30, seed=7, max_tables=6, max_legs=24, extent=8.0)]
    boards = jax.tree.map(lambda *x: np.stack(x), *[b for b, _ in cases])
    shapelets = jax.tree.map(lambda *x: np.stack(x), *[s for _, s in cases])
    got = np.asarray(tbb.evaluate_log_joint(P, boards, shapelets))
    np.testing.assert_allclose(got, [reference_log_joint(P, b, s) for b, s in cases], rtol=1e-9, atol=0)
    plain = eqx.tree_at(lambda s: s.sigma, shapelets, None)
    own = eqx.tree_at(lambda s: s.sigma, shapelets, jnp.broadcast_to(jnp.array([P.sigma_r, P.sigma_theta]),
                                                                        shapelets.sigma.shape))
    np.testing.assert_allclose(tbb.evaluate_log_joint(P, boards, own), tbb.evaluate_log_joint(P, boards, plain),
                               rtol=1e-12)
    assert np.ptp(got - np.asarray(tbb.evaluate_log_joint(P, boards, plain))) > 1  # the spreads matter


def test_a_vaguer_report_pulls_a_legs_heading_less():
    """One leg, two reports on its east face whose normals disagree by +-a: with equal
    spreads the best heading lies between them; when the second is three times
    vaguer in angle, the best heading lies at the first's weighted share, 0.8 a for
    the angle terms alone (the face's small shift with the heading moves it little)."""
    a = 0.12
    board = tbb.Board.empty(1, 2)
    board = set_leg(board, 0, LegRow(jnp.array([0.0, 0.0, 0.0]), jnp.asarray(P.leg_width), jnp.asarray(0.0),
                                     jnp.asarray(-1), jnp.asarray(-1), jnp.asarray(True)))
    half = float(P.leg_width) / 2
    shapelets = tbb.Shapelets.from_arrays([[half, 0.05], [half, -0.05]], [a, -a])
    headings = jnp.linspace(-0.3, 0.3, 1201)
    at = jax.jit(jax.vmap(lambda h, s: log_joint(P, eqx.tree_at(lambda b: b.leg_pose, board,
                                                                   board.leg_pose.at[0, 2].set(h)), s),
                          in_axes=(0, None)))

    def best(spread_theta):
        sigma = np.array([[float(P.sigma_r), float(P.sigma_theta)], [float(P.sigma_r), spread_theta]])
        s = tbb.Shapelets.from_arrays(shapelets.xy, shapelets.theta, sigma=sigma)
        return float(headings[jnp.argmax(at(headings, s))])

    assert abs(best(float(P.sigma_theta))) < 0.01
    assert best(3 * float(P.sigma_theta)) == pytest.approx(0.8 * a, abs=0.01)


def test_bad_report_spreads_are_named():
    with pytest.raises(ValueError, match=r"shapelets\[1\].sigma"):
        tbb.Shapelets.from_arrays([[0, 0], [1, 1]], [0, 0], sigma=[[0.1, 0.1], [0.0, 0.1]])
    with pytest.raises(ValueError, match="sigma must have shape"):
        tbb.Shapelets.from_arrays([[0, 0]], [0], sigma=[0.1, 0.1])
