"""Two backends for one whisker model: the C engine and MJX.

Both take the same inputs, the obstacle's pose in the follicle frame at every
physics step, and return the same arrays: base deflection ``[runs, samples, 2]``
(radians, channel 0 horizontal, channel 1 vertical) at the sensor rate. Each run is
one whisker; a robot's whiskers are separate runs sharing its motion.
"""

from __future__ import annotations

import os
from typing import Literal

import numpy as np

from tactile_bb.sim.whisker import WALL, Obstacle, WhiskerSpec, whisker_model

Backend = Literal["c", "mjx"]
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


def mjx_rollout_fn(spec: WhiskerSpec, obstacle: Obstacle = WALL, impl: str | None = None):
    """A jitted ``(obstacle_pos, obstacle_quat) -> deflection`` for MJX: ``vmap`` over runs of a
    ``lax.scan`` over samples of ``mjx.step`` substeps. ``impl`` picks MJX's implementation
    (``"jax"`` or ``"warp"``; default JAX)."""
    import jax
    import jax.numpy as jnp
    from mujoco import mjx

    model = whisker_model(spec, obstacle)
    mx = mjx.put_model(model, impl=impl) if impl else mjx.put_model(model)
    data0 = mjx.make_data(mx)
    hinge_h, hinge_v = (int(i) for i in _sensed_qpos(model))

    def one_run(pos, quat):
        def sample(data, inputs):
            def substep(data, step_inputs):
                p, q = step_inputs
                data = data.replace(mocap_pos=p[None], mocap_quat=q[None])
                return mjx.step(mx, data), None

            data, _ = jax.lax.scan(substep, data, inputs)
            return data, jnp.stack([data.qpos[hinge_h], data.qpos[hinge_v]])

        k = spec.substeps
        shaped = (pos.reshape(-1, k, 3), quat.reshape(-1, k, 4))
        _, out = jax.lax.scan(sample, data0, shaped)
        return out

    return jax.jit(jax.vmap(one_run))


def rollout_mjx(spec: WhiskerSpec, obstacle_pos, obstacle_quat, obstacle: Obstacle = WALL,
                impl: str | None = None) -> np.ndarray:
    """The same rollouts through MJX (compiled once per spec and obstacle): ``[runs, samples, 2]``."""
    obstacle_pos, obstacle_quat = _check_poses(obstacle_pos, obstacle_quat, spec)
    fn = mjx_rollout_fn(spec, obstacle, impl)
    return np.asarray(fn(obstacle_pos, obstacle_quat))


def rollout(spec: WhiskerSpec, obstacle_pos, obstacle_quat, obstacle: Obstacle = WALL,
            backend: str = "c") -> np.ndarray:
    """Base deflection ``[runs, samples, 2]`` (rad) from either backend."""
    if backend == "c":
        return rollout_c(spec, obstacle_pos, obstacle_quat, obstacle)
    if backend == "mjx":
        return rollout_mjx(spec, obstacle_pos, obstacle_quat, obstacle)
    raise ValueError(f"backend must be 'c' or 'mjx', got {backend!r}")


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


