"""Tables of unknown size: a small set of rival table classes with a prior.

A table's size ``(width, breadth, leg_width)`` (dm) is a random variable of the
board taking one of ``C`` stated values; its class prior ``log_prior [C]`` joins
the table's factors, so the arena's log-joint gains ``sum_k log pi(class_k)`` over
active tables. The sampler moves the size with the rest (``tactile_bb.inference.
sizes``); nothing here reads a sampler or an arena.

A class is named by its size: ``class_of`` reads a table's class off its stored
size (the nearest class, so floating-point copies of a size name it too).

Squares (a chair's frame). The board's table headings live on ``[-pi/2, pi/2)``, one
copy of a rectangle; a square at ``theta`` and ``theta + pi/2`` is one object, held
there twice. Its class prior density is halved (``log_density``), so that the two
copies together carry the class's prior mass and every marginal over objects is the
model's; the sampler needs no other change.

Leg widths. With classes whose legs differ, a leg's width is a variable of the board
too, one of ``leg_widths`` (the classes' own): uniform for a lone leg, and for a
table's leg the paper's leg-width factor around the table's leg width, normalised
over the widths (``leg_width_log_priors``).
"""

from __future__ import annotations

from collections.abc import Sequence

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float, Int

from tactile_bb.arrays import device_array, float_dtype


