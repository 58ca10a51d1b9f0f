"""Planar geometry: the ground floor of the package (pure `jnp`, vmappable).

Poses are ``(x, y, theta)`` in the simulation length unit (decimetres, see
``tactile_bb.params``) and radians. Corner and side indices follow one convention:
corner ``i`` of a rectangle lies at ``(±w/2, ±b/2)`` in the order
``(+,+), (-,+), (-,-), (+,-)``; side ``m`` of a square has outward normal at angle
``theta + m*pi/2``.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Bool, Float, Int

CORNER_SIGNS = np.array([[1.0, 1.0], [-1.0, 1.0], [-1.0, -1.0], [1.0, -1.0]])  # numpy: importing must not start JAX


def wrap_angle(angle: ArrayLike, period: float = 2 * jnp.pi) -> Float[ArrayLike, "..."]:
    """Wrap ``angle`` into ``[-period/2, period/2)`` (a square repeats every pi/2).

    A NumPy array gives a NumPy array: host-side code (scoring) would otherwise run
    eager JAX ops, which compile anew for every new shape."""
    xp = np if isinstance(angle, (np.ndarray, np.generic)) else jnp
    angle = xp.asarray(angle)
    # floor, not mod: XLA's floating remainder is several times dearer.
    shifted = angle + period / 2
    return shifted - period * xp.floor(shifted / period) - period / 2


def rotation(theta: ArrayLike) -> Float[Array, "... 2 2"]:
    """Rotation matrices for angles ``theta`` (radians)."""
    c, s = jnp.cos(theta), jnp.sin(theta)
    return jnp.stack([jnp.stack([c, -s], -1), jnp.stack([s, c], -1)], -2)


def to_local(point: Float[ArrayLike, "2"], pose: Float[ArrayLike, "3"]) -> Float[Array, "2"]:
    """Express a world ``point`` in the frame of ``pose``."""
    pose = jnp.asarray(pose)
    d = jnp.asarray(point) - pose[:2]
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return jnp.stack([c * d[0] + s * d[1], -s * d[0] + c * d[1]])


def to_world(point: Float[ArrayLike, "2"], pose: Float[ArrayLike, "3"]) -> Float[Array, "2"]:
    """Express a ``point`` given in the frame of ``pose`` in the world frame."""
    pose = jnp.asarray(pose)
    p = jnp.asarray(point)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    return pose[:2] + jnp.stack([c * p[0] - s * p[1], s * p[0] + c * p[1]])


def rect_corners(
    pose: Float[ArrayLike, "3"], width: ArrayLike, breadth: ArrayLike
) -> Float[ArrayLike, "4 2"]:
    """World coordinates of the four corners of a ``width`` x ``breadth`` rectangle.

    A NumPy ``pose`` gives NumPy corners in float64 (the arena's own geometry, on the
    host): op by op in JAX each of its dozen operations would compile a program of its
    own in every process, and on a GPU each call is a round trip to the card (0.05 s
    of every per-pose map of the paper arena on an H200)."""
    xp = np if isinstance(pose, (np.ndarray, np.generic)) else jnp
    pose = xp.asarray(pose)
    half = xp.stack([xp.asarray(width), xp.asarray(breadth)]) / 2
    local = xp.asarray(CORNER_SIGNS, half.dtype) * half  # a NumPy float64 constant would promote float32
    c, s = xp.cos(pose[2]), xp.sin(pose[2])
    x = pose[0] + c * local[:, 0] - s * local[:, 1]
    y = pose[1] + s * local[:, 0] + c * local[:, 1]
    return xp.stack([x, y], -1)


def square_perimeter_distance(
    point: Float[ArrayLike, "2"], pose: Float[ArrayLike, "3"], side: ArrayLike
) -> tuple[Float[Array, ""], Int[Array, ""]]:
    """Shortest distance from ``point`` to the perimeter of a square of edge ``side``.

    Returns ``(distance, m)`` with ``m`` the index of the nearest side, whose outward
    normal is at ``theta + m*pi/2``. Points inside the square are measured to the
    perimeter too (distance >= 0 either way).
    """
    point = jnp.asarray(point)
    return square_perimeter_distances(point[0], point[1], pose, side)


def square_perimeter_distances(
    x: Float[ArrayLike, "*n"], y: Float[ArrayLike, "*n"], pose: Float[ArrayLike, "3"], side: ArrayLike
) -> tuple[Float[Array, "*n"], Int[Array, "*n"]]:
    """`square_perimeter_distance` for many points given as coordinate arrays ``x``, ``y``.

    Coordinates stay separate arrays: on CPUs, stacked ``[..., 2]`` points and their
    reductions over the last axis vectorise several times worse."""
    pose = jnp.asarray(pose)
    c, s = jnp.cos(pose[2]), jnp.sin(pose[2])
    dx, dy = jnp.asarray(x) - pose[0], jnp.asarray(y) - pose[1]
    px, py = c * dx + s * dy, c * dy - s * dx
    half = jnp.asarray(side) / 2
    ex, ey = jnp.abs(px) - half, jnp.abs(py) - half
    worst = jnp.maximum(ex, ey)
    # sqrt only where the point is outside: sqrt'(0) = inf would make the unselected
    # branch's gradient 0 * inf = NaN for points inside the square.
    squared = jnp.where(worst > 0, jnp.maximum(ex, 0.0) ** 2 + jnp.maximum(ey, 0.0) ** 2, 1.0)
    dist = jnp.where(worst > 0, jnp.sqrt(squared), -worst)
    # The nearest side maximises the projection on its outward normal: argmax over
    # (px, py, -px, -py), first index on ties.
    m, best = jnp.zeros(px.shape, jnp.int32), px
    for index, value in ((1, py), (2, -px), (3, -py)):
        m, best = jnp.where(value > best, index, m), jnp.maximum(value, best)
    return dist, m


def rects_overlap(
    pose_a: Float[ArrayLike, "3"],
    size_a: Float[ArrayLike, "2"],
    pose_b: Float[ArrayLike, "3"],
    size_b: Float[ArrayLike, "2"],
) -> Bool[Array, ""]:
    """Whether two oriented rectangles overlap with positive area (separating axes)."""
    pose_a, pose_b = jnp.asarray(pose_a), jnp.asarray(pose_b)
    return rects_overlap_trig(pose_a, size_a, jnp.cos(pose_a[2]), jnp.sin(pose_a[2]),
                              pose_b, size_b, jnp.cos(pose_b[2]), jnp.sin(pose_b[2]))


def rects_overlap_trig(
    pose_a: Float[ArrayLike, "3"],
    size_a: Float[ArrayLike, "2"],
    cos_a: Float[ArrayLike, ""],
    sin_a: Float[ArrayLike, ""],
    pose_b: Float[ArrayLike, "3 *many"],
    size_b: Float[ArrayLike, "2 *sizes"],
    cos_b: Float[ArrayLike, "*many"],
    sin_b: Float[ArrayLike, "*many"],
) -> Bool[ArrayLike, "*many"]:
    """`rects_overlap` given each heading's cosine and sine; ``pose_b`` may hold many
    rectangles along trailing axes (``[3, N]``), of one size or each its own
    (``size_b [2, N]``), and NumPy inputs give NumPy outputs
    (a host-side loop would otherwise run eager JAX ops).

    Taking the trigonometry as input lets one rectangle be tested against many whose
    cosines are computed once: the relative heading phi = theta_b - theta_a then needs
    only products, and each rectangle's projection radius on the other's axes needs
    only |cos phi| and |sin phi|."""
    xp = np if all(isinstance(x, (np.ndarray, np.generic, float, tuple)) for x in (pose_a, pose_b, cos_b)) else jnp
    pose_a, pose_b = xp.asarray(pose_a), xp.asarray(pose_b)
    half_a, half_b = xp.asarray(size_a) / 2, xp.asarray(size_b) / 2
    cp, sp = cos_a * cos_b + sin_a * sin_b, cos_a * sin_b - sin_a * cos_b
    acp, asp = xp.abs(cp), xp.abs(sp)
    dx, dy = pose_b[0] - pose_a[0], pose_b[1] - pose_a[1]
    gx, gy = cos_a * dx + sin_a * dy, -sin_a * dx + cos_a * dy  # gap in a's frame
    hx, hy = cp * gx + sp * gy, -sp * gx + cp * gy  # gap in b's frame
    on_a = (xp.abs(gx) < half_a[0] + acp * half_b[0] + asp * half_b[1]) & (
        xp.abs(gy) < half_a[1] + asp * half_b[0] + acp * half_b[1])
    on_b = (xp.abs(hx) < half_b[0] + acp * half_a[0] + asp * half_a[1]) & (
        xp.abs(hy) < half_b[1] + asp * half_a[0] + acp * half_a[1])
    return on_a & on_b


def point_in_rect(point: Float[ArrayLike, "2"], pose: Float[ArrayLike, "3"], size: Float[ArrayLike, "2"]) -> Bool[Array, ""]:
    """Whether ``point`` lies inside the oriented rectangle."""
    p = to_local(point, pose)
    return jnp.all(jnp.abs(p) <= jnp.asarray(size) / 2)
