"""Temperature machinery over any log-density: annealing schedules and replica exchange.

Parallel tempering swaps *rung labels*, never states: ``state_of_rung[r, c]`` names
the state row that sits at rung ``r`` in column ``c`` (columns are independent
ladders), so boards never move in memory. Neighbour pairs alternate even/odd, the
non-reversible scheme that mixes faster than random pair choice.
"""

from __future__ import annotations

from collections.abc import Callable

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, Bool, Float, Int, Key, PRNGKeyArray

from tactile_bb.arrays import device_array


def paper_schedule(steps_per_level: int, t_start: float = 7.5, t_step: float = 0.5, t_end: float = 1.0,
                   hold_levels: int = 0) -> Float[Array, " T"]:
    """Inverse temperatures per step for the paper's schedule T_t = t_start - t_step*t,
    down to ``t_end`` (MODEL.md section 5 reading); ``hold_levels`` extra levels at
    ``t_start`` first (the exploration run holds beta = 1/7.5)."""
    if steps_per_level < 1:
        raise ValueError(f"steps_per_level must be >= 1, got {steps_per_level}")
    if not (t_start >= t_end > 0 and t_step > 0):
        raise ValueError(f"need t_start >= t_end > 0 and t_step > 0, got {(t_start, t_step, t_end)}")
    levels = np.arange(t_start, t_end - 1e-9, -t_step)
    if levels[-1] > t_end + 1e-9:
        levels = np.append(levels, t_end)
    levels = np.concatenate([np.full(hold_levels, t_start), levels])
    return device_array(np.repeat(1.0 / levels, steps_per_level))


def geometric_ladder(num_rungs: int, beta_min: float) -> Float[Array, " R"]:
    """``num_rungs`` inverse temperatures from 1 down to ``beta_min``, geometrically spaced."""
    if num_rungs < 1:
        raise ValueError(f"num_rungs must be >= 1, got {num_rungs}")
    if not 0 < beta_min <= 1:
        raise ValueError(f"beta_min must lie in (0, 1], got {beta_min}")
    return device_array(np.geomspace(1.0, beta_min, num_rungs) if num_rungs > 1 else np.ones(1))


def rung_of_state(state_of_rung: Int[Array, "R C"]) -> Int[Array, "R C"]:
    """Inverse permutation per column: which rung each state row sits on."""
    R = state_of_rung.shape[0]
    cols = jnp.broadcast_to(jnp.arange(state_of_rung.shape[1]), state_of_rung.shape)
    return jnp.zeros_like(state_of_rung).at[state_of_rung, cols].set(jnp.broadcast_to(jnp.arange(R, dtype=state_of_rung.dtype)[:, None], state_of_rung.shape))


def swap_rungs(
    key: PRNGKeyArray,
    log_target: Float[Array, "R C"],
    state_of_rung: Int[Array, "R C"],
    ladder: Float[Array, " R"],
    parity: Int[Array, ""],
    columns: tuple[Int[Array, ""], int] | None = None,
) -> tuple[Int[Array, "R C"], Bool[Array, "R-1 C"], Bool[Array, " R-1"]]:
    """One replica-exchange round between neighbours ``(a, a+1)`` with ``a % 2 == parity``.

    ``log_target`` holds each *state row*'s untempered log-density. Returns the new
    labels, which pairs accepted, and which pairs were attempted this round. With
    ``columns = (first, total)`` the ``C`` ladders are ladders ``first .. first + C - 1``
    of ``total``, and draw the random numbers those ladders draw in a run of all
    ``total`` (a process running a block of a job's ladders).
    """
    R = ladder.shape[0]
    if R < 2:
        return state_of_rung, jnp.zeros((0,) + state_of_rung.shape[1:], bool), jnp.zeros(0, bool)
    cols = jnp.arange(state_of_rung.shape[1])
    at_rung = log_target[state_of_rung, cols[None]]  # [R, C] energy of the state at each rung
    lower = jnp.arange(R - 1)
    attempted = (lower % 2) == parity
    log_ratio = (ladder[:-1, None] - ladder[1:, None]) * (at_rung[1:] - at_rung[:-1])
    if columns is None:
        u = jax.random.uniform(key, log_ratio.shape)
    else:
        first, total = columns
        u = jax.lax.dynamic_slice_in_dim(jax.random.uniform(key, (R - 1, total)), first, log_ratio.shape[1], 1)
    accept = attempted[:, None] & (jnp.log(u) < log_ratio)
    up = jnp.concatenate([accept, jnp.zeros((1,) + accept.shape[1:], bool)])  # rung r swaps with r+1
    down = jnp.concatenate([jnp.zeros((1,) + accept.shape[1:], bool), accept])  # rung r swaps with r-1
    shifted_up = jnp.concatenate([state_of_rung[1:], state_of_rung[-1:]])
    shifted_down = jnp.concatenate([state_of_rung[:1], state_of_rung[:-1]])
    new = jnp.where(up, shifted_up, jnp.where(down, shifted_down, state_of_rung))
    return new, accept, attempted


