"""Reversible-jump sampling of the arena's board (``tactile_bb.models.arena``): the
blackboard's moves plus wall-piece births, deaths and walks, a swap of a lone leg for
a wall piece on its face (and back), and size moves, each touching only its Markov
blanket, under parallel tempering. The moves are ``fused_moves``'s, the chain's pieces
of state ``fused_state``'s; this module steps and runs them.

Cost. A leg or wall move reads the shapelets of the 3 x 3 grid cells around it (at
most 9 C for cell capacity C) and the board's columns (O(M + K + W)); a table move
reads no shapelet. No move reads all S shapelets, so a step's cost stays flat as
the trajectory grows; the cached cause sums are written back at the block's indices
only. After the record in which a multiple of ``refresh_every`` steps is passed the
caches are recomputed exactly from each object's block, O((M + W) 9 C + S) per chain
(the only O(S) part: one log per shapelet), and once at the start of every run
(against the run's data); a run's final states keep the caches its moves updated.

The proposals are the blackboard's (``tactile_bb.inference.proposals``) where they
read no shapelet; the shapelet-driven ones (orphan legs, wall pieces) use kernels of
bounded support, so that their densities, sums over the shapelets of one block
normalised by the global count, are exact. The chains target
``P_arena(board)^beta``; the table proposals are the blackboard's own, with their
densities in the acceptance, so the target is the model's.

Incremental use: ``init_fused`` takes a previous run's states, so the map after pose
k starts the chains of the map after pose k + 1 (the caches are recomputed against
the new data).
"""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, PRNGKeyArray

from tactile_bb.exported import exported_jit
from tactile_bb.inference import blackboard as bb
from tactile_bb.inference.diagnostics import acceptance_rates
from tactile_bb.inference.fused_moves import DRAWS, EVALUATIONS, MOVE_KINDS
# The chain's pieces, named here too: ``fused`` is the sampler's public module.
from tactile_bb.inference.fused_state import (MOVES, NUM_MOVES, FusedConfig, FusedProblem, FusedState,  # noqa: F401
                                             apply_verdicts, init_fused, refresh)
from tactile_bb.inference.tempering import rung_of_state, swap_rungs
from tactile_bb.models.arena import ArenaBoard


class FusedStats(eqx.Module):
    """Move counts per type (summed over chains and steps), swap counts per rung pair,
    and the proposals refused for a full board: by every chain, and by the chains at
    beta = 1, whose boards are the map (the hotter rungs' boards fill first)."""

    proposed: Float[Array, " moves"]
    valid: Float[Array, " moves"]
    accepted: Float[Array, " moves"]
    overflow: Float[Array, ""]
    overflow_beta1: Float[Array, ""]
    swap_accepts: Float[Array, " R1"]
    swap_attempts: Float[Array, " R1"]

    def acceptance(self) -> dict[str, float]:
        """Accepted / valid proposals per move name."""
        return acceptance_rates(self.accepted, self.valid, MOVES)

    def swap_rates(self) -> list[float]:
        acc, att = np.asarray(self.swap_accepts), np.asarray(self.swap_attempts)
        return [float(a / t) if t else float("nan") for a, t in zip(acc, att)]


class FusedSamples(eqx.Module):
    """Boards of the chains at beta = 1, every ``thin`` steps: ``[N, C, ...]`` (one
    record ``[C, ...]`` inside the run)."""

    table_pose: Float[Array, "*n C K 3"]
    table_active: Bool[Array, "*n C K"]
    table_size: Float[Array, "*n C K 3"]  # (width, breadth, leg width), dm
    leg_pose: Float[Array, "*n C M 3"]
    leg_width: Float[Array, "*n C M"]
    leg_parent: Int[Array, "*n C M"]
    leg_corner: Int[Array, "*n C M"]
    leg_active: Bool[Array, "*n C M"]
    log_joint: Float[Array, "*n R C"]  # every rung, rung order
    num_tables: Int[Array, "*n R C"]
    num_legs: Int[Array, "*n R C"]
    num_walls: Int[Array, "*n R C"]


class FusedRun(eqx.Module):
    states: FusedState  # [R, C] state rows; caches as the moves left them (the next run refreshes)
    state_of_rung: Int[Array, "R C"]
    samples: FusedSamples
    stats: FusedStats


