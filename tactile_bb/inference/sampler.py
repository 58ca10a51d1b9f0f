"""Drivers of the blackboard sampler: many chains at once, annealed or tempered.

One compiled call per run: ``lax.scan`` over steps, ``vmap`` over chains (and rungs).
The move type of a step is drawn from a key shared by all chains, so ``lax.switch``
runs one kernel for the whole batch instead of every branch under ``vmap``. Each
kernel keeps the target alone, so the chains' states stay exact given the shared
sequence of move types. The direction of a birth/death pair is drawn per chain: a
shared one would not (a birth alone does not keep the target), so the kernels select
a pair's inputs by it instead of branching.
"""

from __future__ import annotations

import collections

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Float, Int, Key, PRNGKeyArray

from tactile_bb.exported import exported_jit
from tactile_bb.inference import blackboard as bb
from tactile_bb.inference import moves
from tactile_bb.inference.diagnostics import acceptance_rates
from tactile_bb.inference.tempering import TemperedTrace, tempered_carry, tempered_steps
from tactile_bb.models import Board, canonical_board, validate_board, validate_shapelets
from tactile_bb.parallel import pad_batch, shard_batch, split_axis


class MoveStats(eqx.Module):
    """Proposal and acceptance counts per move type (summed over chains and steps)."""

    proposed: Float[Array, "... 6"]
    valid: Float[Array, "... 6"]
    accepted: Float[Array, "... 6"]
    overflow: Float[Array, "..."]

    def acceptance(self) -> dict[str, float]:
        """Accepted / valid proposals per move name."""
        return acceptance_rates(self.accepted, self.valid, bb.MOVES)


class RunResult(eqx.Module):
    """Final chain states, per-step traces and move statistics of a run."""

    states: bb.ChainState
    log_joint_trace: Float[Array, "T ..."]
    num_tables_trace: Int[Array, "T ..."]
    stats: MoveStats
    tempered: TemperedTrace | None = None
    state_of_rung: Int[Array, "R C"] | None = None

    @property
    def map_index(self) -> Int[Array, ""]:
        """Flat index of the chain whose MAP log-joint is highest."""
        return jnp.argmax(self.states.map_log_joint.reshape(-1))

    def map_board(self) -> Board:
        """The overall MAP board (highest log-joint seen by any chain)."""
        flat = jax.tree.map(lambda x: x.reshape((-1,) + x.shape[self.states.map_log_joint.ndim:]), self.states.map_board)
        return jax.tree.map(lambda x: x[self.map_index], flat)


def sanitise(board: Board) -> Board:
    """Point legs whose parent slot is inactive at the null cause."""
    stale = (board.leg_parent >= 0) & ~board.table_active[jnp.clip(board.leg_parent, 0)]
    return eqx.tree_at(lambda b: (b.leg_parent, b.leg_corner), board,
                       (jnp.where(stale, -1, board.leg_parent), jnp.where(stale, -1, board.leg_corner)))


def _over_chains(fn, chain_axes: int):
    """``fn`` vmapped over ``chain_axes`` leading axes."""
    for _ in range(chain_axes):
        fn = jax.vmap(fn)
    return fn


def blackboard_step(key: PRNGKeyArray, states: bb.ChainState, problem: bb.Problem, betas, config: bb.SamplerConfig,
                    chain_axes: int = 1, move_key: PRNGKeyArray | None = None):
    """One move for every chain; ``states`` and ``betas`` carry ``chain_axes`` leading axes.

    The move type comes from ``move_key`` (default: from ``key``). Batched runs must
    pass a key shared by the whole batch: a move type that differs across a ``vmap``
    turns ``lax.switch`` into every kernel at once."""
    k_move, k_chains = jax.random.split(key)
    k_move = k_move if move_key is None else move_key
    probs = jnp.asarray(config.move_probs) / sum(config.move_probs)
    move = jax.random.choice(k_move, bb.NUM_MOVES, p=probs)
    batch_shape = betas.shape
    keys = jax.random.split(k_chains, batch_shape + (2,))
    lead = (slice(None),) * len(batch_shape)  # typed or raw keys alike
    draw_keys, accept_keys = keys[lead + (0,)], keys[lead + (1,)]

    batched = lambda fn: _over_chains(fn, chain_axes)

    def draw(fn):
        return lambda: batched(lambda k, s: fn(k, s, problem, config))(draw_keys, states)

    def evaluate(fn):
        return lambda drafts: batched(lambda k, s, b, d: fn(k, s, problem, b, config, d))(accept_keys, states, betas,
                                                                                           drafts)

    # Two switches on the batch's shared move: the draws, then the evaluation of the
    # move's kind (each compiled once, however many moves share it; moves of weight 0
    # not at all). They return verdicts (a few rows per chain), applied to the boards
    # outside, in place.
    at_draw, at_kind, draws, evaluations = bb.switched_moves(move, config.move_probs, moves.DRAWS, moves.MOVE_KINDS,
                                                             moves.EVALUATIONS)
    drafts = jax.lax.switch(at_draw, [draw(fn) for fn in draws])
    verdicts, info = jax.lax.switch(at_kind, [evaluate(fn) for fn in evaluations], drafts)
    states = batched(bb.apply_verdict)(states, verdicts)
    return bb.track_map(states), info


