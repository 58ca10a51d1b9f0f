"""Occupancy of the fused map's posterior samples on a local ("foveal") grid, and the
entropy change of paper §2.9 (eqs. 31-36), as the paper estimated it and corrected.

Every sample is rasterised by dense evaluation at the cell centres (a point-in-
rectangle test per cell, table and sample; no scatter), so a grid of ``G`` cells
and ``S`` samples of ``K`` tables costs O(S K G) and is deterministic.

The paper's estimate of the table grid given a leg state ``b`` (present or absent at
a candidate cell, eq. 34) fuses the samples with that state into a flat prior on
every cell: ``p = (1 + k) / (2 + n)`` for ``k`` of ``n`` samples occupying the cell.
A cell that no sample ever occupies, the background, then gets ``1 / (2 + n)``: its
entropy falls with the number of samples the sampler spent in state ``b``, not with
anything about tables, and the difference of the two conditional grids' entropies
(eq. 36) is dominated by the background (the paper's Fig. 13). Its exploration was
no better than random moves.

The corrected estimate is the expected entropy reduction, the mutual information
between the leg state and the grid under the same independent-cells approximation:

    I(a) = sum_c [ H(p_c) - P(b=1) H(p_c | b=1) - P(b=0) H(p_c | b=0) ],

with plain sample frequencies (``p_c | b = k / n``) and ``P(b)`` the fraction of
samples in each state. A cell occupied in no sample or in every sample adds exactly
zero, whatever the state counts; a leg state independent of the tables gives zero;
and it is the information the observation is expected to give, not the difference
of two entropies of which one may never be observed.
"""

from __future__ import annotations

import jax.numpy as jnp
from jaxtyping import Array, ArrayLike, Bool, Float


def foveal_cells(centre: Float[ArrayLike, "2"], half_width: float, resolution: float) -> Float[Array, "G 2"]:
    """Centres (dm) of a square grid of side ``2 half_width`` around ``centre`` with
    cells of side ``resolution``, row-major."""
    if not (half_width > 0 and resolution > 0):
        raise ValueError(f"half_width and resolution must be > 0, got {half_width} and {resolution}")
    n = max(1, int(round(2 * half_width / resolution)))
    offsets = (jnp.arange(n) + 0.5) * resolution - n * resolution / 2
    gx, gy = jnp.meshgrid(offsets, offsets, indexing="ij")
    return jnp.asarray(centre)[None, :] + jnp.stack([gx.reshape(-1), gy.reshape(-1)], -1)


def _inside(cells, pose, half_x, half_y):
    """``[..., K, G]`` whether each cell lies in each oriented rectangle ``pose [..., K, 3]``."""
    c, s = jnp.cos(pose[..., 2])[..., None], jnp.sin(pose[..., 2])[..., None]
    dx = cells[:, 0] - pose[..., 0, None]
    dy = cells[:, 1] - pose[..., 1, None]
    return (jnp.abs(c * dx + s * dy) <= half_x) & (jnp.abs(c * dy - s * dx) <= half_y)


def table_occupancy(cells: Float[Array, "G 2"], table_pose: Float[Array, "S K 3"], table_active: Bool[Array, "S K"],
                    table_size, leg_width) -> Bool[Array, "S G"]:
    """Whether each cell lies under a table top in each sample: the leg-centre
    rectangle ``table_size`` (width, breadth) grown by a leg's width."""
    width, breadth = table_size
    under = _inside(cells, table_pose, (width + leg_width) / 2, (breadth + leg_width) / 2)
    return jnp.any(under & table_active[..., None], -2)


def leg_occupancy(cells: Float[Array, "G 2"], leg_pose: Float[Array, "S M 3"], leg_active: Bool[Array, "S M"],
                  leg_width) -> Bool[Array, "S G"]:
    """Whether each cell lies in a leg's square in each sample."""
    inside = _inside(cells, leg_pose, leg_width / 2, leg_width / 2)
    return jnp.any(inside & leg_active[..., None], -2)


def leg_present(centres: Float[Array, "A 2"], leg_pose: Float[Array, "S M 3"], leg_active: Bool[Array, "S M"],
                radius: float) -> Bool[Array, "S A"]:
    """The Boolean leg state of each candidate cell in each sample: an active leg
    centre within ``radius`` of it (what a visit there would find, eq. 34's L)."""
    d2 = jnp.sum((leg_pose[:, None, :, :2] - centres[None, :, None, :]) ** 2, -1)  # [S, A, M]
    return jnp.any((d2 <= radius**2) & leg_active[:, None, :], -1)


def binary_entropy(p: Float[ArrayLike, "..."]) -> Float[Array, "..."]:
    """H(p) in nats, 0 at p = 0 and 1."""
    p = jnp.clip(jnp.asarray(p), 0.0, 1.0)
    q = 1.0 - p
    return -(jnp.where(p > 0, p * jnp.log(jnp.where(p > 0, p, 1.0)), 0.0)
             + jnp.where(q > 0, q * jnp.log(jnp.where(q > 0, q, 1.0)), 0.0))


def _state_counts(occupied, state):
    """Per candidate and state: samples ``n [A]`` and occupying samples ``k [A, G]``."""
    occupied, state = occupied.astype(jnp.float32), state.astype(jnp.float32)
    n_present = jnp.sum(state, 0)
    k_present = state.T @ occupied
    n_absent = state.shape[0] - n_present
    k_absent = jnp.sum(occupied, 0)[None, :] - k_present
    return n_present, k_present, n_absent, k_absent


def paper_entropy_change(occupied: Bool[Array, "S G"], state: Bool[Array, "S A"],
                         prior_count: float = 1.0) -> Float[Array, " A"]:
    """Eq. 36 as the paper estimated it: the entropy (nats) of the table grid given a
    leg at candidate ``a`` minus that given none, each grid the occupancy frequencies
    of the samples in that state fused with a flat prior of ``prior_count`` per
    outcome (eq. 34's approximation). Its largest magnitude picks the action."""
    n_present, k_present, n_absent, k_absent = _state_counts(occupied, state)
    present = (k_present + prior_count) / (n_present[:, None] + 2 * prior_count)
    absent = (k_absent + prior_count) / (n_absent[:, None] + 2 * prior_count)
    return jnp.sum(binary_entropy(present), -1) - jnp.sum(binary_entropy(absent), -1)


def expected_entropy_reduction(occupied: Bool[Array, "S G"], state: Bool[Array, "S A"]) -> Float[Array, " A"]:
    """The corrected estimate (nats): the table grid's entropy minus its expected
    entropy once candidate ``a``'s leg state is known, from plain frequencies over
    the samples (the mutual information of the state and the grid under independent
    cells; >= 0)."""
    n_present, k_present, n_absent, k_absent = _state_counts(occupied, state)
    total = state.shape[0]
    prior = binary_entropy(jnp.sum(occupied, 0) / total)  # [G]

    def conditional(k, n):  # sum over cells of H(p | state), 0 for a state no sample holds
        return jnp.where(n > 0, jnp.sum(binary_entropy(k / jnp.maximum(n, 1.0)[:, None]), -1), 0.0)

    expected = (n_present * conditional(k_present, n_present) + n_absent * conditional(k_absent, n_absent)) / total
    return jnp.sum(prior) - expected