def _step_draws(key, move_key, config: FusedConfig, num_chains: int, rows=None):
    """What one step draws before it moves: the move type (shared by every chain) and
    each chain's draw and acceptance keys ``[N, 2]``; with ``rows = (ids, total)`` the
    chains are rows ``ids`` of a batch of ``total``, and get what those rows get there."""
    probs = np.asarray(config.move_probs) / sum(config.move_probs)
    move = jax.random.choice(move_key, NUM_MOVES, p=jnp.asarray(probs))
    if rows is None:
        keys = jax.random.split(key, (num_chains, 2))
    else:
        keys = jax.random.split(key, (rows[1], 2))[rows[0]]
    return move, keys


def _step(move, keys, states: FusedState, problem, betas, config: FusedConfig):
    """One move of type ``move`` for a flat batch of chains, chain ``n`` drawing from
    ``keys[n, 0]`` and accepting with ``keys[n, 1]`` (``_step_draws``)."""
    draw_keys, accept_keys = keys[:, 0], keys[:, 1]

    def draw(fn):
        return lambda: jax.vmap(lambda k, s: fn(k, s, problem, config))(draw_keys, states)

    def evaluate(fn):
        return lambda drafts: jax.vmap(lambda k, s, b, d: fn(k, s, problem, b, config, d))(accept_keys, states, betas,
                                                                                            drafts)

    # The draws, then the evaluation of the move's kind: the leg evaluation, the
    # costliest, is compiled once for the five moves that share it.
    at_draw, at_kind, draws, evaluations = bb.switched_moves(move, config.move_probs, DRAWS, MOVE_KINDS, EVALUATIONS)
    drafts = jax.lax.switch(at_draw, [draw(fn) for fn in draws])
    verdicts, info = jax.lax.switch(at_kind, [evaluate(fn) for fn in evaluations], drafts)
    return apply_verdicts(states, verdicts), info


def fused_step(key: PRNGKeyArray, states: FusedState, problem: FusedProblem, betas: Float[Array, " N"],
               config: FusedConfig = FusedConfig()) -> tuple[FusedState, bb.MoveInfo]:
    """One move of a flat batch of ``N`` chains, each at its own ``betas`` (the kernel
    the tempered driver scans; the caches are not refreshed here)."""
    k_step, k_move = jax.random.split(key)
    config = config.for_model(problem.model)
    return _step(*_step_draws(k_step, k_move, config, betas.shape[0]), states, problem, betas, config)