def _maintain(t, states, problem, config, chain_axes):
    """Periodic exact refresh of the caches (and the paper's pruning)."""
    due = (t % config.refresh_every) == config.refresh_every - 1
    if config.prune:  # pruning rewrites boards
        prune = _over_chains(lambda x: bb.prune_and_refresh(problem, x, config), chain_axes)
        return jax.lax.cond(due, prune, lambda s: s, states)

    # Only the caches go through the cond: a branch passing whole boards through copies them.
    def fresh(state):
        state = bb.refresh(problem, state)
        return state.cause_sums, state.log_joint

    sums, lj = jax.lax.cond(due, lambda: _over_chains(fresh, chain_axes)(states),
                            lambda: (states.cause_sums, states.log_joint))
    return eqx.tree_at(lambda s: (s.cause_sums, s.log_joint), states, (sums, lj))


def _accumulate(stats: MoveStats, info: bb.MoveInfo) -> MoveStats:
    one_hot = jax.nn.one_hot(info.move, bb.NUM_MOVES)  # [..., 6]
    reduce = lambda x: jnp.sum(x.reshape(-1, bb.NUM_MOVES), 0)
    return MoveStats(
        stats.proposed + reduce(one_hot),
        stats.valid + reduce(one_hot * info.valid[..., None]),
        stats.accepted + reduce(one_hot * info.accepted[..., None]),
        stats.overflow + jnp.sum(info.overflow),
    )


def _empty_stats():
    return MoveStats(jnp.zeros(bb.NUM_MOVES), jnp.zeros(bb.NUM_MOVES), jnp.zeros(bb.NUM_MOVES), jnp.zeros(()))


def init_states(problem: bb.Problem, board: Board, batch_shape: tuple[int, ...], config: bb.SamplerConfig) -> bb.ChainState:
    """Chains ``batch_shape`` all started at ``board`` (its headings taken to their
    fundamental domains, unless the problem's poses are a candidate set)."""
    board = sanitise(board)
    if problem.leg_candidates is None and problem.table_candidates is None:
        board = canonical_board(board)
    state = bb.init_state(problem, board, config)
    return jax.tree.map(lambda x: jnp.broadcast_to(x, batch_shape + x.shape), state)


TRACE_COUNTS: collections.Counter = collections.Counter()  # how often each driver was traced


def _anneal(key, problem, board, schedule, num_chains: int, config, record_trace: bool = True, move_key=None,
            num_steps=None):
    """``num_steps`` (traced): run only the schedule's first steps, the rest being padding
    (the keys of step t do not depend on the schedule's length, so a padded run is the
    unpadded one)."""
    TRACE_COUNTS["anneal"] += 1
    states = init_states(problem, board, (num_chains,), config)
    T = schedule.shape[0]
    move_keys = jax.random.split(jax.random.fold_in(key, 1) if move_key is None else move_key, T)

    def record(states):
        return (states.log_joint, states.board.num_tables) if record_trace else None

    def step(carry, inputs):
        states, stats = carry
        t, beta, k, k_move = inputs
        betas = jnp.full((num_chains,), beta, states.log_joint.dtype)
        states, info = blackboard_step(k, states, problem, betas, config, move_key=k_move)
        states = _maintain(t, states, problem, config, 1)
        return (states, _accumulate(stats, info)), record(states)

    def body(carry, inputs):
        if num_steps is None:
            return step(carry, inputs)
        # A padding step passes the chains through; its trace entries are dropped later.
        skip = lambda carry, inputs: (carry, record(carry[0]))
        return jax.lax.cond(inputs[0] < num_steps, step, skip, carry, inputs)

    (states, stats), traces = jax.lax.scan(
        body, (states, _empty_stats()), (jnp.arange(T), schedule, jax.random.split(key, T), move_keys))
    lj, nt = traces if record_trace else (jnp.zeros((0, num_chains)), jnp.zeros((0, num_chains), jnp.int32))
    # A final refresh makes the reported log-joints exact.
    states = jax.vmap(lambda s: bb.refresh(problem, s))(states)
    return RunResult(states, lj, nt, stats)


