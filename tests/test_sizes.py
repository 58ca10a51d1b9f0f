"""Tables of unknown size and legs of unknown width: the class prior, the size moves,
the class-aware births, chairs and posts, and their exactness on the tiny arena board
(``arena_problem``) with two classes whose legs differ.

Exactness tolerance: every (structure, class, leg width) at beta = 1, and every
structure at the hot rung, must lie within ``Z`` combined standard errors (the
chains' Monte Carlo error from ArviZ's ESS over chains, and the importance
sampler's); ``Z`` is the Bonferroni bound for a family-wise false-failure rate of
1e-3 over all the comparisons, at the fixed seeds below.
"""

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy import stats

from tactile_bb.geometry import rect_corners
from tactile_bb.inference import fused as F
from tactile_bb.inference import geometric_ladder
from tactile_bb.inference.diagnostics import ess
from tactile_bb.inference.sizes import resized_pose
from tactile_bb.models.arena import ArenaBoard, ArenaModel, arena_data, rasterise_free_space
from tactile_bb.models.classes import TableClasses, two_table_sizes
from tactile_bb.params import ModelParams

from arena_problem import STRUCTURE_NAMES, STRUCTURES, ArenaExact, make_problem, normalised, structure_code

PARAMS = ModelParams.paper()
BETAS = (1.0, 0.4)
# Two rival sizes for the tiny board: the paper's table and a smaller one with thinner
# legs, which the nearby wall piece crosses less often.
CLASSES = TableClasses.of([[6.0, 4.0, 0.5], [4.5, 3.0, 0.35]], prior=[0.6, 0.4], names=("large", "small"))


def test_classes_check_their_arguments():
    with pytest.raises(ValueError, match="sizes"):
        TableClasses.of([[6.0, 4.0]])
    with pytest.raises(ValueError, match="finite and positive"):
        TableClasses.of([[6.0, 4.0, 0.5], [4.0, -4.0, 0.3]])
    # A square (a chair) is held twice on the board's half-turn of headings: its prior
    # density per copy is halved, so the two copies carry its prior mass.
    chairs = TableClasses.of([[6.0, 4.0, 0.5], [4.0, 4.0, 0.3]])
    np.testing.assert_allclose(np.exp(np.asarray(chairs.log_density)), [0.5, 0.25])
    np.testing.assert_allclose(np.asarray(chairs.leg_widths), [0.3, 0.5])
    with pytest.raises(ValueError, match="prior"):
        TableClasses.of([[6.0, 4.0, 0.5], [8.0, 5.0, 0.5]], prior=[1.0, -1.0])
    with pytest.raises(ValueError, match="distinct"):
        TableClasses.of([[6.0, 4.0, 0.5], [6.0, 4.0, 0.5]])
    classes = two_table_sizes()
    np.testing.assert_allclose(np.exp(np.asarray(classes.log_prior)), [0.5, 0.5])
    assert np.asarray(classes.class_of(jnp.asarray([[8.0, 5.0, 0.5], [6.0, 4.0, 0.5]]))).tolist() == [1, 0]


def test_a_resize_keeps_its_anchor_corner_and_undoes_itself():
    pose = jnp.asarray([3.0, -2.0, 0.7])
    small, large = jnp.asarray([6.0, 4.0, 0.5]), jnp.asarray([8.0, 5.0, 0.5])
    for anchor in range(4):
        new = resized_pose(pose, small, large, anchor)
        np.testing.assert_allclose(rect_corners(new, 8.0, 5.0)[anchor], rect_corners(pose, 6.0, 4.0)[anchor], atol=1e-5)
        np.testing.assert_allclose(resized_pose(new, large, small, anchor), pose, atol=1e-5)
        assert float(new[2]) == float(pose[2])


def _class_problem(walls: bool):
    base = make_problem()
    return F.FusedProblem(ArenaModel(base.params, table_classes=CLASSES, walls=walls), base.data)


