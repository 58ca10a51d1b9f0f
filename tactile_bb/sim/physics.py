"""Two backends for one whisker model: the C engine and MJX.

Both take the same inputs, the obstacle's pose in the follicle frame at every
physics step, and return the same arrays: base deflection ``[runs, samples, 2]``
(radians, channel 0 horizontal, channel 1 vertical) at the sensor rate. Each run is
one whisker; a robot's whiskers are separate runs sharing its motion.

MJX has two implementations: JAX's (any device) and MuJoCo Warp's (GPU; warp-lang).
Warp keeps contacts in buffers of fixed size shared by the batch's worlds, so
``warp_capacity`` sizes them from the model for the batch, and an overflow raises
``PhysicsOverflowError`` instead of silently dropping contacts.
"""

from __future__ import annotations

import functools
import os
from dataclasses import dataclass
from typing import Literal

import numpy as np

from tactile_bb.sim.whisker import WALL, Obstacle, WhiskerSpec, whisker_model

Backend = Literal["c", "mjx", "auto"]
ADC_BITS = 16
FULL_SCALE_RAD = 0.1  # the sensor's range of base deflection, +-
SENSED_JOINTS = ("hinge0_z", "hinge0_y")  # the base hinge's two axes: horizontal, vertical


def _check_poses(obstacle_pos, obstacle_quat, spec: WhiskerSpec):
    obstacle_pos, obstacle_quat = np.asarray(obstacle_pos, float), np.asarray(obstacle_quat, float)
    if obstacle_pos.ndim != 3 or obstacle_pos.shape[-1] != 3:
        raise ValueError(f"obstacle_pos must be [runs, steps, 3], got shape {obstacle_pos.shape}")
    if obstacle_quat.shape != obstacle_pos.shape[:2] + (4,):
        raise ValueError(f"obstacle_quat must be [runs, steps, 4] matching obstacle_pos, got {obstacle_quat.shape}")
    if obstacle_pos.shape[1] % spec.substeps:
        raise ValueError(f"obstacle_pos steps ({obstacle_pos.shape[1]}) must be a multiple of {spec.substeps} "
                         "physics steps per sample")
    if not (np.all(np.isfinite(obstacle_pos)) and np.all(np.isfinite(obstacle_quat))):
        raise ValueError("obstacle_pos and obstacle_quat must be finite")
    return obstacle_pos, obstacle_quat


def rollout_c(spec: WhiskerSpec, obstacle_pos, obstacle_quat, obstacle: Obstacle = WALL,
              num_threads: int | None = None) -> np.ndarray:
    """Batched C rollouts (``mujoco.rollout``, one thread per core): ``[runs, samples, 2]``."""
    import mujoco
    from mujoco import rollout

    obstacle_pos, obstacle_quat = _check_poses(obstacle_pos, obstacle_quat, spec)
    model = whisker_model(spec, obstacle)
    runs = obstacle_pos.shape[0]
    num_threads = max(1, min(num_threads or os.cpu_count() or 1, runs))
    datas = [mujoco.MjData(model) for _ in range(num_threads)]
    spec_bits = mujoco.mjtState.mjSTATE_FULLPHYSICS
    state0 = np.empty(mujoco.mj_stateSize(model, spec_bits))
    mujoco.mj_getState(model, datas[0], state0, spec_bits)
    control_bits = mujoco.mjtState.mjSTATE_MOCAP_POS | mujoco.mjtState.mjSTATE_MOCAP_QUAT
    control = np.concatenate([obstacle_pos, obstacle_quat], -1)
    state, _ = rollout.rollout(model, datas, np.tile(state0, (runs, 1)), control, control_spec=control_bits)
    # Row t of ``state`` is the state after step t, read from its qpos: the rollout's
    # sensordata row t was computed at the start of step t, one step behind (and MJX).
    qpos = state[..., mujoco.mj_stateSize(model, mujoco.mjtState.mjSTATE_TIME):][..., _sensed_qpos(model)]
    # A sample is read after its last substep.
    return qpos[:, spec.substeps - 1::spec.substeps]