def schedule_bucket(num_steps: int) -> int:
    """The padded length ``anneal`` compiles for: a power of two, at least 1024, so that
    schedules of other lengths reuse one compiled program."""
    return 1 << max(10, (int(num_steps) - 1).bit_length())


anneal_jit = exported_jit(_anneal, name="anneal")


@exported_jit
def anneal_many_jit(keys, params, shapelets, domains, board, schedule, num_chains: int, config, record_trace: bool = False):
    """``_anneal`` vmapped over a batch of independent problems (poses, seeds)."""
    def one(k, sh, dom, move_key):
        return _anneal(k, bb.Problem(params, sh, dom), board, schedule, num_chains, config, record_trace, move_key)

    # One move sequence for the whole batch keeps lax.switch to a single kernel per step.
    shared = jax.random.fold_in(keys[0], 7)
    return jax.vmap(one, in_axes=(0, 0, 0, None))(keys, shapelets, domains, shared)


def _check_num_chains(num_chains) -> int:
    if isinstance(num_chains, bool) or int(num_chains) != num_chains or int(num_chains) < 1:
        raise ValueError(f"num_chains must be an integer >= 1, got {num_chains!r}")
    return int(num_chains)


def _check_schedule(schedule, name: str = "schedule") -> Float[Array, " T"]:
    """A 1-D array of finite positive inverse temperatures (traced values pass)."""
    if isinstance(schedule, jax.core.Tracer):
        return schedule
    values = np.asarray(schedule, dtype=float)
    if values.ndim != 1 or values.size == 0 or not np.all(np.isfinite(values) & (values > 0)):
        raise ValueError(f"{name} must be a non-empty 1-D array of finite positive inverse temperatures")
    return jnp.asarray(schedule)


def _check_domains(domains, name: str = "domain") -> None:
    """Boxes ``(xmin, xmax, ymin, ymax)`` (any leading shape), finite and non-empty
    (traced values pass, as in ``validate_board``)."""
    if isinstance(domains, jax.core.Tracer):
        return
    d = np.asarray(domains, dtype=float)
    if d.shape[-1:] != (4,):
        raise ValueError(f"{name} must have a last axis of 4 (xmin, xmax, ymin, ymax), got shape {d.shape}")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"{name} must be finite")
    bad = ~((d[..., 0] < d[..., 1]) & (d[..., 2] < d[..., 3]))
    if np.any(bad):
        where = np.argwhere(bad)[0].tolist() if bad.ndim else []
        raise ValueError(f"{name}{where if where else ''} must have xmin < xmax and ymin < ymax, got {d[tuple(where)].tolist()}")


def _check(problem: bb.Problem, board: Board, num_chains: int):
    validate_board(board)
    validate_shapelets(problem.shapelets)
    _check_domains(problem.domain, "problem.domain")
    _check_num_chains(num_chains)
    if board.table_pose.ndim != 2:
        raise ValueError(f"board must be a single board (no batch axes), got table_pose shape {board.table_pose.shape}")


def anneal(key: PRNGKeyArray, problem: bb.Problem, board: Board, schedule: Float[Array, " T"], num_chains: int,
           config: bb.SamplerConfig = bb.SamplerConfig()) -> RunResult:
    """Annealed blackboard sampling: ``num_chains`` chains from ``board`` through the
    inverse temperatures ``schedule`` (one move per chain per step). Compiled for
    ``schedule_bucket(T)`` steps, so schedules of lengths in one bucket share a program."""
    _check(problem, board, num_chains)
    schedule = _check_schedule(schedule)
    num_steps = schedule.shape[0]
    # Padded to a bucket: a new schedule length is not a new compilation.
    pad = (0, schedule_bucket(num_steps) - num_steps)
    padded = (jnp.pad(schedule, pad, constant_values=1.0) if isinstance(schedule, jax.core.Tracer)
              else jnp.asarray(np.pad(np.asarray(schedule), pad, constant_values=1.0)))
    result = anneal_jit(key, problem, board, padded, int(num_chains), config, num_steps=jnp.int32(num_steps))
    return eqx.tree_at(lambda r: (r.log_joint_trace, r.num_tables_trace), result,
                       (result.log_joint_trace[:num_steps], result.num_tables_trace[:num_steps]))


