"""The arena sampler's moves (``tactile_bb.inference.fused``): each move's draw and
the evaluations of its kind (leg, table, wall piece, leg-wall swap), by the local
change of the log-joint over the move's Markov blanket; ``DRAWS``, ``MOVE_KINDS`` and
``EVALUATIONS`` are what a step switches over."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Float

from tactile_bb.geometry import wrap_angle
from tactile_bb.inference import blackboard as bb
from tactile_bb.inference import moves
from tactile_bb.inference import proposals as Q
from tactile_bb.inference import sizes
from tactile_bb.inference.fused_state import (FusedConfig, FusedDraft, FusedProblem, FusedState, FusedVerdict,
                                             draft_without_wall, verdict_of_table_move)
from tactile_bb.inference.sizes import class_prior_delta
from tactile_bb.models import TableRow, delta_leg_structure, leg_row, table_row
from tactile_bb.models.arena import (ArenaData, ArenaModel, BlockChange, block_shapelets, delta_leg_local,
                                     delta_swap_local, delta_wall_local, leg_links_local, table_wall_conflicts)


_TRUNC = 3.0  # shapelet-driven kernels end at three spreads: their densities stay local
_QUARTER = math.pi / 2


def evaluate_leg(key, state: FusedState, problem: FusedProblem, beta, config: FusedConfig, fused: FusedDraft):
    """A leg draft's verdict by the arena's local delta (the block around the leg)."""
    model, data, board, base, draft = problem.model, problem.data, state.board, config.base, fused.base
    j, new_row = draft.slot, draft.leg
    valid = draft.valid & (~new_row.active | Q.in_domain(new_row.pose, data.domain))
    d_local, change, covered = delta_leg_local(model, data, board, state.cause_sums, j, new_row, state.wall_pose,
                                               state.wall_active)
    delta = delta_leg_structure(model.params, board, j, new_row) + d_local + sizes.leg_prior_delta(problem, board, j,
                                                                                                  new_row)
    links, supported = bb.leg_move_support(base, board, state.leg_linked, j, new_row,
                                           leg_links_local(model, data, new_row, base.link_delta))
    valid = valid & covered & supported
    accept = bb._accept(key, draft.log_ratio_q, delta, beta, valid, base)
    W = state.wall_pose.shape[0]
    verdict = FusedVerdict(
        jnp.where(accept, j, board.max_legs), new_row, jnp.int32(board.max_tables), table_row(board, 0),
        board.leg_parent, board.leg_corner, jnp.int32(W), state.wall_pose[0], jnp.asarray(False),
        BlockChange(jnp.where(accept, change.index, -1), change.sums),
        jnp.where(accept, links, state.leg_linked), state.log_joint + jnp.where(accept, delta, 0.0))
    return verdict, bb.MoveInfo(draft.move, accept, valid, draft.overflow)


# ------------------------------------------------------------------ shapelet-driven draws
def _log_trunc_normal(x, sigma):
    """Log density of a normal of spread ``sigma`` truncated to ``|x| <= 3 sigma``."""
    mass = math.erf(_TRUNC / math.sqrt(2))
    inside = jnp.abs(x) <= _TRUNC * sigma
    return jnp.where(inside, -0.5 * (x / sigma) ** 2 - jnp.log(sigma) - 0.5 * math.log(2 * math.pi) - math.log(mass), -jnp.inf)


def _pick_shapelet(key, data: ArenaData):
    slot = Q.below(key, data.count, data.active_index.shape[0])
    return data.active_index[slot]


def _log_mixture(log_per, valid, count, weight, log_uniform):
    """``(1 - w) / count * sum(exp(log_per)) + w * uniform`` (uniform alone with no data)."""
    log_data = jax.nn.logsumexp(jnp.where(valid, log_per, -jnp.inf)) - jnp.log(jnp.maximum(count, 1))
    mixed = jnp.logaddexp(math.log1p(-weight) + log_data, math.log(weight) + log_uniform)
    return jnp.where(count > 0, mixed, log_uniform)


def sample_orphan_leg(key, problem: FusedProblem, scales: Q.ProposalScales, width=None):
    """A leg of ``width`` (the model's by default) behind a uniformly chosen shapelet,
    offset by truncated normals (or, with weight ``uniform_weight``, uniform over the
    domain and a quarter turn)."""
    data = problem.data
    width = problem.params.leg_width if width is None else width
    k_pick, k_noise, k_theta, k_mix, k_uniform = jax.random.split(key, 5)
    s = _pick_shapelet(k_pick, data)
    sh = data.shapelets
    normal = jnp.stack([jnp.cos(sh.theta[s]), jnp.sin(sh.theta[s])])
    centre = sh.xy[s] - 0.5 * width * normal
    dtype = sh.xy.dtype
    xy = centre + scales.birth_xy * jax.random.truncated_normal(k_noise, -_TRUNC, _TRUNC, (2,), dtype)
    theta = wrap_angle(sh.theta[s] + scales.birth_theta * jax.random.normal(k_theta, (), dtype), math.pi / 2)
    use_uniform = jax.random.bernoulli(k_mix, scales.uniform_weight) | (data.count == 0)
    return jnp.where(use_uniform, Q._sample_uniform(k_uniform, data.domain, math.pi / 2), jnp.concatenate([xy, theta[None]]))


def log_q_orphan_leg(pose, problem: FusedProblem, scales: Q.ProposalScales, width=None):
    """Log density of ``sample_orphan_leg`` at ``pose``: the shapelets of the block around it."""
    data = problem.data
    width = problem.params.leg_width if width is None else width
    _, safe, valid = block_shapelets(data, pose[:2])
    sh = data.shapelets
    theta = sh.theta[safe]
    cx = sh.xy[safe, 0] - 0.5 * width * jnp.cos(theta)
    cy = sh.xy[safe, 1] - 0.5 * width * jnp.sin(theta)
    per = (_log_trunc_normal(pose[0] - cx, scales.birth_xy) + _log_trunc_normal(pose[1] - cy, scales.birth_xy)
           + Q.log_wrapped_normal(pose[2] - theta, scales.birth_theta, math.pi / 2))
    return _log_mixture(per, valid, data.count, scales.uniform_weight, Q._log_uniform(pose, data.domain, math.pi / 2))


def _wall_half_span(model: ArenaModel) -> float:
    return 0.5 * model.wall_length - 0.1


def sample_wall(key, problem: FusedProblem, config: FusedConfig):
    """A wall piece through a uniformly chosen shapelet: facing its normal, its centre
    a truncated normal off the surface and uniform along it (or uniform, weight
    ``uniform_weight``)."""
    data, model = problem.data, problem.model
    k_pick, k_off, k_along, k_theta, k_mix, k_uniform = jax.random.split(key, 6)
    s = _pick_shapelet(k_pick, data)
    sh = data.shapelets
    dtype = sh.xy.dtype
    n = jnp.stack([jnp.cos(sh.theta[s]), jnp.sin(sh.theta[s])])
    t = jnp.stack([-n[1], n[0]])
    a = config.wall_normal_xy * jax.random.truncated_normal(k_off, -_TRUNC, _TRUNC, (), dtype)
    span = _wall_half_span(model)
    b = jax.random.uniform(k_along, (), dtype, -span, span)
    theta = wrap_angle(sh.theta[s] + config.wall_theta * jax.random.normal(k_theta, (), dtype))
    data_pose = jnp.concatenate([sh.xy[s] + a * n + b * t, theta[None]])
    weight = config.base.scales.uniform_weight
    use_uniform = jax.random.bernoulli(k_mix, weight) | (data.count == 0)
    return jnp.where(use_uniform, Q._sample_uniform(k_uniform, data.domain, 2 * math.pi), data_pose)


def log_q_wall(pose, problem: FusedProblem, config: FusedConfig):
    data, model = problem.data, problem.model
    _, safe, valid = block_shapelets(data, pose[:2])
    sh = data.shapelets
    theta = sh.theta[safe]
    nx, ny = jnp.cos(theta), jnp.sin(theta)
    dx, dy = pose[0] - sh.xy[safe, 0], pose[1] - sh.xy[safe, 1]
    a, b = nx * dx + ny * dy, nx * dy - ny * dx
    span = _wall_half_span(model)
    per = (_log_trunc_normal(a, config.wall_normal_xy) + jnp.where(jnp.abs(b) <= span, -math.log(2 * span), -jnp.inf)
           + Q.log_wrapped_normal(pose[2] - theta, config.wall_theta, 2 * math.pi))
    weight = config.base.scales.uniform_weight
    return _log_mixture(per, valid, data.count, weight, Q._log_uniform(pose, data.domain, 2 * math.pi))


def draw_leg_birth_death(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """An orphan leg born behind a shapelet, paired with an orphan's death."""
    k_dir, k_pose, k_pick = jax.random.split(key, 3)
    base, board, params = config.base, state.board, problem.params
    orphans = bb._orphans(board)
    birth = jax.random.bernoulli(k_dir)
    free, full = bb._first_free(board.leg_active)
    victim, count = Q.choose(k_pick, orphans)
    width, log_q_width = moves.leg_width_draw(jax.random.fold_in(k_dir, 1), problem, board, birth, victim)
    pose = jnp.where(birth, sample_orphan_leg(k_pose, problem, base.scales, width), board.leg_pose[victim])
    log_q = log_q_orphan_leg(pose, problem, base.scales, width) + log_q_width
    ratio = jnp.where(birth, -jnp.log(count + 1.0) - log_q, log_q + jnp.log(jnp.maximum(count, 1.0)))
    valid = jnp.where(birth, ~full, count > 0)
    row = moves._with_width(bb._new_leg(params, pose, -1, -1, birth), width)
    return draft_without_wall(state, bb.leg_draft(board, jnp.where(birth, free, victim), row, ratio, valid, 0,
                                        overflow=birth & full))


def evaluate_wall(key, state: FusedState, problem: FusedProblem, beta, config: FusedConfig, fused: FusedDraft):
    """A wall draft's verdict by the local delta of the blocks around the piece."""
    model, data, base, draft = problem.model, problem.data, config.base, fused.base
    w, pose, active = draft.slot, fused.wall_pose, fused.wall_active
    valid = draft.valid & (~active | Q.in_domain(pose, data.domain))
    delta, change, covered, linked = delta_wall_local(model, data, state.arena_board, state.cause_sums, w, pose, active,
                                                      base.link_delta)
    valid = valid & covered & (~active | linked | (base.support == "full"))
    accept = bb._accept(key, draft.log_ratio_q, delta, beta, valid, base)
    board = state.board
    verdict = FusedVerdict(
        jnp.int32(board.max_legs), leg_row(board, 0), jnp.int32(board.max_tables), table_row(board, 0),
        board.leg_parent, board.leg_corner, jnp.where(accept, w, state.wall_pose.shape[0]), pose, active,
        BlockChange(jnp.where(accept, change.index, -1), change.sums), state.leg_linked,
        state.log_joint + jnp.where(accept, delta, 0.0))
    return verdict, bb.MoveInfo(draft.move, accept, valid, draft.overflow)


def _wall_draft(state: FusedState, w, pose, active, log_ratio_q, valid, move: int, overflow=False) -> FusedDraft:
    board = state.board
    base = bb.Draft(jnp.asarray(w, jnp.int32), leg_row(board, 0), table_row(board, 0), board.leg_parent,
                    board.leg_corner, jnp.asarray(log_ratio_q, board.leg_pose.dtype), jnp.asarray(valid),
                    jnp.int32(move), jnp.asarray(overflow))
    return FusedDraft(base, jnp.asarray(w, jnp.int32), pose, jnp.asarray(active))


def draw_wall_birth_death(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """A wall piece born through a shapelet, paired with a piece's death."""
    k_dir, k_pose, k_pick = jax.random.split(key, 3)
    birth = jax.random.bernoulli(k_dir)
    free, full = bb._first_free(state.wall_active)
    victim, count = Q.choose(k_pick, state.wall_active)
    pose = jnp.where(birth, sample_wall(k_pose, problem, config), state.wall_pose[victim])
    log_q = log_q_wall(pose, problem, config)
    ratio = jnp.where(birth, -jnp.log(count + 1.0) - log_q, log_q + jnp.log(jnp.maximum(count, 1.0)))
    valid = jnp.where(birth, ~full, count > 0) & problem.model.walls
    return _wall_draft(state, jnp.where(birth, free, victim), pose, birth, ratio, valid, 6, overflow=birth & full)


def draw_wall_walk(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """Random walk of one wall piece (symmetric)."""
    k_wall, k_step = jax.random.split(key)
    w, count = Q.choose(k_wall, state.wall_active)
    pose = Q.walk(k_step, state.wall_pose[w], config.wall_walk_xy, config.wall_walk_theta)
    return _wall_draft(state, w, pose, True, jnp.zeros(()), count > 0, 7)


def _shared(draw):
    """A blackboard draw (it reads no shapelet) on the arena's board."""
    def run(key, state, problem, config: FusedConfig):
        return draft_without_wall(state, draw(key, state, problem, config.base))
    run.__name__ = draw.__name__
    return run


def _arena_table_delta(state: FusedState, problem: FusedProblem, k, new_row: TableRow, parent):
    """Change of the arena's own table factors when table slot ``k`` becomes
    ``new_row`` and the legs re-point to ``parent [M]``: the walls it crosses (O(W)),
    its class prior and its legs' width priors (O(M W))."""
    model, board = problem.model, state.board
    count = lambda pose, size, active: table_wall_conflicts(model, pose, size, active, state.wall_pose, state.wall_active)
    change = (count(new_row.pose, new_row.size, new_row.active)
              - count(board.table_pose[k], board.table_size[k], board.table_active[k]))
    return (change * jnp.log(model.params.eps_o) + class_prior_delta(problem, board, k, new_row)
            + sizes.table_prior_delta(problem, board, k, new_row, parent))


def evaluate_table(key, state: FusedState, problem: FusedProblem, beta, config: FusedConfig, fused: FusedDraft):
    """A table draft's verdict: the blackboard's, plus the walls it crosses (no
    shapelet enters a table move)."""
    verdict, info = bb.evaluate_table(key, state, problem, beta, config.base, fused.base,
                                      extra_delta=_arena_table_delta)
    return verdict_of_table_move(problem, state, verdict), info


def draw_table_resize(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """A table takes another size class (``tactile_bb.inference.sizes``)."""
    if problem.table_classes is None:  # the move's weight is zero then; its branch still compiles
        return draft_without_wall(state, bb.table_draft(state.board, jnp.int32(0), table_row(state.board, 0),
                                              state.board.leg_parent, state.board.leg_corner,
                                              jnp.zeros((), state.log_joint.dtype), jnp.asarray(False), 8))
    return draft_without_wall(state, sizes.draw_table_resize(key, state, problem, config.base, 8))


def draw_leg_resize(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """A leg takes another leg width (``tactile_bb.inference.sizes``)."""
    if problem.table_classes is None:  # the move's weight is zero then; its branch still compiles
        return draft_without_wall(state, bb.leg_draft(state.board, jnp.int32(0), leg_row(state.board, 0),
                                            jnp.zeros((), state.log_joint.dtype), jnp.asarray(False), 9))
    return draft_without_wall(state, sizes.draw_leg_resize(key, state, problem, config.base, 9))


# ------------------------------------------------------------------ leg <-> wall piece
def swap_side_probabilities(problem: FusedProblem, leg: Float[Array, "3"], config: FusedConfig) -> Float[Array, "4"]:
    """How likely the swap puts the piece on each side ``k`` of a leg at ``leg``
    (normal ``h + k pi/2``): in proportion to ``0.1`` plus the reports within the cut
    radius whose normals lie within a few ``swap_theta`` of that side's (O(9 C))."""
    data = problem.data
    _, safe, valid = block_shapelets(data, leg[:2])
    sh = data.shapelets
    near = valid & (jnp.sum((sh.xy[safe] - leg[:2]) ** 2, -1) < problem.model.cut_radius**2)
    sides = leg[2] + _QUARTER * jnp.arange(4, dtype=leg.dtype)
    width = 3 * config.swap_theta + 0.1  # normals within about 3 spreads of noise, and a margin
    facing = jnp.abs(wrap_angle(sh.theta[safe][None] - sides[:, None])) < width  # [4, B]
    score = 0.1 + jnp.sum(facing & near[None], -1)
    return score / jnp.sum(score)


def log_swap_heading(problem: FusedProblem, leg, phi, config: FusedConfig) -> Float[Array, ""]:
    """Log density of the swap's piece heading ``phi`` given the leg ``leg``: a mixture
    over the leg's sides of normals of spread ``swap_theta``, wrapped to a turn."""
    sides = leg[2] + _QUARTER * jnp.arange(4, dtype=leg.dtype)
    per = jax.vmap(lambda side: Q.log_wrapped_normal(phi - side, config.swap_theta, 2 * math.pi))(sides)
    return jax.nn.logsumexp(jnp.log(swap_side_probabilities(problem, leg, config)) + per)


def draw_leg_wall_swap(key, state: FusedState, problem: FusedProblem, config: FusedConfig) -> FusedDraft:
    """A lone leg traded for a wall piece on one of its faces, or a piece for a lone
    leg behind it: the jump between the two explanations of reports along a wall,
    which a death and a birth would make only through the board without either.

    Leg to piece: a uniformly chosen orphan leg; the piece faces one of the leg's four
    sides (``swap_side_probabilities``: the sides the leg's reports face), its heading
    off by a normal of spread ``swap_theta``, its centre
    at ``along ~ U(-swap_along, swap_along)`` and ``off`` (a truncated normal of
    spread ``swap_normal_xy``) from the middle of that face. Piece to leg: a uniformly
    chosen piece; a leg of a width drawn as a birth's, heading the piece's give or take
    the same normal (folded to a quarter turn), at the same offsets behind the piece.
    The offsets' densities agree both ways and cancel; the headings' are
    ``sum_k P(k | leg) N(phi - h - k pi/2)`` (wrapped) and ``WN_(pi/2)(h - phi)``. A
    trade of leg for piece has the log proposal ratio ``log n_orphans - log(n_pieces
    + 1) + log P(width) + WN_(pi/2)(h - phi) - log sum_k ...``, the trade back its
    negative."""
    k_dir, k_leg, k_wall, k_side, k_turn, k_along, k_off, k_width = jax.random.split(key, 8)
    board, params = state.board, problem.params
    dtype = board.leg_pose.dtype
    to_wall = jax.random.bernoulli(k_dir)
    j_old, num_orphans = Q.choose(k_leg, bb._orphans(board))
    w_old, num_walls = Q.choose(k_wall, state.wall_active)
    j_free, legs_full = bb._first_free(board.leg_active)
    w_free, walls_full = bb._first_free(state.wall_active)
    width, log_q_width = moves.leg_width_draw(k_width, problem, board, ~to_wall, j_old)
    along = jax.random.uniform(k_along, (), dtype, -config.swap_along, config.swap_along)
    off = config.swap_normal_xy * jax.random.truncated_normal(k_off, -_TRUNC, _TRUNC, (), dtype)
    turn = config.swap_theta * jax.random.normal(k_turn, (), dtype)

    def frame(phi):
        return jnp.stack([jnp.cos(phi), jnp.sin(phi)]), jnp.stack([-jnp.sin(phi), jnp.cos(phi)])

    leg = board.leg_pose[j_old]
    side_logits = jnp.log(swap_side_probabilities(problem, leg, config))
    phi = wrap_angle(leg[2] + _QUARTER * jax.random.categorical(k_side, side_logits) + turn)
    n, t = frame(phi)
    piece = jnp.concatenate([leg[:2] + (0.5 * width + off) * n + along * t, phi[None]])
    wall = state.wall_pose[w_old]
    n, t = frame(wall[2])
    born = jnp.concatenate([wall[:2] - (0.5 * width + off) * n - along * t,
                            wrap_angle(wall[2] + turn, _QUARTER)[None]])
    # The headings' log ratio: the leg's (folded) density given the piece over the
    # piece's given the leg, for the pair (leg, piece) of either direction.
    pair_leg, pair_phi = jnp.where(to_wall, leg, born), jnp.where(to_wall, phi, wall[2])
    headings = (Q.log_wrapped_normal(pair_leg[2] - pair_phi, config.swap_theta, _QUARTER)
                - log_swap_heading(problem, pair_leg, pair_phi, config))
    ratio = jnp.where(to_wall,
                      jnp.log(jnp.maximum(num_orphans, 1.0)) - jnp.log(num_walls + 1.0) + headings + log_q_width,
                      jnp.log(jnp.maximum(num_walls, 1.0)) - jnp.log(num_orphans + 1.0) - headings - log_q_width)
    valid = jnp.where(to_wall, (num_orphans > 0) & ~walls_full, (num_walls > 0) & ~legs_full) & problem.model.walls
    row = moves._with_width(bb._new_leg(params, jnp.where(to_wall, leg, born), -1, -1, ~to_wall), width)
    draft = bb.leg_draft(board, jnp.where(to_wall, j_old, j_free), row, ratio, valid, 10,
                         overflow=jnp.where(to_wall, walls_full, legs_full))
    return FusedDraft(draft, jnp.where(to_wall, w_free, w_old), jnp.where(to_wall, piece, wall), to_wall)


def evaluate_swap(key, state: FusedState, problem: FusedProblem, beta, config: FusedConfig, fused: FusedDraft):
    """A leg-wall swap's verdict: the leg's structure terms and the two objects' local
    change over one block (``delta_swap_local``)."""
    model, data, board, base, draft = problem.model, problem.data, state.board, config.base, fused.base
    j, new_leg = draft.slot, draft.leg
    w, pose, active = fused.wall_slot, fused.wall_pose, fused.wall_active
    valid = draft.valid & jnp.where(active, Q.in_domain(pose, data.domain), Q.in_domain(new_leg.pose, data.domain))
    d_local, change, covered, wall_linked = delta_swap_local(model, data, state.arena_board, state.cause_sums, j, new_leg,
                                                             w, pose, active, base.link_delta)
    delta = (delta_leg_structure(model.params, board, j, new_leg) + d_local
             + sizes.leg_prior_delta(problem, board, j, new_leg))
    links, supported = bb.leg_move_support(base, board, state.leg_linked, j, new_leg,
                                           leg_links_local(model, data, new_leg, base.link_delta))
    valid = valid & covered & supported & (~active | wall_linked | (base.support == "full"))
    accept = bb._accept(key, draft.log_ratio_q, delta, beta, valid, base)
    verdict = FusedVerdict(
        jnp.where(accept, j, board.max_legs), new_leg, jnp.int32(board.max_tables), table_row(board, 0),
        board.leg_parent, board.leg_corner, jnp.where(accept, w, state.wall_pose.shape[0]), pose, active,
        BlockChange(jnp.where(accept, change.index, -1), change.sums),
        jnp.where(accept, links, state.leg_linked), state.log_joint + jnp.where(accept, delta, 0.0))
    return verdict, bb.MoveInfo(draft.move, accept, valid, draft.overflow)


DRAWS = (draw_leg_birth_death, _shared(moves.draw_child_birth_death), _shared(moves.draw_table_birth_death),
         _shared(moves.draw_reparent), _shared(moves.draw_leg_walk), _shared(moves.draw_table_walk),
         draw_wall_birth_death, draw_wall_walk, draw_table_resize, draw_leg_resize, draw_leg_wall_swap)
LEG, TABLE, WALL, SWAP = 0, 1, 2, 3
MOVE_KINDS = (LEG, LEG, TABLE, LEG, LEG, TABLE, WALL, WALL, TABLE, LEG, SWAP)
EVALUATIONS = (evaluate_leg, evaluate_table, evaluate_wall, evaluate_swap)  # indexed by kind
