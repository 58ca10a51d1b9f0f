"""Model constants of the hierarchical object model, in one frozen pytree.

Length unit: the **decimetre** (1 unit = 10 cm) throughout the simulation, so the
paper's noise figures read naturally: realistic sigma_r = 0.1 dm = 1 cm, very noisy
0.5 dm = 5 cm, against 16 cm whiskers on a 33 cm robot. Angles are radians.

Fields are array leaves (not static), so a batch of parameter sets can be
``vmap``-ed over, e.g. a sweep of sensor noise levels.
"""

from __future__ import annotations

import math

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
from jaxtyping import Array, ArrayLike, Float

_SIGMAS = ("sigma_p", "sigma_theta", "sigma_r", "sigma_w", "sigma_tau")
_EPSILONS = ("eps_a", "eps_o", "eps_c")
_POSITIVE = ("c_T", "c_L", "c_S", "alpha", "alpha_S", "delta3", "table_width", "table_breadth", "leg_width")


class ModelParams(eqx.Module):
    """Every constant of the table -> leg -> shapelet model (MODEL.md section 4-5).

    Origins (paper section 3.3 unless stated):
      c_T = 0.4, c_L = 0.1, c_S = 0.05   null priors, eqs. 7, 13, 14 (paper values).
      alpha, alpha_S                      normalisers of eqs. 9 and 11 (not printed). Readings:
                                          alpha_S = 1 / (2 pi sigma_r sigma_theta), the
                                          Gaussian normaliser of the perimeter distance and
                                          normal, so that one or two shapelets can support a
                                          leg, as the paper's maps need; alpha = 1.5, set by
                                          hand as the paper set its free constants: a table
                                          then needs two seen legs (a Gaussian normaliser,
                                          ~16, makes every seen leg grow a table with three
                                          hallucinated legs; 1 rarely believes two). The
                                          fused map, whose free space stands against
                                          hallucinated legs, uses 5 (FUSED_ALPHA).
      sigma_r = 0.2, sigma_theta = pi/32  likelihood noise (paper values).
      sigma_p = 0.2                       leg-at-corner spread of eq. 10 (not printed;
                                          reading: the same as sigma_r).
      sigma_w = 0.1, sigma_tau = 1        leg width / texture spread (not printed; reading).
      eps_a = 0.3, eps_o = 0.1, eps_c = 0.1  penalty constants (printed as 0.3, 0.1, 0.1;
                                          reading: missing legs, overlap, corner clash).
      delta3 = 0.4                        pose-box volume turning densities into
                                          probabilities, eq. 28 (paper value).
      table_width = 6, table_breadth = 4, leg_width = 0.5  dm; leg centres sit at the
                                          corners of the width x breadth rectangle
                                          (the paper gives no sizes; chosen for its Fig. 6).
    """

    c_T: Float[ArrayLike, ""] = 0.4
    c_L: Float[ArrayLike, ""] = 0.1
    c_S: Float[ArrayLike, ""] = 0.05
    alpha: Float[ArrayLike, ""] = 1.5
    alpha_S: Float[ArrayLike, ""] = 1 / (2 * math.pi * 0.2 * (math.pi / 32))
    sigma_p: Float[ArrayLike, ""] = 0.2
    sigma_theta: Float[ArrayLike, ""] = math.pi / 32
    sigma_r: Float[ArrayLike, ""] = 0.2
    sigma_w: Float[ArrayLike, ""] = 0.1
    sigma_tau: Float[ArrayLike, ""] = 1.0
    eps_a: Float[ArrayLike, ""] = 0.3
    eps_o: Float[ArrayLike, ""] = 0.1
    eps_c: Float[ArrayLike, ""] = 0.1
    delta3: Float[ArrayLike, ""] = 0.4
    table_width: Float[ArrayLike, ""] = 6.0
    table_breadth: Float[ArrayLike, ""] = 4.0
    leg_width: Float[ArrayLike, ""] = 0.5

    def __check_init__(self):
        for name in _SIGMAS + _POSITIVE + _EPSILONS:
            value = getattr(self, name)
            if isinstance(value, jax.core.Tracer):
                continue
            v = np.asarray(value)
            if not np.all(np.isfinite(v)):
                raise ValueError(f"ModelParams.{name} must be finite, got {value!r}")
            if name in _EPSILONS:
                if np.any(v <= 0) or np.any(v > 1):
                    raise ValueError(f"ModelParams.{name} must lie in (0, 1], got {value!r}")
            elif np.any(v <= 0):
                raise ValueError(f"ModelParams.{name} must be positive, got {value!r}")

    @classmethod
    def paper(cls, **overrides) -> "ModelParams":
        """The paper's values (see the class docstring for each origin); the shapelet normaliser
        follows any overridden sigmas unless given itself."""
        sigma_r = overrides.get("sigma_r", 0.2)
        sigma_theta = overrides.get("sigma_theta", math.pi / 32)
        overrides.setdefault("alpha_S", 1 / (2 * math.pi * sigma_r * sigma_theta))
        return cls(**overrides)

    def replace(self, **changes) -> "ModelParams":
        """A copy with some fields changed (validated again)."""
        fields = {f: getattr(self, f) for f in self.__dataclass_fields__}
        fields.update(changes)
        return type(self)(**fields)

    @property
    def table_size(self) -> Float[Array, "3"]:
        """``(width, breadth, leg_width)`` of the default table."""
        return jnp.stack([jnp.asarray(self.table_width), jnp.asarray(self.table_breadth), jnp.asarray(self.leg_width)])