def _tempered_step(problem, config):
    """The tempered run's step over ``(states [R, C], t)`` with the cache refresh on its
    schedule, and its untempered log-density."""
    def step(k, states_t, betas):
        states, t = states_t
        states, info = blackboard_step(k, states, problem, betas, config, chain_axes=2)
        return (_maintain(t, states, problem, config, 2), t + 1), info

    return step, lambda st: st[0].log_joint


def _start_carry(problem, board, ladder, num_chains: int, config):
    """The tempering driver's carry: every chain ``[R, C]`` at ``board``, at its own rung."""
    states = init_states(problem, board, (ladder.shape[0], num_chains), config)
    return tempered_carry((states, jnp.int32(0)), ladder, num_chains)


def _segment_steps(carry, keys, first_step, problem, ladder, swap_every: int, config):
    """``len(keys)`` steps of a tempered run from ``carry``, the ladders split over the
    devices (swaps stay within a ladder, so no collective is needed; a carry resumed
    from the host is split again)."""
    step, log_target = _tempered_step(problem, config)
    carry = split_axis(carry, 1, carry[1].shape[1])
    carry, (infos, energies, _) = tempered_steps(carry, keys, first_step, step, log_target, ladder, swap_every)
    return carry, infos, energies


def _tempered_result(problem, carry, infos, energies) -> RunResult:
    (states, _), labels, accepts, attempts = carry
    # A final refresh makes the reported log-joints exact.
    states = jax.vmap(jax.vmap(lambda s: bb.refresh(problem, s)))(states)
    num_tables = jnp.zeros((energies.shape[0], 0), jnp.int32)  # not recorded for tempered runs
    trace = TemperedTrace(energies, accepts, attempts, None)
    return RunResult(states, energies, num_tables, _accumulate(_empty_stats(), infos), trace, labels)


def _tempered(key, problem, board, ladder, num_chains: int, num_steps: int, swap_every: int, config):
    TRACE_COUNTS["tempered"] += 1
    carry, infos, energies = _segment_steps(_start_carry(problem, board, ladder, num_chains, config),
                                            jax.random.split(key, num_steps), jnp.int32(0), problem, ladder,
                                            swap_every, config)
    return _tempered_result(problem, carry, infos, energies)


_tempered_start = exported_jit(_start_carry, name="tempered_start")
_tempered_segment = exported_jit(_segment_steps, name="tempered_segment")  # one compiled program for every segment of a length
_tempered_result_jit = exported_jit(_tempered_result, name="tempered_result")
# Every leaf of a segment's records written into the run's, at the segment's first step.
_place_records = jax.jit(lambda full, part, at: jax.tree.map(
    lambda f, p: jax.lax.dynamic_update_slice_in_dim(f, p, at, 0), full, part))


def _checkpointed_tempering(key, problem, board, ladder, num_chains: int, num_steps: int, swap_every: int, config,
                            folder, every: int, resume: bool) -> RunResult:
    """``_tempered`` in segments of ``every`` steps, the full state (chains, rung
    labels, swap counts and every step's record so far) saved to ``folder`` after each;
    with ``resume`` it goes on from the checkpoint there, bit for bit."""
    from tactile_bb.checkpoint import Checkpoint, digest_of

    keys = jax.random.split(key, num_steps)
    key_data = jax.random.key_data(key) if jnp.issubdtype(key.dtype, jax.dtypes.prng_key) else key
    digest = digest_of("parallel tempering", key_data, jax.tree.leaves(problem), jax.tree.leaves(board),
                       np.asarray(ladder), [str(jax.tree.structure(problem)), str(jax.tree.structure(board)),
                                            repr(config)], int(num_chains), int(num_steps), int(swap_every), int(every))
    saved = Checkpoint(folder, "tempering", digest)
    carry = _tempered_start(problem, board, ladder, num_chains, config)
    # Every step's record preallocated: the checkpoint's shapes do not depend on its progress.
    _, infos, energies = eqx.filter_eval_shape(_segment_steps, carry, keys[:1], jnp.int32(0), problem, ladder,
                                               swap_every, config)
    records = jax.tree.map(lambda x: jnp.zeros((num_steps,) + x.shape[1:], x.dtype), (infos, energies))
    done = 0
    loaded = saved.load((carry, records)) if resume else None
    if loaded is not None:
        (carry, records), done = loaded
    while done < num_steps:
        n = min(every, num_steps - done)
        carry, infos, energies = _tempered_segment(carry, keys[done:done + n], jnp.int32(done), problem, ladder,
                                                   swap_every, config)
        records = _place_records(records, (infos, energies), done)
        done += n
        saved.save((carry, records), done)
    return _tempered_result_jit(problem, carry, *records)


