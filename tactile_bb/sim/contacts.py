"""Geometric whisker contacts (JAX, vectorised over poses x whiskers x sweep angles).

The robot is a disc of radius 1.65 dm (an iRobot Create) with six whiskers on its
front rim, pointing radially in a fan; 1.4 dm of each whisker lies outside the
follicle. The body whisk rotates the robot by psi in [-psi_max, psi_max] about its
centre, and each whisker reports its first contact along that sweep with a leg or a
wall: radial distance from the base, outward surface normal and a tip/shaft flag.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int, PRNGKeyArray

from tactile_bb.geometry import wrap_angle

NOISE_PRESETS = {"noiseless": (0.0, 0.0), "realistic": (0.1, math.pi / 32), "noisy": (0.5, math.pi / 8)}


@dataclass(frozen=True)
class NoiseModel:
    """Gaussian report noise: ``sigma_r`` in dm, ``sigma_theta`` in rad."""

    sigma_r: float
    sigma_theta: float
    name: str = "custom"

    def __post_init__(self):
        if not (self.sigma_r >= 0 and self.sigma_theta >= 0 and math.isfinite(self.sigma_r) and math.isfinite(self.sigma_theta)):
            raise ValueError(f"noise sigmas must be finite and >= 0, got sigma_r={self.sigma_r}, sigma_theta={self.sigma_theta}")


def noise_preset(noise: str | tuple[float, float] | NoiseModel) -> NoiseModel:
    """A named preset (``noiseless``, ``realistic``, ``noisy``), a ``(sigma_r, sigma_theta)``
    pair, or a ``NoiseModel``."""
    if isinstance(noise, NoiseModel):
        return noise
    if isinstance(noise, str):
        if noise not in NOISE_PRESETS:
            raise ValueError(f"noise: unknown preset {noise!r}; choose one of {sorted(NOISE_PRESETS)} or give (sigma_r, sigma_theta)")
        return NoiseModel(*NOISE_PRESETS[noise], name=noise)
    sigma_r, sigma_theta = noise
    return NoiseModel(float(sigma_r), float(sigma_theta))


class Robot(eqx.Module):
    """Whisker layout: angles on the rim relative to the heading (rad), lengths in dm."""

    radius: float = eqx.field(static=True, default=1.65)
    whisker_angles: tuple[float, ...] = eqx.field(static=True, default=tuple(math.radians(a) for a in (-50, -30, -10, 10, 30, 50)))
    whisker_length: float = eqx.field(static=True, default=1.4)
    tip_zone: float = eqx.field(static=True, default=0.3)
    sweep: float = eqx.field(static=True, default=math.pi / 8)
    sweep_samples: int = eqx.field(static=True, default=33)


class Contacts(eqx.Module):
    """Per pose and whisker: whether it touched, where along it, and what."""

    touched: Bool[Array, "P W"]
    radial: Float[Array, "P W"]  # dm from the whisker base
    normal: Float[Array, "P W"]  # outward surface normal, world frame (rad)
    point: Float[Array, "P W 2"]  # true contact point (dm)
    base: Float[Array, "P W 2"]  # whisker base at contact
    direction: Float[Array, "P W"]  # whisker heading at contact (rad)
    tip: Bool[Array, "P W"]
    obj: Int[Array, "P W"]  # leg index, or -1 - wall index
    # The sweep, per sample angle: where the whisker's base was, its heading, and how
    # much of it swept free space (its length before the first contact, the distance to
    # the contact at that angle, nothing after, nothing from a base inside a leg):
    # negative evidence.
    sweep_base: Float[Array, "P W A 2"]
    sweep_heading: Float[Array, "P W A"]
    sweep_free: Float[Array, "P W A"]

    def swept_segments(self) -> tuple[Float[np.ndarray, "N 2"], Float[np.ndarray, "N 2"]]:
        """The free stretches of every whisker at every sweep angle, as segment ends
        (zero-length ones dropped)."""
        base = np.asarray(self.sweep_base).reshape(-1, 2)
        heading = np.asarray(self.sweep_heading).reshape(-1)
        free = np.asarray(self.sweep_free).reshape(-1)
        keep = free > 0
        end = base + free[:, None] * np.stack([np.cos(heading), np.sin(heading)], -1)
        return base[keep], end[keep]


def _ray_square(origin, angle, leg_pose, half, length):
    """Entry distance of a ray into a square (inf if none) and the entered side."""
    c, s = jnp.cos(leg_pose[2]), jnp.sin(leg_pose[2])
    d = origin - leg_pose[:2]
    o = jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])
    u = jnp.stack([jnp.cos(angle - leg_pose[2]), jnp.sin(angle - leg_pose[2])])
    u = jnp.where(jnp.abs(u) < 1e-12, 1e-12, u)
    t1, t2 = (-half - o) / u, (half - o) / u
    t_near_axes = jnp.minimum(t1, t2)
    t_near, t_far = jnp.max(t_near_axes), jnp.min(jnp.maximum(t1, t2))
    axis = jnp.argmax(t_near_axes)
    hit = (t_near <= t_far) & (t_near >= 0) & (t_near <= length)
    # Entering through the face whose outward normal opposes the ray.
    side = jnp.where(axis == 0, jnp.where(u[0] < 0, 0, 2), jnp.where(u[1] < 0, 1, 3))
    return jnp.where(hit, t_near, jnp.inf), wrap_angle(leg_pose[2] + side * (jnp.pi / 2))


def _ray_wall(origin, angle, wall, length):
    """Distance along a ray to a wall segment (inf if none) and its normal facing the ray."""
    p1, p2 = wall[:2], wall[2:]
    u = jnp.stack([jnp.cos(angle), jnp.sin(angle)])
    e = p2 - p1
    denom = u[0] * (-e[1]) - u[1] * (-e[0])
    denom = jnp.where(jnp.abs(denom) < 1e-12, 1e-12, denom)
    rhs = p1 - origin
    t = (rhs[0] * (-e[1]) - rhs[1] * (-e[0])) / denom
    s = (u[0] * rhs[1] - u[1] * rhs[0]) / denom
    hit = (t >= 0) & (t <= length) & (s >= 0) & (s <= 1)
    normal = jnp.arctan2(e[0], -e[1])  # one of the two normals
    facing = jnp.where(jnp.cos(normal - angle) > 0, normal + jnp.pi, normal)
    return jnp.where(hit, t, jnp.inf), wrap_angle(facing)


def whisker_contacts(robot: Robot, poses: Float[Array, "P 3"], legs: Float[Array, "L 3"], leg_width,
                     walls: Float[Array, "N 4"]) -> Contacts:
    """First contact of every whisker during the body whisk, for every pose (``leg_width``
    in dm: one for every leg, or each leg's ``[L]``)."""
    psi = jnp.linspace(-robot.sweep, robot.sweep, robot.sweep_samples)
    rim = jnp.asarray(robot.whisker_angles)
    half = jnp.broadcast_to(jnp.asarray(leg_width) / 2, legs.shape[:1])  # one leg width, or each leg's [L]

    def one(pose, whisker_angle):
        def at(psi_k):
            heading = pose[2] + psi_k + whisker_angle
            base = pose[:2] + robot.radius * jnp.stack([jnp.cos(heading), jnp.sin(heading)])
            t_legs, n_legs = jax.vmap(lambda lp, h: _ray_square(base, heading, lp, h, robot.whisker_length))(legs, half)
            t_walls, n_walls = jax.vmap(lambda w: _ray_wall(base, heading, w, robot.whisker_length))(walls)
            t_all = jnp.concatenate([t_legs, t_walls])
            n_all = jnp.concatenate([n_legs, n_walls])
            best = jnp.argmin(t_all)
            obj = jnp.where(best < legs.shape[0], best, -1 - (best - legs.shape[0]))
            # A base inside a leg (the pose grid ignores obstacles) sweeps nothing.
            c, s = jnp.cos(legs[:, 2]), jnp.sin(legs[:, 2])
            dx, dy = base[0] - legs[:, 0], base[1] - legs[:, 1]
            blocked = jnp.any((jnp.abs(c * dx + s * dy) <= half) & (jnp.abs(c * dy - s * dx) <= half))
            return t_all[best], n_all[best], base, heading, obj, blocked

        t, n, base, heading, obj, blocked = jax.vmap(at)(psi)
        hit = jnp.isfinite(t)
        first = jnp.argmax(hit)  # sweep order: the first angle at which it touches
        touched = jnp.any(hit)
        radial = jnp.where(touched, t[first], 0.0)
        point = base[first] + radial * jnp.stack([jnp.cos(heading[first]), jnp.sin(heading[first])])
        tip = touched & (radial >= robot.whisker_length - robot.tip_zone)
        order = jnp.arange(psi.shape[0])
        free = jnp.where(~touched | (order < first), robot.whisker_length, jnp.where(order == first, radial, 0.0))
        free = jnp.where(blocked, 0.0, free)
        return touched, radial, n[first], point, base[first], heading[first], tip, obj[first], base, heading, free

    fn = jax.vmap(jax.vmap(one, in_axes=(None, 0)), in_axes=(0, None))
    return Contacts(*fn(poses, rim))


def noisy_shapelets(key: PRNGKeyArray, contacts: Contacts, sigma_r, sigma_theta):
    """Allocentric shapelets from contact reports with Gaussian radial and angular noise
    (perfect odometry). Returns ``(xy [P, W, 2], theta [P, W])``."""
    k_r, k_t = jax.random.split(key)
    radial = contacts.radial + sigma_r * jax.random.normal(k_r, contacts.radial.shape)
    theta = contacts.normal + sigma_theta * jax.random.normal(k_t, contacts.normal.shape)
    return report_shapelets(contacts, radial, theta)


def report_shapelets(contacts: Contacts, radial: Float[ArrayLike, "P W"], normal: Float[ArrayLike, "P W"]):
    """Allocentric shapelets of reported radial distances (dm) and surface normals (rad),
    placed along each whisker from its base (perfect odometry)."""
    u = jnp.stack([jnp.cos(contacts.direction), jnp.sin(contacts.direction)], -1)
    return contacts.base + jnp.asarray(radial, u.dtype)[..., None] * u, wrap_angle(jnp.asarray(normal, u.dtype))


def queue_indices(touched: np.ndarray, length: int = 7) -> tuple[np.ndarray, np.ndarray]:
    """Working memory along the trajectory: for each pose, the flat ``pose * W + w``
    indices of the ``length`` most recent reports (and a mask), oldest first."""
    flat = np.asarray(touched).reshape(-1)
    order = np.flatnonzero(flat)
    per_pose = np.asarray(touched).reshape(touched.shape[0], -1).sum(1)
    seen = np.cumsum(per_pose)
    idx = np.zeros((touched.shape[0], length), np.int64)
    mask = np.zeros((touched.shape[0], length), bool)
    for p, n in enumerate(seen):
        recent = order[max(0, n - length):n]
        idx[p, : len(recent)] = recent
        mask[p, : len(recent)] = True
    return idx, mask