WIDTHS = tuple(float(w) for w in np.asarray(CLASSES.leg_widths))


def _cells(walls: bool):
    """Every (structure, class, leg width) the tiny board can hold: the class only where
    a table stands, the width only where a leg does (no wall piece in a model without)."""
    return tuple((s, c, w) for s, (tables, legs, pieces) in enumerate(STRUCTURES) if walls or not pieces
                 for c in (range(CLASSES.num_classes) if tables else (None,)) for w in (WIDTHS if legs else (None,)))


def _cell_name(cell):
    s, c, w = cell
    return STRUCTURE_NAMES[s] + ("" if c is None else f", {CLASSES.names[c]}") + ("" if w is None else f", legs {w:g}")


def _exact_answer(problem, config, cells, seed, n):
    """Probabilities ``[rungs, cells]`` of ``cells``, from importance sampling of each
    cell's structure at its leg width and its table's size."""
    z, var = np.zeros((len(BETAS), len(cells))), np.zeros((len(BETAS), len(cells)))
    for i, (s, c, w) in enumerate(cells):
        params = problem.params.replace(leg_width=w) if w is not None else problem.params
        size = None
        if c is not None:
            size = np.asarray(CLASSES.sizes[c])
            params = params.replace(table_width=float(size[0]), table_breadth=float(size[1]))
        other = F.FusedProblem(eqx.tree_at(lambda m: m.params, problem.model, params), problem.data)
        z[:, i:i + 1], var[:, i:i + 1] = ArenaExact(other, config.base, size).masses(seed + i, n, BETAS, (s,))
    return normalised(z, var)


def _cell_codes(problem, config, cells, num_chains, num_steps, seed):
    """Indices ``[chains, steps]`` into ``cells`` at beta = 1, and into ``STRUCTURES`` at
    the other rung (whose boards are not recorded)."""
    states = F.initial_states(problem, ArenaBoard.empty(1, 1, 1, problem.params), len(BETAS), num_chains, config)
    run = F.run_fused(jax.random.key(seed), problem, states, jnp.asarray(BETAS), num_steps, 1, 10, config)
    s = jax.tree.map(np.asarray, run.samples)
    codes = np.transpose(structure_code(s.num_tables, s.num_legs, s.num_walls), (1, 2, 0))  # [R, C, N]
    classes = np.asarray(CLASSES.class_of(jnp.asarray(s.table_size[:, :, 0])))  # [N, C]
    widths = s.leg_width[:, :, 0]
    cold = np.full(codes.shape[1:], -1)
    for i, (structure, c, w) in enumerate(cells):
        hit = codes[0] == structure
        if c is not None:
            hit &= (classes == c).T
        if w is not None:
            hit &= np.isclose(widths, w).T
        cold = np.where(hit, i, cold)
    return cold, codes[1], run.stats


def _check(p, se, cells, cold, hot, burn_in):
    structures = sorted({cell[0] for cell in cells})
    z_max = float(stats.norm.isf(1e-3 / (2 * (len(cells) + len(structures)))))  # Bonferroni, as the module says
    failures = []

    def compare(name, indicator, truth, truth_se, beta):
        freq = indicator.mean()
        mcse = math.sqrt(freq * (1 - freq) / ess(indicator)) if 0 < freq < 1 else 0.0
        z = (freq - truth) / math.hypot(mcse, truth_se)
        print(f"beta={beta} {name:52s} sampler {freq:.4f} +- {mcse:.4f}  exact {truth:.4f} +- {truth_se:.4f}  z {z:+.2f}")
        if abs(z) > z_max:
            failures.append((beta, name, round(z, 2)))

    for i, cell in enumerate(cells):
        compare(_cell_name(cell), (cold[:, burn_in:] == i).astype(float), p[0, i], se[0, i], BETAS[0])
    for structure in structures:  # the hot rung, by structure (independent errors summed)
        mine = [i for i, cell in enumerate(cells) if cell[0] == structure]
        compare(STRUCTURE_NAMES[structure], (hot[:, burn_in:] == structure).astype(float), p[1, mine].sum(),
                math.sqrt(np.sum(se[1, mine] ** 2)), BETAS[1])
    assert not failures, f"|z| > {z_max:.2f}: {failures}"