class TemperedTrace(eqx.Module):
    """Per-step records of a tempered run (rung order)."""

    log_target: Float[Array, "T R C"]
    swap_accepts: Float[Array, " R-1"]
    swap_attempts: Float[Array, " R-1"]
    recorded: object = None  # record(states) per step, in rung order, when asked for


def tempered_carry(states, ladder: Float[Array, " R"], num_chains: int):
    """The driver's carry at the start of a run: ``(states, state_of_rung, accepts,
    attempts)``, every state at its own rung and no swap tried yet."""
    R, C = ladder.shape[0], num_chains
    state_of_rung = jnp.broadcast_to(jnp.arange(R)[:, None], (R, C)).astype(jnp.int32)
    zeros = jnp.zeros(max(R - 1, 0))
    return states, state_of_rung, zeros, zeros


def tempered_steps(carry, keys: Key[Array, " T"], first_step, step: Callable, log_target: Callable,
                   ladder: Float[Array, " R"], swap_every: int = 1, record: Callable | None = None):
    """Advance a ``tempered_carry`` by one step per key, the steps numbered from
    ``first_step`` (traced: segments of a run share one compiled body, and a run cut
    into segments takes the same swaps as one that is not). Returns ``(carry,
    (infos, energies, recorded))`` stacked over the steps."""
    C = carry[1].shape[1]

    def body(carry, inputs):
        states, labels, accepts, attempts = carry
        t, k = inputs
        k_step, k_swap = jax.random.split(k)
        betas = ladder[rung_of_state(labels)]
        states, info = step(k_step, states, betas)
        do_swap = (t % swap_every) == swap_every - 1
        new_labels, acc, att = swap_rungs(k_swap, log_target(states), labels, ladder, (t // swap_every) % 2)
        labels = jnp.where(do_swap, new_labels, labels)
        accepts = accepts + jnp.where(do_swap, jnp.sum(acc, -1), 0)
        attempts = attempts + jnp.where(do_swap, att * C, 0)
        in_rung_order = lambda x: x[labels, jnp.arange(C)[None]]
        energy = in_rung_order(log_target(states))
        recorded = None if record is None else jax.tree.map(in_rung_order, record(states))
        return (states, labels, accepts, attempts), (info, energy, recorded)

    steps = first_step + jnp.arange(keys.shape[0], dtype=jnp.int32)
    return jax.lax.scan(body, carry, (steps, keys))


def run_tempered(
    key: PRNGKeyArray,
    step: Callable,
    log_target: Callable,
    states,
    ladder: Float[Array, " R"],
    num_steps: int,
    swap_every: int = 1,
    record: Callable | None = None,
):
    """Generic parallel tempering driver (call inside ``jit``).

    ``step(key, states, betas) -> (states, info)`` advances every state ``[R, C, ...]``
    at its own inverse temperature ``betas [R, C]``; ``log_target(states) -> [R, C]``
    gives the untempered log-density; ``record(states)`` (leaves ``[R, C, ...]``), if
    given, is traced per step in rung order. Returns ``(states, state_of_rung, infos, trace)``
    with ``infos`` stacked over steps. Step ``t`` uses ``jax.random.split(key, num_steps)[t]``.
    """
    keys = jax.random.split(key, num_steps)
    (states, labels, accepts, attempts), (infos, energies, recorded) = tempered_steps(
        tempered_carry(states, ladder, log_target(states).shape[1]), keys, jnp.int32(0), step, log_target, ladder,
        swap_every, record)
    return states, labels, infos, TemperedTrace(energies, accepts, attempts, recorded)
