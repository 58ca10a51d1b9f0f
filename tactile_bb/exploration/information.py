"""The expected information of a candidate whisk over the fused map's posterior.

Each posterior sample of the map is a world: its legs, a leg at each corner of each
of its tables (``world_legs``: where a table's unseen legs must stand), and the
map's wall pieces, which occlude. A candidate pose's whisk in that world touches or misses with each
whisker (``predicted_touches``, the simulator's own geometry), so the whisk's outcome
``O`` is a function of the map, and the information it gives about the map is the
entropy of its predicted outcome, ``I(map; O) = H(O) - H(O | map) = H(O)`` (report
noise blurs where a whisker touches, not whether). A whisker predicted to miss in
some samples and touch in others is informative either way: the free-space outcome
is evidence too, as the fused map's free-space factor makes it.

Lone legs against the map's wall pieces are left out of the worlds
(``lone_legs_off_walls``): whether a wall's reports are a piece or a leg is
uncertain over the samples, but it is not what the robot explores for.

The samples only hold objects where reports are: the birth proposals are data
driven, so an unexplored region is empty in every sample, though the posterior there
is the prior. That part is added in closed form: objects of the prior, Poisson with
``leg_density`` legs per dm^2, in the area a whisker would sweep that no whisker
has swept free (``unseen_areas``), are touched with probability
``1 - exp(-leg_density * area)``, independently of the map's samples. Then

    I(a) = H(O_map) + sum_w P(whisker w misses the map's legs) H_b(p_unseen,w),

the joint outcome of the sampled legs (plug-in entropy over the samples, all
whiskers together) and, for each whisker that would still be sweeping, the prior's
unseen objects (the chain rule, with the unseen objects independent of the map).
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
from jaxtyping import Array, Bool, Float

from tactile_bb.exploration.occupancy import binary_entropy
from tactile_bb.geometry import rect_corners
from tactile_bb.models.arena import FreeSpace
from tactile_bb.sim.contacts import Robot, whisker_contacts

FAR = 1.0e4  # where inactive legs go: no whisker reaches them


def _occluders(walls: Float[Array, "N 4"]) -> Float[Array, "N1 4"]:
    """The wall pieces and one far segment, so that the set is never empty."""
    far = jnp.asarray([[FAR, FAR, FAR + 1.0, FAR]], walls.dtype)
    return jnp.concatenate([walls.reshape(-1, 4), far], 0)


def world_legs(table_pose: Float[Array, "S K 3"], table_active: Bool[Array, "S K"], leg_pose: Float[Array, "S M 3"],
               leg_active: Bool[Array, "S M"], table_size) -> tuple[Float[Array, "S L 3"], Bool[Array, "S L"]]:
    """The legs of each sample's world: its legs, and a leg at every corner of each of
    its tables, seen or not (a table stands on four legs; where the sampler has not
    placed one yet is where a whisk would find it)."""
    width, breadth = table_size
    xy = jax.vmap(jax.vmap(lambda pose: rect_corners(pose, width, breadth)))(table_pose)  # [S, K, 4, 2]
    theta = jnp.broadcast_to(table_pose[..., None, 2:3], xy.shape[:-1] + (1,))
    corners = jnp.concatenate([xy, theta], -1).reshape(table_pose.shape[0], -1, 3)  # [S, 4K, 3]
    corner_active = jnp.repeat(table_active, 4, -1)
    return jnp.concatenate([leg_pose, corners], 1), jnp.concatenate([leg_active, corner_active], 1)


def lone_legs_off_walls(leg_pose: Float[Array, "S M 3"], leg_active: Bool[Array, "S M"], leg_parent, table_active,
                        walls: Float[Array, "N 4"], gap: float) -> Bool[Array, "S M"]:
    """``leg_active`` less the lone legs (no active parent) within ``gap`` dm of a wall
    piece (segments ``walls``; inactive ones far away). Such a leg is the map's rival
    explanation of reports along a wall: whether a whisk along the wall finds it or
    a piece is uncertain over the samples, so it would score as information, but it
    is no table's, and the map's tables are what the robot explores for. A table's
    children, and lone legs away from the walls (an unfinished table's), stay."""
    if gap <= 0:
        return leg_active
    a, b = walls[:, :2], walls[:, 2:]
    ab = b - a
    p = leg_pose[..., None, :2]  # [S, M, 1, 2]
    t = jnp.clip(jnp.sum((p - a) * ab, -1) / jnp.maximum(jnp.sum(ab * ab, -1), 1e-12), 0.0, 1.0)
    gap2 = jnp.min(jnp.sum((p - (a + t[..., None] * ab)) ** 2, -1), -1)  # [S, M]
    has_parent = (leg_parent >= 0) & jnp.take_along_axis(table_active, jnp.clip(leg_parent, 0), -1)
    return leg_active & (has_parent | (gap2 >= gap**2))


def predicted_touches(robot: Robot, poses: Float[Array, "A 3"], leg_pose: Float[Array, "S M 3"],
                      leg_active: Bool[Array, "S M"], leg_width, walls: Float[Array, "N 4"]) -> Bool[Array, "S A W"]:
    """Whether each whisker of each candidate pose touches a leg of each sample (a
    wall piece in front of the leg hides it)."""
    occluders = _occluders(walls)

    def one(pose, active):
        legs = jnp.where(active[:, None], pose, jnp.asarray([FAR, FAR, 0.0], pose.dtype))
        contacts = whisker_contacts(robot, poses, legs, leg_width, occluders)
        return contacts.touched & (contacts.obj >= 0)

    return jax.vmap(one)(leg_pose, leg_active)


def unseen_areas(robot: Robot, poses: Float[Array, "A 3"], seen: FreeSpace, walls: Float[Array, "N 4"],
                 radial_samples: int = 8) -> Float[Array, "A W"]:
    """The area (dm^2) each whisker of each candidate pose would sweep outside the
    cells already swept free, up to the map's wall pieces (a whisker stops there, so
    what lies behind a wall is not its to see)."""
    contacts = whisker_contacts(robot, poses, jnp.asarray([[FAR, FAR, 0.0]], poses.dtype), robot.whisker_length / 4,
                                _occluders(walls))
    t = (jnp.arange(radial_samples) + 0.5) / radial_samples * robot.whisker_length  # [T]
    base, heading, free_length = contacts.sweep_base, contacts.sweep_heading, contacts.sweep_free  # [A, W, K, ...]
    u = jnp.stack([jnp.cos(heading), jnp.sin(heading)], -1)
    points = base[..., None, :] + t[:, None] * u[..., None, :]  # [A, W, K, T, 2]
    unseen = ~seen.lookup(points[..., 0], points[..., 1]) & (t <= free_length[..., None])
    # A point at distance R + t from the body's centre stands for (R + t) dt dpsi of area.
    dpsi = 2 * robot.sweep / max(robot.sweep_samples - 1, 1)
    element = (robot.radius + t) * (robot.whisker_length / radial_samples) * dpsi
    return jnp.sum(unseen * element, (-2, -1))


def outcome_entropy(touched: Bool[Array, "S A W"], weights: Float[Array, " S"] | None = None) -> Float[Array, " A"]:
    """Plug-in entropy (nats) of the joint whisker outcome of each candidate over the
    samples (weights summing to 1; equal by default)."""
    s, _, w = touched.shape
    weights = jnp.full(s, 1.0 / s) if weights is None else weights
    code = jnp.sum(touched.astype(jnp.int32) << jnp.arange(w, dtype=jnp.int32), -1)  # [S, A]
    same = code[:, None, :] == code[None, :, :]  # [S, S, A]
    p = jnp.einsum("tsa,t->sa", same.astype(weights.dtype), weights)  # probability of sample s's outcome
    return -jnp.einsum("s,sa->a", weights, jnp.log(p))


def whisk_information(touched: Bool[Array, "S A W"], unseen_area: Float[Array, "A W"], leg_density: float,
                      weights: Float[Array, " S"] | None = None) -> Float[Array, " A"]:
    """The expected information (nats) of each candidate's whisk (module docstring)."""
    if not (leg_density >= 0 and math.isfinite(leg_density)):
        raise ValueError(f"leg_density must be finite and >= 0, got {leg_density}")
    s = touched.shape[0]
    weights = jnp.full(s, 1.0 / s) if weights is None else weights
    misses = jnp.einsum("saw,s->aw", (~touched).astype(weights.dtype), weights)
    return outcome_entropy(touched, weights) + jnp.sum(misses * unseen_entropy(unseen_area, leg_density), -1)


def unseen_entropy(unseen_area: Float[Array, "A W"], leg_density: float) -> Float[Array, "A W"]:
    """Each whisker's outcome entropy (nats) from the prior's objects alone: Poisson
    with ``leg_density`` legs per dm^2 in its ``unseen_area`` (dm^2)."""
    return binary_entropy(1.0 - jnp.exp(-leg_density * unseen_area))