def _exactness(walls, n, num_chains, num_steps, burn_in, seed):
    problem, config = _class_problem(walls), F.FusedConfig()
    cells = _cells(walls)
    p, se = _exact_answer(problem, config, cells, seed, n)
    cold, hot, run_stats = _cell_codes(problem, config, cells, num_chains, num_steps, seed + 1)
    assert np.all(cold >= 0) and np.all(hot >= 0)
    acceptance = run_stats.acceptance()
    assert acceptance["table_resize"] > 0.01 and acceptance["leg_resize"] > 0.01, acceptance
    # The test has power over both splits: each class and each width carries mass.
    for k, values in ((1, range(CLASSES.num_classes)), (2, WIDTHS)):
        for v in values:
            assert p[0, [i for i, cell in enumerate(cells) if cell[k] == v]].sum() > 0.005, (k, v)
    _check(p, se, cells, cold, hot, burn_in)


def test_sizes_and_leg_widths_on_the_tiny_board_match_the_arena_answer():
    # Smaller than the slow run below, and without wall pieces: the importance sampler's
    # weights of a table beside a wall piece are heavy-tailed (at 1e5 draws it fell to
    # half its 1e6-draw value there, well outside its own standard error).
    _exactness(walls=False, n=100_000, num_chains=200, num_steps=1500, burn_in=500, seed=0)


@pytest.mark.slow
def test_sizes_and_leg_widths_on_the_tiny_board_match_the_arena_answer_long():
    _exactness(walls=True, n=1_000_000, num_chains=1000, num_steps=4000, burn_in=1000, seed=100)


def test_reports_feel_each_legs_own_width():
    # A chair's legs are 0.3 dm wide and a post's 0.5: every noiseless contact lies on
    # the perimeter of its own leg's square (a shared width once put the chair's
    # contacts 0.1 dm off its legs).
    from tactile_bb.mapping.per_pose import simulate_reports
    from tactile_bb.sim.arena import Arena, pose_grid
    from tactile_bb.sim.contacts import noise_preset

    arena = Arena((), chairs=((12.0, 12.0, 0.2),), posts=((17.6, 19.8, 0.3),))
    _, _, contacts, _ = simulate_reports(jax.random.key(0), arena, pose_grid(arena, 6, 6, 4), noise_preset("noiseless"))
    touched, obj = np.asarray(contacts.touched), np.asarray(contacts.obj)
    point = np.asarray(contacts.point)[touched & (obj >= 0)]
    leg = arena.leg_poses()[obj[touched & (obj >= 0)]]
    c, s = np.cos(leg[:, 2]), np.sin(leg[:, 2])
    d = point - leg[:, :2]
    half_extent = np.maximum(np.abs(c * d[:, 0] + s * d[:, 1]), np.abs(c * d[:, 1] - s * d[:, 0]))
    widths = arena.leg_widths()[obj[touched & (obj >= 0)]]
    assert set(np.unique(widths)) == {0.3, 0.5}, "both kinds of leg should be felt"
    np.testing.assert_allclose(half_extent, widths / 2, atol=1e-4)


