"""A tapered whisker as a MuJoCo chain of capsules on two-axis hinges.

SI units throughout the physics (metres, seconds, newtons, radians); datasets
report millimetres. The whisker lies along +x of its follicle frame, which sits at
the origin of the model; the robot's motion is applied to the obstacle instead
(the base moves kinematically and slowly, so the inertial loads this drops are
negligible). The first ``follicle_length`` of the whisker is held in the follicle.

Stiffness follows a tapered Euler-Bernoulli beam: the free length is cut into
``num_links`` segments, and the hinge pair of segment i sits at its midpoint with
stiffness ``E I(s_i) / segment_length`` (midpoint placement makes the chain's tip
compliance match the beam integral to 0.2% at 10 links, where hinges at segment
starts over-estimate it by 39%). The base sensor reads the first hinge pair, whose
angle is the base moment over its stiffness: channel 0 is horizontal deflection
(about z), channel 1 vertical (about y).

Real whisker tips are so light that their local modes ring at tens of kHz; each
hinge gets an armature that caps its local frequency at ``max_frequency_hz`` so an
explicit step of ``timestep`` is stable, with damping at ``damping_ratio`` of
critical. The quasi-static bending a body whisk produces is unaffected.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Obstacle:
    """A kinematic obstacle: a ``"box"`` (half sizes, m) or an upright ``"capsule"``
    (radius, half length)."""

    shape: str
    size: tuple[float, ...]

    def __post_init__(self):
        if self.shape not in ("box", "capsule"):
            raise ValueError(f"obstacle shape must be 'box' or 'capsule', got {self.shape!r}")
        if len(self.size) != (3 if self.shape == "box" else 2) or min(self.size) <= 0:
            raise ValueError(f"obstacle size {self.size} does not fit a {self.shape}")


WALL = Obstacle("box", (0.01, 1.0, 0.15))  # a wall, long and high against a 0.14 m whisker
LEG = Obstacle("box", (0.025, 0.025, 0.15))  # the paper's 5 cm square table leg
# A thin round post for contacts at a chosen radius: capsule pairs are robust where a
# thin box lets a whisker pressed past its centre line slip through.
POLE = Obstacle("capsule", (0.002, 0.15))


@dataclass(frozen=True)
class WhiskerSpec:
    """Geometry, material and numerics of one whisker (SI units)."""

    total_length: float = 0.160
    follicle_length: float = 0.020
    base_radius: float = 0.725e-3
    tip_radius: float = 0.15e-3
    num_links: int = 10
    youngs_modulus: float = 3.0e9  # Pa; a nylon-like polymer (stated, not given by the paper)
    density: float = 1150.0  # kg/m^3
    timestep: float = 2.5e-4  # s; two physics steps per 2 kHz sample
    sample_rate: float = 2000.0  # Hz, the paper's sensor rate
    max_frequency_hz: float = 80.0
    damping_ratio: float = 0.5
    friction: float = 0.2

    def __post_init__(self):
        for name in ("total_length", "base_radius", "tip_radius", "youngs_modulus", "density", "timestep",
                     "sample_rate", "max_frequency_hz", "damping_ratio"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be positive and finite, got {value}")
        if not 0 <= self.follicle_length < self.total_length:
            raise ValueError(f"follicle_length must lie in [0, total_length), got {self.follicle_length}")
        if self.tip_radius > self.base_radius:
            raise ValueError("tip_radius must not exceed base_radius")
        if self.num_links < 2:
            raise ValueError(f"num_links must be >= 2, got {self.num_links}")
        if self.substeps < 1 or abs(self.substeps * self.timestep * self.sample_rate - 1) > 1e-9:
            raise ValueError("timestep must divide the sample period 1/sample_rate")

    def replace(self, **changes) -> "WhiskerSpec":
        return dataclasses.replace(self, **changes)

    @property
    def free_length(self) -> float:
        return self.total_length - self.follicle_length

    @property
    def segment_length(self) -> float:
        return self.free_length / self.num_links

    @property
    def substeps(self) -> int:
        """Physics steps per sensor sample."""
        return int(round(1.0 / (self.sample_rate * self.timestep)))

    def radius(self, s):
        """Radius (m) at arc length ``s`` (m) from the base of the whole whisker."""
        return self.base_radius + (self.tip_radius - self.base_radius) * np.asarray(s) / self.total_length

    def second_moment(self, s):
        """Area moment of inertia pi r^4 / 4 (m^4) at arc length ``s``."""
        return math.pi * self.radius(s) ** 4 / 4

    def hinge_positions(self) -> np.ndarray:
        """Arc lengths (m) of the hinge pairs: the midpoints of the segments."""
        return self.follicle_length + (np.arange(self.num_links) + 0.5) * self.segment_length

    def hinge_stiffness(self) -> np.ndarray:
        """Rotational stiffness (N m / rad) of each hinge pair."""
        return self.youngs_modulus * self.second_moment(self.hinge_positions()) / self.segment_length


def beam_tip_deflection(spec: WhiskerSpec, force: float, load_at: float | None = None) -> float:
    """Small-deflection displacement (m) at ``load_at`` (arc length, default the tip) of the
    tapered cantilever under a point ``force`` (N) there: int (a - s)^2 F / (E I(s)) ds."""
    from scipy.integrate import quad  # not at import: the mapping path does not need SciPy

    a = spec.total_length if load_at is None else load_at
    value, _ = quad(lambda s: (a - s) ** 2 / (spec.youngs_modulus * spec.second_moment(s)),
                    spec.follicle_length, a, limit=200)
    return force * value


def whisker_mjcf(spec: WhiskerSpec, obstacle: Obstacle = WALL) -> str:
    """MJCF of the whisker and one kinematic (mocap) obstacle.

    No plugins or flex elements (MJX supports neither); collisions are only the
    listed whisker-segment / obstacle pairs.
    """
    hinges = spec.hinge_positions()
    stiffness = spec.hinge_stiffness()
    omega = 2 * math.pi * spec.max_frequency_hz
    armature = stiffness / omega**2
    damping = 2 * spec.damping_ratio * np.sqrt(stiffness * armature)
    ends = np.append(hinges, spec.total_length)
    size = " ".join(f"{v:.6g}" for v in obstacle.size)

    def capsule(name, start, stop, origin):
        r = float(spec.radius((start + stop) / 2))
        return (f'<geom name="{name}" type="capsule" fromto="{start - origin:.6g} 0 0 {stop - origin:.6g} 0 0" '
                f'size="{r:.6g}" density="{spec.density}" contype="0" conaffinity="0"/>')

    body = ""
    for i in reversed(range(spec.num_links)):
        s = hinges[i]
        parent_origin = hinges[i - 1] if i else 0.0
        joints = "".join(
            f'<joint name="hinge{i}_{axis}" type="hinge" axis="{vec}" stiffness="{stiffness[i]:.6g}" '
            f'damping="{damping[i]:.6g}" armature="{armature[i]:.6g}"/>'
            for axis, vec in (("z", "0 0 1"), ("y", "0 1 0")))
        body = (f'<body name="link{i}" pos="{s - parent_origin:.6g} 0 0">{joints}'
                f'{capsule(f"seg{i}", s, ends[i + 1], s)}{body}</body>')
    root = capsule("seg_root", spec.follicle_length, hinges[0], 0.0)
    # The default contact time constant (20 ms) is far softer than a whisker's light
    # links: the obstacle would pass through. 8 physics steps keeps it stable.
    timeconst = 8 * spec.timestep
    pairs = "".join(f'<pair geom1="seg{i}" geom2="obstacle" condim="3" solref="{timeconst:.6g} 1" '
                    f'friction="{spec.friction} {spec.friction} 0.005 0.0001 0.0001"/>'
                    for i in range(spec.num_links))
    return f"""<mujoco model="whisker">
  <option timestep="{spec.timestep}" gravity="0 0 0" integrator="implicitfast"/>
  <worldbody>
    <body name="follicle">{root}{body}</body>
    <body name="obstacle_body" mocap="true" pos="10 0 0">
      <geom name="obstacle" type="{obstacle.shape}" size="{size}" contype="0" conaffinity="0" rgba="0.6 0.5 0.4 1"/>
    </body>
  </worldbody>
  <contact>{pairs}</contact>
  <sensor>
    <jointpos name="deflection_horizontal" joint="hinge0_z"/>
    <jointpos name="deflection_vertical" joint="hinge0_y"/>
  </sensor>
</mujoco>"""


def whisker_model(spec: WhiskerSpec = WhiskerSpec(), obstacle: Obstacle = WALL):
    """The compiled ``mujoco.MjModel`` of ``whisker_mjcf``."""
    import mujoco

    return mujoco.MjModel.from_xml_string(whisker_mjcf(spec, obstacle))