def _sensed_qpos(model) -> np.ndarray:
    """qpos addresses of the joints the base sensor reads (horizontal, vertical)."""
    import mujoco

    ids = [mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, name) for name in SENSED_JOINTS]
    return model.jnt_qposadr[ids]


# The most contacts MuJoCo's collision function for a pair of primitive geom types
# returns (MuJoCo Warp's primitive narrowphase mirrors the C engine's); any other
# pair (meshes, SDFs, convex fallbacks) is bounded by ``mjMAXCONPAIR``.
_PAIR_CONTACTS = {("plane", "sphere"): 1, ("plane", "capsule"): 2, ("plane", "ellipsoid"): 1,
                  ("plane", "cylinder"): 4, ("plane", "box"): 4, ("sphere", "sphere"): 1,
                  ("sphere", "capsule"): 1, ("sphere", "cylinder"): 1, ("sphere", "box"): 1,
                  ("capsule", "capsule"): 2, ("capsule", "box"): 2, ("box", "box"): 8}
_PRIMITIVES = ("plane", "sphere", "capsule", "ellipsoid", "cylinder", "box")
# MuJoCo Warp's per-world overflow bits that mean results were dropped (capacities)
# or are invalid (a bad acceleration). The solver's iteration limits are not among
# them: the C engine stops at the same limits without a word.
_OVERFLOW_BITS = {"nefc (njmax)": 1 << 0, "njmax_nnz": 1 << 1, "broadphase (naconmax)": 1 << 2,
                  "narrowphase (naconmax)": 1 << 3, "ccd (naccdmax)": 1 << 4, "height field": 1 << 5,
                  "contact match": 1 << 6, "EPA horizon": 1 << 8, "tactile pairs": 1 << 11,
                  "bad qacc": 1 << 12}


class PhysicsOverflowError(RuntimeError):
    """A Warp rollout overflowed a capacity: some contacts or constraints were dropped."""


@dataclass(frozen=True)
class WarpCapacity:
    """MuJoCo Warp's buffers for a batch of ``runs`` worlds: ``naconmax`` contacts over
    all worlds (MJX cannot know the vmapped batch, so it is told) and ``njmax``
    constraint rows per world."""

    contacts_per_world: int
    njmax: int
    runs: int

    @property
    def naconmax(self) -> int:
        return self.contacts_per_world * self.runs


def warp_capacity(model, runs: int) -> WarpCapacity:
    """Capacities that no state of ``model`` can overflow, for ``runs`` worlds.

    The rule: every candidate geom pair (the explicit ``<pair>``s, plus the
    contype/conaffinity-filtered pairs of geoms on different bodies) touching at once,
    each with its primitive collision's most contacts (``_PAIR_CONTACTS``); each contact
    a pyramidal cone's ``2 (condim - 1)`` rows (``condim`` if elliptic, 1 if frictionless);
    plus every limited joint and tendon, each dof with friction loss, and six rows per
    equality constraint."""
    import mujoco

    if runs < 1:
        raise ValueError(f"runs must be >= 1, got {runs}")
    max_pair = int(mujoco.mjMAXCONPAIR)

    def pair_contacts(g1, g2):
        a, b = (mujoco.mjtGeom(int(model.geom_type[g])).name.removeprefix("mjGEOM_").lower() for g in (g1, g2))
        if a not in _PRIMITIVES or b not in _PRIMITIVES:
            return max_pair
        return _PAIR_CONTACTS.get(tuple(sorted((a, b), key=_PRIMITIVES.index)), max_pair)

    def rows(condim):
        return 1 if condim == 1 else (condim if model.opt.cone == mujoco.mjtCone.mjCONE_ELLIPTIC else 2 * (condim - 1))

    contacts = efc = 0
    for i in range(model.npair):
        n = pair_contacts(model.pair_geom1[i], model.pair_geom2[i])
        contacts, efc = contacts + n, efc + n * rows(int(model.pair_dim[i]))
    body = model.geom_bodyid
    for g1 in range(model.ngeom):
        for g2 in range(g1 + 1, model.ngeom):
            if body[g1] != body[g2] and (model.geom_contype[g1] & model.geom_conaffinity[g2]
                                         or model.geom_contype[g2] & model.geom_conaffinity[g1]):
                n = pair_contacts(g1, g2)
                condim = max(int(model.geom_condim[g1]), int(model.geom_condim[g2]))
                contacts, efc = contacts + n, efc + n * rows(condim)
    efc += int(model.jnt_limited.sum()) + int(model.tendon_limited.sum()) + 6 * model.neq
    efc += int((model.dof_frictionloss > 0).sum())
    return WarpCapacity(max(contacts, 1), max(efc, 1), int(runs))