def _run(key, problem: FusedProblem, states: FusedState, ladder, num_samples: int, thin: int, swap_every: int,
         config: FusedConfig, first_ladder=None, num_ladders: int | None = None, group: int | None = None):
    R, C = ladder.shape[0], states.log_joint.shape[0] // ladder.shape[0]
    N = R * C
    labels = jnp.broadcast_to(jnp.arange(R)[:, None], (R, C)).astype(jnp.int32)
    # A block of a job's ladders draws what those ladders draw in a run of all of them.
    rows = columns = None
    if num_ladders is not None:
        global_rows = jnp.arange(R)[:, None] * num_ladders + first_ladder + jnp.arange(C)[None]
        rows, columns = (global_rows.reshape(N), R * num_ladders), (first_ladder, num_ladders)
    flat_refresh = jax.vmap(lambda s: refresh(problem, s, config))

    def step_draws(k):  # step t's draws from its key
        k_step, k_move, k_swap = jax.random.split(k, 3)
        return *_step_draws(k_step, k_move, config, N, rows), k_swap

    # The swaps come every swap_every steps: where those divide a record, a record's
    # steps run in groups that end with one, and the rungs' temperatures are read once
    # per group (the same numbers as a swap check after every step, with fewer small
    # kernels a step on a GPU); otherwise every step is a group of one (``group``
    # chooses, for the tests).
    group = (swap_every if thin % swap_every == 0 else 1) if group is None else group
    if thin % group or swap_every % group:
        raise ValueError(f"group: {group} steps must divide thin ({thin}) and swap_every ({swap_every})")

    def moves(carry, inputs):  # one step of a group: the chains' move, no swap
        states, stats, betas, cold = carry
        states, info = _step(*inputs, states, problem, betas, config)
        one_hot = jax.nn.one_hot(info.move, NUM_MOVES)
        # Two sums over the chains of one shape, which XLA may fuse (a per-rung count, of
        # another shape, may have cost a GPU kernel a step: benchmarks/NOTES.md).
        stats = FusedStats(stats.proposed + jnp.sum(one_hot, 0), stats.valid + jnp.sum(one_hot * info.valid[:, None], 0),
                           stats.accepted + jnp.sum(one_hot * info.accepted[:, None], 0),
                           stats.overflow + jnp.sum(info.overflow), stats.overflow_beta1 + jnp.sum(info.overflow & cold),
                           stats.swap_accepts, stats.swap_attempts)
        return (states, stats, betas, cold), None

    def inner(carry, inputs):  # a group of steps, then the swap check of its last step
        states, labels, stats, t = carry
        move, keys, k_swap = inputs
        rungs = rung_of_state(labels).reshape(N)
        betas = ladder[rungs].astype(states.log_joint.dtype)
        (states, stats, _, _), _ = jax.lax.scan(moves, (states, stats, betas, rungs == 0), (move, keys))
        last = t + group - 1
        due_swap = (last % swap_every) == swap_every - 1
        new_labels, acc, att = swap_rungs(k_swap[-1], states.log_joint.reshape(R, C), labels, ladder,
                                          (last // swap_every) % 2, columns)
        labels = jnp.where(due_swap, new_labels, labels)
        stats = eqx.tree_at(lambda z: (z.swap_accepts, z.swap_attempts), stats,
                            (stats.swap_accepts + jnp.where(due_swap, jnp.sum(acc, -1), 0),
                             stats.swap_attempts + jnp.where(due_swap, att * C, 0)))
        return (states, labels, stats, t + group), None

    # The exact refresh runs between records, where steps t - thin .. t - 1 crossed a
    # multiple of refresh_every: a cond inside every step would pass the caches, O(S)
    # per chain, through its outputs at each step.
    caches = lambda s: (s.cause_sums, s.leg_linked, s.log_joint)

    def outer(carry, k):
        # A record's steps draw their moves and keys at once, batched: on a GPU a step
        # is a chain of small kernels, and these are as many again (the same numbers).
        draws = jax.vmap(step_draws)(jax.random.split(k, thin))
        carry, _ = jax.lax.scan(inner, carry, jax.tree.map(lambda x: x.reshape((-1, group) + x.shape[1:]), draws))
        states, labels, stats, t = carry
        due = (t // config.refresh_every) > ((t - thin) // config.refresh_every)
        states = eqx.tree_at(caches, states, jax.lax.cond(due, lambda: caches(flat_refresh(states)),
                                                          lambda: caches(states)))
        carry = (states, labels, stats, t)
        rows = labels[0] * C + jnp.arange(C)  # the flat state rows at beta = 1, one per column
        pick = lambda x: x[rows]
        b = states.board
        in_rung = lambda x: x.reshape(R, C)[labels, jnp.arange(C)[None]]
        sample = FusedSamples(pick(b.table_pose), pick(b.table_active), pick(b.table_size), pick(b.leg_pose),
                              pick(b.leg_width), pick(b.leg_parent),
                              pick(b.leg_corner), pick(b.leg_active), in_rung(states.log_joint),
                              in_rung(jnp.sum(b.table_active, -1)), in_rung(jnp.sum(b.leg_active, -1)),
                              in_rung(jnp.sum(states.wall_active, -1)))
        return carry, sample

    zeros = jnp.zeros(NUM_MOVES)
    stats = FusedStats(zeros, zeros, zeros, jnp.zeros(()), jnp.zeros(()), jnp.zeros(max(R - 1, 0)),
                       jnp.zeros(max(R - 1, 0)))
    # States from another run (or another round's data) are re-evaluated against this
    # run's data first. The final states are not: their caches carry the moves' exact
    # changes since this refresh (and the periodic ones), and the next run refreshes
    # them anyway (on a CPU a refresh of every shapelet costs a third of an
    # exploration update).
    carry = (flat_refresh(states), labels, stats, jnp.int32(0))
    carry, samples = jax.lax.scan(outer, carry, jax.random.split(key, num_samples))
    states, labels, stats, _ = carry
    return FusedRun(states, labels, samples, stats)


run_jit = exported_jit(_run, name="run_fused")


_init_fused_jit = exported_jit(init_fused)


def initial_states(problem: FusedProblem, arena: ArenaBoard, num_rungs: int, num_chains: int,
                   config: FusedConfig) -> FusedState:
    """``num_rungs * num_chains`` chains at ``arena`` (state rows rung-major)."""
    return _broadcast_states(_init_fused_jit(problem, arena, config), num_rungs * num_chains)


# The small steps between rounds compiled, one program each: op by op, each leaf's
# operation compiled on its own in every process (about 2 s of a second map's start).
_broadcast_states = jax.jit(lambda state, n: jax.tree.map(lambda x: jnp.broadcast_to(x, (n,) + x.shape), state),
                            static_argnums=1)


@jax.jit
def _rung_major(states: FusedState, state_of_rung) -> FusedState:
    C = state_of_rung.shape[1]
    rows = (state_of_rung * C + jnp.arange(C)[None]).reshape(-1)
    return jax.tree.map(lambda x: x[rows], states)


def rung_ordered_states(run: FusedRun) -> FusedState:
    """The run's final states with row ``r * C + c`` holding rung ``r`` of ladder ``c``:
    the order ``run_fused`` reads, so that a continued run keeps every state at its
    rung (restarting from ``run.states`` would reset the swaps' permutation). On the
    device, one program: no wait for the run to end."""
    return _rung_major(run.states, jnp.asarray(run.state_of_rung))


def concatenate_runs(first: FusedRun, second: FusedRun) -> FusedRun:
    """One run from ``first`` and its continuation ``second`` (started from
    ``rung_ordered_states(first)``): samples end to end, counts summed, as NumPy
    arrays (on the device every round's new length would compile a program anew)."""
    samples = jax.tree.map(lambda a, b: np.concatenate([np.asarray(a), np.asarray(b)], 0), first.samples,
                           second.samples)
    stats = jax.tree.map(lambda a, b: np.asarray(a) + np.asarray(b), first.stats, second.stats)
    return FusedRun(second.states, second.state_of_rung, samples, stats)


def run_fused(key: PRNGKeyArray, problem: FusedProblem, states: FusedState, ladder: Float[Array, " R"],
              num_samples: int, thin: int, swap_every: int = 10, config: FusedConfig = FusedConfig(),
              first_ladder: int = 0, num_ladders: int | None = None) -> FusedRun:
    """Parallel tempering of the arena board from ``states`` (``R * C`` rows, as
    ``initial_states`` or a previous run's ``states`` give): ``num_samples * thin``
    steps, recording the beta = 1 chains every ``thin`` steps. With ``num_ladders``
    the ``C`` ladders are ladders ``first_ladder ..`` of a run of ``num_ladders``, and
    each draws what it draws there: the processes of a job run blocks of one run's
    ladders (ladders never interact, and every step's move type is drawn from ``key``
    alone). The blocks take the same moves; their floats may differ from the whole
    run's in the last bits (another batch width, another order of summation)."""
    ladder = jnp.asarray(ladder)
    host = np.asarray(ladder)
    if host.ndim != 1 or host.shape[0] < 1 or not np.all((host > 0) & (host <= 1)):
        raise ValueError("ladder must be a non-empty 1-D array of inverse temperatures in (0, 1]")
    n = states.log_joint.shape[0]
    if n % ladder.shape[0]:
        raise ValueError(f"states: {n} rows do not split into {ladder.shape[0]} rungs")
    for name, value in (("num_samples", num_samples), ("thin", thin), ("swap_every", swap_every)):
        if isinstance(value, bool) or int(value) != value or int(value) < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if num_ladders is not None and not (isinstance(num_ladders, int) and 0 <= first_ladder
                                        and first_ladder + n // ladder.shape[0] <= num_ladders):
        raise ValueError(f"first_ladder {first_ladder} and num_ladders {num_ladders}: the states' "
                         f"{n // ladder.shape[0]} ladders must be a block of the run's")
    config = config.for_model(problem.model)
    block = {} if num_ladders is None else dict(first_ladder=jnp.int32(first_ladder), num_ladders=num_ladders)
    return run_jit(key, problem, states, ladder, int(num_samples), int(thin), int(swap_every), config, **block)