class TableClasses(eqx.Module):
    """``sizes [C, 3]`` (width, breadth, leg width; dm) and ``log_prior [C]`` (nats,
    normalised); ``names`` label them in outputs."""

    sizes: Float[Array, "C 3"]
    log_prior: Float[Array, " C"]
    log_density: Float[Array, " C"]  # the prior per copy on the board: a square's halved
    leg_widths: Float[Array, " W"]  # the classes' distinct leg widths, ascending
    names: tuple[str, ...] = eqx.field(static=True)

    @classmethod
    def of(cls, sizes: ArrayLike | Sequence[Sequence[float]], prior: ArrayLike | Sequence[float] | None = None,
           names: Sequence[str] | None = None) -> "TableClasses":
        """Classes from ``sizes`` ``[[width, breadth, leg_width], ...]`` (dm) and prior
        weights (uniform by default; normalised here). Raises ``ValueError`` naming
        the argument on a bad size or weight."""
        sizes, weights, names = cls.checked(sizes, prior, names)
        dtype = float_dtype()
        log_prior = np.log(weights / weights.sum())
        square = np.abs(sizes[:, 0] - sizes[:, 1]) < 1e-6
        # Placed without a compiled conversion each (the same values as jnp.asarray's).
        return cls(device_array(sizes, dtype), device_array(log_prior, dtype),
                   device_array(log_prior - np.log(2.0) * square, dtype), device_array(np.unique(sizes[:, 2]), dtype), names)

    @staticmethod
    def checked(sizes, prior=None, names=None, given=None) -> tuple[np.ndarray, np.ndarray, tuple[str, ...]]:
        """``of``'s arguments checked, as NumPy sizes ``[K, 3]``, weights ``[K]`` and
        names (no JAX array is made: settings check their sizes before a
        multi-process job has started JAX). An error shows the sizes as ``given``
        (default: ``sizes``), where a caller filled in what its user left out."""
        shown = np.asarray(sizes, float).tolist() if given is None else given
        sizes = np.asarray(sizes, float)
        if sizes.ndim != 2 or sizes.shape[1] != 3 or sizes.shape[0] < 1:
            raise ValueError(f"sizes must be [[width, breadth, leg_width], ...], got shape {sizes.shape}")
        if not np.all(np.isfinite(sizes) & (sizes > 0)):
            raise ValueError(f"sizes must be finite and positive, got {shown}")
        if len({tuple(np.round(s, 9)) for s in sizes}) != len(sizes):
            raise ValueError(f"sizes must be distinct, got {shown}")
        weights = np.ones(len(sizes)) if prior is None else np.asarray(prior, float)
        if weights.shape != (len(sizes),) or not np.all(np.isfinite(weights) & (weights > 0)):
            raise ValueError(f"prior must hold {len(sizes)} positive weights, got {prior!r}")
        names = tuple(f"{w:g}x{b:g}" for w, b, _ in sizes) if names is None else tuple(names)
        if len(names) != len(sizes):
            raise ValueError(f"names must name {len(sizes)} classes, got {len(names)}")
        return sizes, weights, names

    @property
    def num_classes(self) -> int:
        return self.sizes.shape[0]

    @property
    def num_leg_widths(self) -> int:
        return self.leg_widths.shape[0]

    def is_square(self, size: Float[Array, "*batch 3"]):
        return jnp.abs(size[..., 0] - size[..., 1]) < 1e-6

    def class_of(self, size: Float[Array, "*batch 3"]) -> Int[Array, "*batch"]:
        """The class of a stored table size (the nearest)."""
        gap = jnp.sum((size[..., None, :] - self.sizes.astype(size.dtype)) ** 2, -1)
        return jnp.argmin(gap, -1).astype(jnp.int32)

    def log_prior_of(self, size: Float[Array, "*batch 3"]) -> Float[Array, "*batch"]:
        """The class prior of a table of ``size`` per copy on the board (``log_density``)."""
        return self.log_density.astype(size.dtype)[self.class_of(size)]

    def log_prior_sum(self, table_size: Float[Array, "K 3"], table_active) -> Float[Array, ""]:
        """``sum_k log pi(class_k)`` over the active tables (per copy)."""
        return jnp.sum(jnp.where(table_active, self.log_prior_of(table_size), 0.0))

    def leg_width_log_priors(self, sigma_w, leg_active, leg_parent, table_active, table_size) -> Float[Array, " M"]:
        """Each leg's width prior (nats; zero for inactive legs, and for every leg where
        all classes share one width). A lone leg's width is uniform over the widths,
        ``-log W``. A held leg's is the paper's leg-width factor around its table's leg
        width, normalised over the widths: the factor is in the log-joint already, so
        this adds its normaliser, ``-log sum_w exp(-((w_T - w) / sigma_w)^2 / 2)``, and
        a table's legs are not penalised for the widths a lone leg may freely take."""
        dtype = table_size.dtype
        if self.num_leg_widths == 1:
            return jnp.zeros(leg_active.shape, dtype)
        safe = jnp.clip(leg_parent, 0)
        held = (leg_parent >= 0) & table_active[safe]
        gap = (table_size[safe, 2][:, None] - self.leg_widths.astype(dtype)[None]) / sigma_w  # [M, W]
        normaliser = -jax.nn.logsumexp(-0.5 * gap**2, -1)
        lone = -jnp.log(jnp.asarray(self.num_leg_widths, dtype))
        return jnp.where(leg_active, jnp.where(held, normaliser, lone), 0.0)

    def summary(self) -> list[dict]:
        prior = np.exp(np.asarray(self.log_prior))
        return [dict(name=n, width=float(s[0]), breadth=float(s[1]), leg_width=float(s[2]), prior=float(p))
                for n, s, p in zip(self.names, np.asarray(self.sizes), prior)]


def two_table_sizes(leg_width: float = 0.5) -> TableClasses:
    """The rival sizes the mapping run assumes when it is told none: the paper's
    6 x 4 dm table and a larger 8 x 5 dm one, equally likely."""
    return TableClasses.of([[6.0, 4.0, leg_width], [8.0, 5.0, leg_width]], names=("table 6x4", "table 8x5"))


def tables_and_chairs(leg_width: float = 0.5, chair=(4.0, 4.0, 0.3)) -> TableClasses:
    """The two table sizes and a chair (a square frame with thinner legs), equally likely."""
    return TableClasses.of([[6.0, 4.0, leg_width], [8.0, 5.0, leg_width], list(chair)],
                           names=("table 6x4", "table 8x5", "chair"))