def test_arena_tables_carry_their_own_size():
    from tactile_bb.sim.arena import Arena, arena_from_json, random_arena

    arena = Arena(((7.0, 7.5, 0.0), (20.0, 20.0, 0.3)), table_sizes=((6.0, 4.0), (8.0, 5.0)))
    assert arena_from_json(arena.to_json()) == arena
    legs = arena.leg_poses().reshape(2, 4, 3)
    np.testing.assert_allclose(legs[1, :, :2], rect_corners(np.asarray(arena.tables[1]), 8.0, 5.0), atol=1e-5)
    data = arena.to_json()
    data["tables"][1]["size"] = [8.0]
    with pytest.raises(ValueError, match=r"tables\[1\]\.size"):
        arena_from_json(data)
    with pytest.raises(ValueError, match=r"tables\[0\] and tables\[1\] overlap"):
        Arena(((7.0, 7.5, 0.0), (12.0, 7.5, 0.0)), table_sizes=((6.0, 4.0), (8.0, 5.0)))  # 6x4 alone would fit
    mixed = random_arena(3, sizes=[(6.0, 4.0), (8.0, 5.0)])
    assert mixed == random_arena(3, sizes=[(6.0, 4.0), (8.0, 5.0)])
    assert {tuple(z) for z in mixed.table_sizes} == {(6.0, 4.0), (8.0, 5.0)}
    assert random_arena(3).table_sizes is None  # the one-size arenas of before, unchanged
    # Chairs and posts: placed clear of everything, their legs after the tables', each
    # object's error naming its index.
    full = random_arena(4, 4, sizes=[(6.0, 4.0), (8.0, 5.0)], num_chairs=2, num_posts=2)
    assert arena_from_json(full.to_json()) == full and len(full.chairs) == 2 and len(full.posts) == 2
    assert full.leg_poses().shape == (4 * 4 + 4 * 2 + 2, 3)
    np.testing.assert_allclose(full.leg_widths(), [0.5] * 16 + [0.3] * 8 + [0.5] * 2)
    data = full.to_json()
    data["chairs"][1] = {"x": 3.0, "y": 4.0}
    with pytest.raises(ValueError, match=r"'chairs\[1\]'"):
        arena_from_json(data)
    with pytest.raises(ValueError, match=r"posts\[0\] and posts\[1\] overlap"):
        Arena((), posts=((10.0, 10.0, 0.0), (10.2, 10.0, 0.0)))
    with pytest.raises(ValueError, match=r"tables\[0\] and chairs\[0\] overlap"):
        Arena(((10.0, 10.0, 0.0),), chairs=((11.0, 10.0, 0.0),))
    # Each table's own leg width: kept through the file, felt by its legs, named when bad.
    legs = Arena(((7.0, 7.5, 0.0), (20.0, 20.0, 0.3)), table_leg_widths=(0.5, 0.8))
    assert arena_from_json(legs.to_json()) == legs
    np.testing.assert_allclose(legs.leg_widths(), [0.5] * 4 + [0.8] * 4)
    data = legs.to_json()
    data["tables"][1]["leg_width"] = "wide"
    with pytest.raises(ValueError, match=r"tables\[1\]\.leg_width"):
        arena_from_json(data)
    with pytest.raises(ValueError, match=r"tables\[0\]\.leg_width"):
        Arena(((7.0, 7.5, 0.0),), table_leg_widths=(-0.5,))
    drawn = random_arena(5, sizes=[(6.0, 4.0), (8.0, 5.0, 0.8)])
    assert {(tuple(z), w) for z, w in zip(drawn.table_sizes, drawn.table_leg_widths)} == {((6.0, 4.0), 0.5),
                                                                                         ((8.0, 5.0), 0.8)}


def test_fused_settings_name_a_bad_rival_size():
    from tactile_bb.mapping.fused import FusedSettings

    with pytest.raises(ValueError, match=r"FusedSettings.table_sizes: sizes must be finite and positive, "
                                         r"got \[\[6.0, 4.0\], \[0.0, 4.0\]\]$"):
        FusedSettings(table_sizes=((6.0, 4.0), (0.0, 4.0)))
    with pytest.raises(ValueError, match=r"FusedSettings.table_sizes must be"):
        FusedSettings(table_sizes=((6.0, 4.0, 0.5, 1.0),))
    assert FusedSettings(table_sizes=None).table_classes(PARAMS) is None
    assert FusedSettings().table_classes(PARAMS).names == ("6x4", "8x5")