def on_gpu() -> bool:
    import jax

    return jax.devices()[0].platform == "gpu"


def default_mjx_impl() -> str:
    """MJX's implementation where it runs: Warp on a GPU when warp-lang is installed
    (the faster there, measured in ``benchmarks/RESULTS.md``), JAX otherwise."""
    import importlib.util

    return "warp" if on_gpu() and importlib.util.find_spec("warp") is not None else "jax"


@functools.lru_cache(maxsize=16)
def mjx_rollout_fn(spec: WhiskerSpec, obstacle: Obstacle = WALL, impl: str | None = None, runs: int | None = None):
    """A jitted ``(obstacle_pos [runs, steps, 3], obstacle_quat [runs, steps, 4]) ->
    (deflection [runs, samples, 2], overflow [runs])`` for MJX: ``vmap`` over runs of a
    ``lax.scan`` over samples of ``mjx.step`` substeps. ``impl`` picks MJX's
    implementation (``"jax"`` or ``"warp"``; default ``default_mjx_impl()``). Warp's
    buffers are sized for ``runs`` worlds (``warp_capacity``), so its function takes
    exactly that many; ``overflow`` holds each world's Warp overflow bits (0 for JAX),
    which ``rollout_mjx`` turns into an error."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    impl = impl or default_mjx_impl()
    if impl not in ("jax", "warp"):
        raise ValueError(f"impl must be 'jax' or 'warp', got {impl!r}")
    model = whisker_model(spec, obstacle)
    mx = mjx.put_model(model, impl=impl)
    if impl == "warp":
        if runs is None:
            raise ValueError("runs: the Warp implementation sizes its contact buffers for the batch; give runs")
        capacity = warp_capacity(model, runs)
        data0 = mjx.make_data(model, impl="warp", naconmax=capacity.naconmax, njmax=capacity.njmax)
    else:
        data0 = mjx.make_data(mx)
    hinge_h, hinge_v = (int(i) for i in _sensed_qpos(model))

    def one_run(pos, quat):
        def sample(data, inputs):
            def substep(data, step_inputs):
                p, q = step_inputs
                data = data.replace(mocap_pos=p[None].astype(data.mocap_pos.dtype),
                                    mocap_quat=q[None].astype(data.mocap_quat.dtype))
                return mjx.step(mx, data), None

            data, _ = jax.lax.scan(substep, data, inputs)
            return data, jnp.stack([data.qpos[hinge_h], data.qpos[hinge_v]])

        k = spec.substeps
        shaped = (pos.reshape(-1, k, 3), quat.reshape(-1, k, 4))
        data, out = jax.lax.scan(sample, data0, shaped)
        # Warp ORs a world's overflow bits over every step and never clears them.
        overflow = data._impl.overflow if impl == "warp" else jnp.zeros((), jnp.int32)
        return out, overflow

    batched = jax.jit(jax.vmap(one_run))
    if impl != "warp":
        return batched

    def exactly_runs(pos, quat):
        if pos.shape[0] != runs:
            raise ValueError(f"obstacle_pos: this Warp rollout is sized for {runs} runs, got {pos.shape[0]}")
        return batched(pos, quat)

    return exactly_runs


def check_overflow(overflow, impl: str) -> None:
    """Raise ``PhysicsOverflowError`` naming the overflowed capacities if any world of a
    rollout set a capacity bit in ``overflow [runs]``."""
    overflow = np.asarray(overflow).astype(np.int64).reshape(-1)
    hit = [name for name, bit in _OVERFLOW_BITS.items() if np.any(overflow & bit)]
    if hit:
        worlds = int(np.count_nonzero(overflow & sum(_OVERFLOW_BITS.values())))
        raise PhysicsOverflowError(f"MJX ({impl}) overflowed {', '.join(hit)} in {worlds} of {overflow.size} runs: "
                                   "contacts or constraints were dropped")


def rollout_mjx(spec: WhiskerSpec, obstacle_pos, obstacle_quat, obstacle: Obstacle = WALL,
                impl: str | None = None) -> np.ndarray:
    """The same rollouts through MJX: ``[runs, samples, 2]``. Batches are padded to a
    power of two (repeating the last run) so that a few programs serve every size;
    an overflow raises ``PhysicsOverflowError``."""
    obstacle_pos, obstacle_quat = _check_poses(obstacle_pos, obstacle_quat, spec)
    impl = impl or default_mjx_impl()
    runs = obstacle_pos.shape[0]
    if runs == 0:
        return np.zeros((0, obstacle_pos.shape[1] // spec.substeps, 2))
    padded = 1 << (runs - 1).bit_length()
    pad = [(0, padded - runs), (0, 0), (0, 0)]
    obstacle_pos, obstacle_quat = np.pad(obstacle_pos, pad, mode="edge"), np.pad(obstacle_quat, pad, mode="edge")
    fn = mjx_rollout_fn(spec, obstacle, impl, padded if impl == "warp" else None)
    deflection, overflow = fn(np.asarray(obstacle_pos, np.float32), np.asarray(obstacle_quat, np.float32))
    check_overflow(overflow, impl)
    return np.asarray(deflection)[:runs]


def rollout(spec: WhiskerSpec, obstacle_pos, obstacle_quat, obstacle: Obstacle = WALL,
            backend: str = "c") -> np.ndarray:
    """Base deflection ``[runs, samples, 2]`` (rad) from either backend: ``"c"``, ``"mjx"``
    (``default_mjx_impl()``), or ``"auto"``: MJX on a GPU, the C engine otherwise."""
    if backend == "auto":
        backend = "mjx" if on_gpu() else "c"
    if backend == "c":
        return rollout_c(spec, obstacle_pos, obstacle_quat, obstacle)
    if backend == "mjx":
        return rollout_mjx(spec, obstacle_pos, obstacle_quat, obstacle)
    raise ValueError(f"backend must be 'c', 'mjx' or 'auto', got {backend!r}")


def read_sensor(rng: np.random.Generator, deflection, full_scale: float = FULL_SCALE_RAD, noise_counts: float = 3.0) -> np.ndarray:
    """The Hall sensor: Gaussian noise of ``noise_counts`` ADC counts, then 16-bit
    quantisation over +-``full_scale`` rad; returns counts as float (clipped at full scale)."""
    if full_scale <= 0 or noise_counts < 0:
        raise ValueError("full_scale must be positive and noise_counts non-negative")
    half_range = 2 ** (ADC_BITS - 1)
    counts = np.asarray(deflection) / full_scale * half_range
    counts = counts + noise_counts * rng.standard_normal(counts.shape)
    return np.clip(np.round(counts), -half_range, half_range - 1)


def counts_to_radians(counts, full_scale: float = FULL_SCALE_RAD) -> np.ndarray:
    return np.asarray(counts) * full_scale / 2 ** (ADC_BITS - 1)


def planar_quat(yaw) -> np.ndarray:
    """MuJoCo (w, x, y, z) quaternions of rotations by ``yaw`` about z."""
    yaw = np.asarray(yaw, float)
    return np.stack([np.cos(yaw / 2), np.zeros_like(yaw), np.zeros_like(yaw), np.sin(yaw / 2)], -1)