tempered_jit = exported_jit(_tempered, name="tempered")


def anneal_many(keys: Key[Array, " B"], params, shapelets, domains: Float[Array, "B 4"], board: Board,
                schedule: Float[Array, " T"], num_chains: int, config: bb.SamplerConfig = bb.SamplerConfig(),
                record_trace: bool = False) -> RunResult:
    """Independent annealed runs for a batch of problems sharing ``params``: one per
    entry of ``keys``, of the shapelet queues ``shapelets [B, S]`` and of ``domains``;
    all in one compiled call. Results carry a leading batch axis."""
    validate_board(board)
    if board.table_pose.ndim != 2:
        raise ValueError(f"board must be a single board (no batch axes), got table_pose shape {board.table_pose.shape}")
    if keys.ndim != 1:
        raise ValueError(f"keys must be a 1-D batch of keys, got shape {keys.shape}")
    batch = shapelets.xy.shape[:-2]
    if batch != keys.shape or domains.shape != keys.shape + (4,):
        raise ValueError(f"shapelets batch {batch} and domains {domains.shape} must match keys {keys.shape}")
    validate_shapelets(shapelets)
    _check_domains(domains, "domains")
    num_chains = _check_num_chains(num_chains)
    schedule = _check_schedule(schedule)
    # Padded so that every device takes a share (the shared move key comes from keys[0],
    # so padding at the end changes no problem's chain), then the padding is dropped.
    size = keys.shape[0]
    keys, shapelets, domains = shard_batch(pad_batch((keys, shapelets, domains), size))
    result = anneal_many_jit(keys, params, shapelets, domains, board, schedule, num_chains, config, record_trace)
    return jax.tree.map(lambda x: x[:size], result) if keys.shape[0] != size else result


def parallel_tempering(key: PRNGKeyArray, problem: bb.Problem, board: Board, ladder: Float[Array, " R"],
                       num_chains: int, num_steps: int, swap_every: int = 10,
                       config: bb.SamplerConfig = bb.SamplerConfig(), checkpoint=None, checkpoint_every: int = 1000,
                       resume: bool = False) -> RunResult:
    """Replica exchange over ``ladder`` (inverse temperatures, first = 1) with
    ``num_chains`` independent ladders; neighbours swap every ``swap_every`` steps,
    even and odd pairs alternating. ``log_joint_trace`` is ``[T, R, C]`` in rung order.

    With a ``checkpoint`` folder the run's full state is saved there every
    ``checkpoint_every`` steps (``tactile_bb.checkpoint``); with ``resume`` a run of
    the same arguments goes on from it and ends with the uninterrupted run's result,
    bit for bit. A checkpoint of other arguments, or a corrupt one, is refused with a
    ``CheckpointError`` naming it; without ``resume`` a run starts afresh and replaces it."""
    _check(problem, board, num_chains)
    ladder = _check_schedule(ladder, "ladder")
    if not bool(np.all(np.asarray(ladder) <= 1)):
        raise ValueError("ladder must be a 1-D array of inverse temperatures in (0, 1]")
    for name, value in (("num_steps", num_steps), ("swap_every", swap_every), ("checkpoint_every", checkpoint_every)):
        if isinstance(value, bool) or int(value) != value or int(value) < 1:
            raise ValueError(f"{name} must be an integer >= 1, got {value!r}")
    if checkpoint is None:
        if resume:
            raise ValueError("resume needs a checkpoint folder")
        return tempered_jit(key, problem, board, ladder, int(num_chains), int(num_steps), int(swap_every), config)
    return _checkpointed_tempering(key, problem, board, ladder, int(num_chains), int(num_steps), int(swap_every),
                                   config, checkpoint, int(checkpoint_every), bool(resume))