# The hand-made scenes share one compiled run: one model (two table sizes and a chair),
# report arrays padded to one length, one board capacity and run length.
SCENE_REPORTS = 40
SCENE_DOMAIN = np.array([-3.0, 13.0, -3.0, 13.0])


def _scene_run(xy, theta, seed=3):
    """The fused sampler on reports ``xy [S, 2]``, ``theta [S]`` (no walls, no free
    space): ``(problem, run, map tables, posts)``."""
    from tactile_bb.mapping.fused import FusedSettings, summarise
    from tactile_bb.mapping.summary import summarise_posts
    from tactile_bb.models.classes import tables_and_chairs

    pad = SCENE_REPORTS - len(theta)
    mask = np.arange(SCENE_REPORTS) < len(theta)
    xy, theta = np.concatenate([xy, np.zeros((pad, 2))]), np.concatenate([theta, np.zeros(pad)])
    free = rasterise_free_space(np.zeros((0, 2)), np.zeros((0, 2)), SCENE_DOMAIN)
    classes = tables_and_chairs()
    model = ArenaModel(PARAMS, table_classes=classes, walls=False, free_space=False)
    data, overflow = arena_data(xy, theta, mask, free, SCENE_DOMAIN, model.cell, capacity=32)
    assert overflow == 0
    problem, config = F.FusedProblem(model, data), F.FusedConfig()
    states = F.initial_states(problem, ArenaBoard.empty(2, 8, 1, PARAMS), 2, 4, config)
    run = F.run_fused(jax.random.key(seed), problem, states, geometric_ladder(2, 0.5), 300, 50, config=config)
    settings = FusedSettings(table_sizes=((6.0, 4.0), (8.0, 5.0), (4.0, 4.0, 0.3)))
    return problem, run, summarise(run, settings)[0], summarise_posts(run, settings)


def _reports_around(leg_poses, outward_of=None, leg_width=float(PARAMS.leg_width)):
    """Two reports on each side of every leg of ``leg_poses [L, 3]`` (only the sides
    facing away from the point ``outward_of`` where given)."""
    half = leg_width / 2
    xy, theta = [], []
    for x, y, heading in leg_poses:
        for m in range(4):
            normal = heading + m * math.pi / 2
            n = np.array([math.cos(normal), math.sin(normal)])
            if outward_of is not None and n @ (np.array([x, y]) - np.asarray(outward_of)) <= 0:
                continue
            for along in (-0.1, 0.1):
                xy.append(np.array([x, y]) + half * n + along * np.array([-n[1], n[0]]))
                theta.append(normal)
    return np.asarray(xy), np.asarray(theta)


def _corners(pose, width, breadth):
    return [(x, y, pose[2]) for x, y in np.asarray(rect_corners(np.asarray(pose), width, breadth))]


def test_the_sampler_finds_each_tables_size():
    found = {}
    for width, breadth in ((8.0, 5.0), (6.0, 4.0)):
        pose = (5.0, 5.0, 0.3)
        _, run, tables, _ = _scene_run(*_reports_around(_corners(pose, width, breadth), outward_of=pose[:2]))
        found[width] = [(round(t["existence"], 2), t["class"], round(t["class_probability"][t["class"]], 2))
                        for t in tables]
        assert run.stats.acceptance()["table_resize"] > 0.02
    # Recognised from the legs alone: one object in the map, of the scene's size (seed fixed).
    for width, name in ((8.0, "8x5"), (6.0, "6x4")):
        confident = [t for t in found[width] if t[0] >= 0.5]
        assert len(confident) == 1 and confident[0][1] == name and confident[0][2] > 0.9, found


def test_a_lone_post_stays_a_post():
    _, _, tables, posts = _scene_run(*_reports_around([(5.0, 5.0, 0.2)]))
    assert all(t["existence"] < 0.5 for t in tables), tables
    # In the map (existence >= 0.5) as a post and as no table (seed fixed).
    assert posts and posts[0]["existence"] > 0.5 and np.hypot(posts[0]["pose"][0] - 5.0, posts[0]["pose"][1] - 5.0) < 0.1
    assert all(p["existence"] < 0.5 for p in posts[1:]), posts


def test_a_chair_is_not_called_a_table():
    pose = (5.0, 5.0, 0.3)
    _, run, tables, _ = _scene_run(*_reports_around(_corners(pose, 4.0, 4.0), leg_width=0.3))
    confident = [t for t in tables if t["existence"] >= 0.5]
    assert len(confident) == 1 and confident[0]["class"] == "4x4", tables
    assert confident[0]["class_probability"]["4x4"] > 0.95
    # The map holds the chair once (its two copies on the board, a quarter turn apart, merged).
    assert abs(confident[0]["pose"][2] - 0.3) < 0.05 and len(confident[0]["legs"]) == 4, confident[0]
    cold = jax.tree.map(lambda x: np.asarray(x)[:4], F.rung_ordered_states(run).board)  # the beta = 1 chains
    widths = cold.leg_width[cold.leg_active]
    assert np.mean(np.isclose(widths, 0.3)) > 0.75, widths  # the legs' own width, read off their reports
    assert run.stats.acceptance()["leg_resize"] > 0.0


def test_scores_need_the_right_kind_of_object():
    from tactile_bb.mapping.fused import FusedResult, FusedSettings
    from tactile_bb.mapping.scoring import score_fused
    from tactile_bb.sim.arena import Arena
    from tactile_bb.sim.contacts import noise_preset

    arena = Arena(((8.0, 8.0, 0.2),), table_sizes=((8.0, 5.0),), chairs=((20.0, 20.0, 0.1),), posts=((22.0, 6.0, 0.0),))
    settings = FusedSettings(table_sizes=((6.0, 4.0), (8.0, 5.0), (4.0, 4.0, 0.3)))

    def scored(tables, posts):
        result = FusedResult(arena, noise_preset("realistic"), 0, np.zeros((1, 3)), np.zeros((0, 2)), np.zeros(0),
                             np.zeros(0, int), tables, np.zeros((0, 4)), {}, settings, posts=posts)
        return score_fused(result)

    def table(pose, size, name):
        return {"existence": 0.9, "pose": list(pose), "size": list(size), "class": name}

    # A chair turned by a quarter turn is the same chair.
    right = scored([table((8.05, 8.0, 0.2), (8.0, 5.0), "8x5"), table((20.0, 20.1, 0.1 + math.pi / 2), (4.0, 4.0), "4x4")],
                   [{"existence": 0.8, "pose": [22.1, 6.0, 0.0]}])
    assert right["f1"] == 1.0 and right["chairs_found"] == 1 and right["class_confusion"] == 0.0
    assert right["size_accuracy"] == 1.0 and right["post_f1"] == 1.0 and right["object_f1"] == 1.0
    assert right["heading_error"] < 1e-9
    # The chair called a table: a phantom table and a missed chair, and one object of two confused.
    wrong = scored([table((8.05, 8.0, 0.2), (8.0, 5.0), "8x5"), table((20.0, 20.1, 0.1), (6.0, 4.0), "6x4")], [])
    assert wrong["f1"] == 0.5 and wrong["chairs_found"] == 0 and wrong["class_confusion"] == 0.5
    assert wrong["post_f1"] == 0.0 and wrong["object_f1"] == pytest.approx(2 / 5)
    empty = scored([], [])  # nothing in the map: scores, not an error
    assert empty["f1"] == 0.0 and empty["class_confusion"] == 0.0 and empty["object_f1"] == 0.0
