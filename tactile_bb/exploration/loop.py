"""Closed-loop active mapping on the fused map (paper §2.9 and §3.4, and better).

The robot moves on the paper's pose grid (positions x compass headings): from its
position it may turn on the spot or drive to a position at most ``step`` grid steps
away (Chebyshev), never into a pose whose body would overlap a leg and never along a
path that touches one (the world's obstacles, which its bumpers would meet; the map
is not consulted). Table tops stand above the body, as on the paper's pose grid;
``table_tops_block`` makes them obstacles too. At each pose it whisks, the
fused map updates incrementally (``FusedMapper.update_visited``: the chains warm-start
from the last update, one compiled run for the whole loop), and a policy picks the
next pose among the reachable ones not yet visited:

- ``random``: uniformly;
- ``coverage``: the nearest (turning on the spot first), the baseline that sweeps
  the arena cell by cell;
- ``paper``: the paper's estimator, a high-temperature phase (``hot_beta`` for
  ``hot_steps`` steps from the chains' states), the samples' table grid around the
  robot, and the largest magnitude of eq. 36 per candidate position
  (``occupancy.paper_entropy_change``); the heading at random;
- ``corrected``: the expected information of each candidate whisk over the fused
  map's beta = 1 samples, free space and unexplored space included
  (``information.whisk_information``; the samples' lone legs at the map's wall
  pieces left out, ``wall_gap``), plus what lies beyond the move: the unexplored
  space of the unvisited poses, discounted per move needed to reach them
  (``frontier_discount``, ``PoseGraph.frontier_pull``).

When every reachable pose has been visited, each policy drives one step along the
shortest path to the nearest unvisited pose. A decision costs one update of the map
(``settings.fused``: one round) and the policy's scoring; both are timed.
"""

from __future__ import annotations

import dataclasses
import math
import time
from collections import deque
from dataclasses import dataclass, field

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from tactile_bb.exported import exported_jit
from tactile_bb.exploration.information import (FAR, lone_legs_off_walls, predicted_touches, unseen_areas,
                                                unseen_entropy, whisk_information, world_legs)
from tactile_bb.exploration.occupancy import foveal_cells, leg_present, paper_entropy_change, table_occupancy
from tactile_bb.inference.fused import FusedProblem, run_fused
from tactile_bb.mapping.fused import FusedMapper, FusedSettings
from tactile_bb.sim.arena import Arena
from tactile_bb.sim.contacts import Robot

POLICIES = ("random", "coverage", "paper", "corrected")


def _loop_fused() -> FusedSettings:
    # Told the arena's table size: the policies' predictions read it too (rival sizes
    # in exploration are not built yet).
    return FusedSettings(num_chains=4, num_rungs=2, num_samples=20, thin=10, burn_in=0.25, min_rounds=1, max_rounds=1,
                         grid=(15, 15, 4), table_sizes=None)


@dataclass(frozen=True)
class ExploreSettings:
    """Settings of a closed-loop run (lengths in dm, entropies in nats).

    ``num_poses`` whisks from a start drawn from the seed; moves of at most ``step``
    grid positions; ``fused`` sizes each update of the map (one round each).
    ``hot_beta`` and ``hot_steps`` are the paper's high-temperature phase, on a
    foveal grid of ``foveal_half_width`` with cells of ``foveal_resolution``; a
    candidate position's leg state is a leg within the whiskers' reach of it.
    ``leg_density`` (legs per dm^2) is the prior of objects in unexplored space
    (six 4-legged tables in a 30 x 30 dm arena, the random arenas' density); the
    whisks are predicted with ``prediction_sweep_samples`` angles per sweep.
    ``table_tops_block`` makes table tops obstacles too; by default, as on the
    paper's pose grid, the robot fits under a table top and only legs block it.
    ``frontier_discount`` (per move, in [0, 1)) weighs what the ``corrected`` policy
    could see beyond its next move (``frontier_pull``); 0 makes it greedy. Its
    worlds leave out the lone legs within ``wall_gap`` of the map's wall pieces
    (``lone_legs_off_walls``; 0 keeps them)."""

    num_poses: int = 200
    step: int = 1
    fused: FusedSettings = field(default_factory=_loop_fused)
    hot_beta: float = 1 / 7.5
    hot_steps: int = 20
    foveal_half_width: float = 6.0
    foveal_resolution: float = 0.5
    leg_density: float = 24 / 900
    prediction_sweep_samples: int = 9
    table_tops_block: bool = False
    frontier_discount: float = 0.9
    wall_gap: float = 0.6

    def __post_init__(self):
        for name in ("num_poses", "step", "hot_steps", "prediction_sweep_samples"):
            value = getattr(self, name)
            if isinstance(value, bool) or int(value) != value or value < 1:
                raise ValueError(f"ExploreSettings.{name} must be an integer >= 1, got {value!r}")
        if not 0 < self.hot_beta <= 1:
            raise ValueError(f"ExploreSettings.hot_beta must lie in (0, 1], got {self.hot_beta}")
        for name in ("foveal_half_width", "foveal_resolution"):
            if not getattr(self, name) > 0:
                raise ValueError(f"ExploreSettings.{name} must be > 0, got {getattr(self, name)}")
        if not 0 <= self.frontier_discount < 1:
            raise ValueError(f"ExploreSettings.frontier_discount must lie in [0, 1), got {self.frontier_discount}")
        if not (self.wall_gap >= 0 and math.isfinite(self.wall_gap)):
            raise ValueError(f"ExploreSettings.wall_gap must be finite and >= 0, got {self.wall_gap}")
        if not (self.leg_density >= 0 and math.isfinite(self.leg_density)):
            raise ValueError(f"ExploreSettings.leg_density must be finite and >= 0, got {self.leg_density}")

    @classmethod
    def fast(cls, **kw) -> "ExploreSettings":
        """A cheap setting for tests."""
        fused = FusedSettings(num_chains=2, num_rungs=2, num_samples=8, thin=5, burn_in=0.25, min_rounds=1,
                              max_rounds=1, grid=(10, 10, 4), table_sizes=None)
        return cls(**{"num_poses": 12, "fused": fused, "hot_steps": 5, "prediction_sweep_samples": 5, **kw})


def blocked_poses(arena: Arena, poses: np.ndarray, robot: Robot, table_tops_block: bool = False) -> np.ndarray:
    """``[P]`` poses the robot cannot stand at: its body would overlap a leg or lie
    outside the walls' box, or (``table_tops_block``) it would stand under a table."""
    legs = arena.leg_poses()
    reach = robot.radius + arena.leg_widths() / math.sqrt(2)  # [L], each leg's half-diagonal
    near_leg = np.zeros(len(poses), bool)
    if len(legs):
        near_leg = np.any(np.linalg.norm(poses[:, None, :2] - legs[None, :, :2], axis=-1) < reach, -1)
    xmin, xmax, ymin, ymax = arena.bounds
    outside = ((poses[:, 0] - robot.radius < xmin) | (poses[:, 0] + robot.radius > xmax)
               | (poses[:, 1] - robot.radius < ymin) | (poses[:, 1] + robot.radius > ymax))
    under = _under_table(arena, poses[:, :2]) if table_tops_block else np.zeros(len(poses), bool)
    return near_leg | under | outside


def _under_table(arena: Arena, points: np.ndarray) -> np.ndarray:
    out = np.zeros(len(points), bool)
    for table, (width, breadth), leg in zip(arena.tables, arena.sizes(), arena.table_legs()):
        c, s = math.cos(table[2]), math.sin(table[2])
        d = points - np.asarray(table[:2])
        out |= (np.abs(c * d[:, 0] + s * d[:, 1]) <= (width + leg) / 2) & (
            np.abs(c * d[:, 1] - s * d[:, 0]) <= (breadth + leg) / 2)
    return out


def path_clear(arena: Arena, start: np.ndarray, end: np.ndarray, robot: Robot, table_tops_block: bool = False,
               samples: int = 24) -> bool:
    """Whether the body can drive straight from ``start`` to ``end`` (dm) without
    touching a leg (or, with ``table_tops_block``, passing under a table)."""
    t = np.linspace(0.0, 1.0, samples)[:, None]
    points = start[None, :2] + t * (end[:2] - start[:2])[None]
    legs = arena.leg_poses()
    if len(legs) and np.any(np.linalg.norm(points[:, None] - legs[None, :, :2], axis=-1)
                            < robot.radius + arena.leg_widths() / math.sqrt(2)):
        return False
    return not (table_tops_block and _under_table(arena, points).any())


class PoseGraph:
    """The pose grid's positions and the moves between them (numpy, built once per
    arena): ``moves[i]`` the positions reachable from position ``i`` in one move."""

    def __init__(self, arena: Arena, poses: np.ndarray, robot: Robot, step: int, table_tops_block: bool = False):
        self.poses = poses
        self.position = np.unique(poses[:, :2], axis=0, return_inverse=True)[1].reshape(-1)  # pose -> position
        self.centres = np.zeros((self.position.max() + 1, 2))
        self.centres[self.position] = poses[:, :2]
        self.blocked = blocked_poses(arena, poses, robot, table_tops_block)
        free_position = np.zeros(len(self.centres), bool)
        free_position[self.position[~self.blocked]] = True
        xs, ys = np.unique(poses[:, 0]), np.unique(poses[:, 1])
        spacing = max(np.diff(xs).min() if len(xs) > 1 else 1.0, np.diff(ys).min() if len(ys) > 1 else 1.0)
        limit = step * spacing * (1 + 1e-6)
        self.moves = []
        for i, c in enumerate(self.centres):
            near = np.flatnonzero(np.all(np.abs(self.centres - c) <= limit, -1) & free_position)
            self.moves.append([int(j) for j in near
                               if j == i or (free_position[i] and path_clear(arena, c, self.centres[j], robot, table_tops_block))])
        width = max(len(m) for m in self.moves)
        # [positions, width]: each position's moves, padded with the position itself.
        self.neighbours = np.array([m + [i] * (width - len(m)) for i, m in enumerate(self.moves)], int)

    def frontier_pull(self, value: np.ndarray, discount: float) -> np.ndarray:
        """``[positions]``: the largest ``discount^d * value[q]`` over the poses ``q``
        (``value [P]``) that a position reaches in ``d + 1`` moves: what lies beyond
        its next move, discounted by the moves it costs to reach."""
        best = np.zeros(len(self.centres))
        np.maximum.at(best, self.position, np.where(self.blocked, 0.0, value))
        reach = best.copy()
        for _ in range(len(self.centres)):  # value iteration: converges within the graph's diameter
            grown = np.maximum(best, discount * reach[self.neighbours].max(1))
            if np.array_equal(grown, reach):
                break
            reach = grown
        return reach[self.neighbours].max(1)

    def candidates(self, current: int, visited: np.ndarray) -> np.ndarray:
        """Unvisited, unblocked poses one move from pose ``current``."""
        reach = np.isin(self.position, self.moves[self.position[current]]) & ~self.blocked & ~visited
        return np.flatnonzero(reach)

    def step_towards_unvisited(self, current: int, visited: np.ndarray) -> int | None:
        """The first pose on a shortest path (in moves) to the nearest unvisited
        pose, or None when every reachable pose is visited."""
        open_positions = set(self.position[~self.blocked & ~visited].tolist())
        start = int(self.position[current])
        parent = {start: start}
        queue = deque([start])
        while queue:
            i = queue.popleft()
            if i in open_positions and i != start:
                while parent[i] != start:
                    i = parent[i]
                standing = np.flatnonzero((self.position == i) & ~self.blocked)
                return int(standing[0])
            for j in self.moves[i]:
                if j not in parent:
                    parent[j] = i
                    queue.append(j)
        return None

    def start(self, key) -> int:
        """A start pose, uniformly among those from which another pose is reachable."""
        ok = np.flatnonzero(~self.blocked & np.array([len(self.moves[p]) > 1 for p in self.position]))
        if not len(ok):
            raise ValueError("the arena leaves the robot no pose with a move")
        return int(ok[int(jax.random.randint(key, (), 0, len(ok)))])


def _posterior_samples(samples, start: int, walls, wall_gap: float):
    """The beta = 1 samples of a run (``FusedSamples``) from record ``start`` on,
    flattened ``[S, ...]``: table poses and activity, leg poses and activity, the lone
    legs within ``wall_gap`` of the wall pieces ``walls`` inactive
    (``lone_legs_off_walls``)."""
    flat = lambda x: x[start:].reshape((-1,) + x.shape[2:])
    table_active, leg_pose = flat(samples.table_active), flat(samples.leg_pose)
    leg_active = lone_legs_off_walls(leg_pose, flat(samples.leg_active), flat(samples.leg_parent), table_active, walls,
                                     wall_gap)
    return flat(samples.table_pose), table_active, leg_pose, leg_active


def _map_walls(states, state_of_rung, wall_length: float) -> jnp.ndarray:
    """``[max_walls, 4]`` the wall pieces of a run's best beta = 1 chain (``states``, its
    ``state_of_rung``) as segments, the inactive ones far away (a fixed shape: one
    compilation for the loop)."""
    rows = state_of_rung[0] * state_of_rung.shape[1] + jnp.arange(state_of_rung.shape[1])
    best = rows[jnp.argmax(states.log_joint[rows])]
    pose, active = states.wall_pose[best], states.wall_active[best]
    half = wall_length / 2 * jnp.stack([-jnp.sin(pose[:, 2]), jnp.cos(pose[:, 2])], -1)
    ends = jnp.concatenate([pose[:, :2] - half, pose[:, :2] + half], -1)
    return jnp.where(active[:, None], ends, FAR)


# A whisk reaches only the objects near the robot: the nearest of each sample's legs
# and of the map's wall pieces are enough, and a sample with more of them within reach
# than kept is counted (``truncated``), not hidden.
NEAREST_LEGS = 48
NEAREST_WALLS = 48


# dm beyond twice a whisker's reach: more than a free-space cell's diagonal (the
# fused map's cells are 0.05 dm), within which a whisk's free cells may spill.
REFRESH_MARGIN = 0.25


def _nearest(points: jnp.ndarray, centre: jnp.ndarray, count: int):
    """Indices ``[..., count]`` of the ``count`` points ``[..., N, 2]`` nearest ``centre``
    and the distance of the first one left out (inf when none is)."""
    distance = jnp.linalg.norm(points - centre, axis=-1)
    count = min(count, distance.shape[-1])
    negative, index = jax.lax.top_k(-distance, min(count + 1, distance.shape[-1]))
    left_out = -negative[..., count] if negative.shape[-1] > count else jnp.full(distance.shape[:-1], jnp.inf)
    return index[..., :count], left_out


def _nearest_walls(walls, centre, reach):
    """The ``NEAREST_WALLS`` wall pieces ``[N, 4]`` nearest ``centre`` (by midpoint), and
    how many within ``reach`` were left out."""
    index, left_out = _nearest((walls[:, :2] + walls[:, 2:]) / 2, centre, NEAREST_WALLS)
    # A wall piece is 1.2 dm long: its midpoint may lie that much farther than its end.
    return walls[index], jnp.sum(left_out <= reach + 0.6)


@exported_jit
def _corrected_scores(robot: Robot, centre, poses, table_pose, table_active, leg_pose, leg_active, table_size, leg_width,
                      walls, seen, leg_density):
    legs, active = world_legs(table_pose, table_active, leg_pose, leg_active, table_size)
    legs = jnp.where(active[..., None], legs, FAR)
    reach = (jnp.max(jnp.linalg.norm(poses[:, :2] - centre, axis=-1)) + robot.radius + robot.whisker_length
             + leg_width / jnp.sqrt(2.0))
    leg_index, leg_left_out = _nearest(legs[..., :2], centre, NEAREST_LEGS)
    legs = jnp.take_along_axis(legs, leg_index[..., None], 1)
    active = jnp.take_along_axis(active, leg_index, 1)
    near_walls, walls_left_out = _nearest_walls(walls, centre, reach)
    touched = predicted_touches(robot, poses, legs, active, leg_width, near_walls)
    information = whisk_information(touched, unseen_areas(robot, poses, seen, near_walls), leg_density)
    return information, jnp.sum(leg_left_out <= reach) + walls_left_out


@exported_jit
def _unseen_information(robot: Robot, centre, poses, walls, seen, leg_density):
    """``[A]`` the information (nats) of each pose's whisk from the prior's objects in
    space no whisker has swept alone (``whisk_information`` without the map's
    samples), the wall pieces nearest ``centre`` occluding; and how many pieces within
    reach were left out (``_nearest_walls``)."""
    reach = jnp.max(jnp.linalg.norm(poses[:, :2] - centre, axis=-1)) + robot.radius + robot.whisker_length
    near_walls, walls_left_out = _nearest_walls(walls, centre, reach)
    return jnp.sum(unseen_entropy(unseen_areas(robot, poses, seen, near_walls), leg_density), -1), walls_left_out


@exported_jit
def _corrected_decision(robot: Robot, centre, poses, near_poses, samples, start: int, table_size, leg_width, states,
                        state_of_rung, wall_length: float, seen, leg_density, wall_gap: float):
    """The ``corrected`` policy's device work in one program (one dispatch, one wait):
    the whisk information of the candidates ``poses`` over the samples from record
    ``start`` on (their lone legs within ``wall_gap`` of a wall piece left out), and
    the unexplored-space information of ``near_poses`` (None: not wanted), both with
    the best chain's wall pieces; and how many objects within reach were left out."""
    walls = _map_walls(states, state_of_rung, wall_length)
    information, truncated = _corrected_scores(robot, centre, poses, *_posterior_samples(samples, start, walls, wall_gap),
                                               table_size, leg_width, walls, seen, leg_density)
    if near_poses is None:
        return information, None, truncated
    unseen, walls_left_out = _unseen_information(robot, centre, near_poses, walls, seen, leg_density)
    return information, unseen, truncated + walls_left_out


@exported_jit
def _paper_scores(cells, centres, table_pose, table_active, leg_pose, leg_active, table_size, leg_width, radius):
    occupied = table_occupancy(cells, table_pose, table_active, table_size, leg_width)
    state = leg_present(centres, leg_pose, leg_active, radius)
    return jnp.abs(paper_entropy_change(occupied, state))


def _pad(indices: np.ndarray, size: int) -> np.ndarray:
    """Candidate indices padded to a fixed ``size`` by repeating the first (scores of
    the padding are discarded): one compilation whatever the number of candidates."""
    return np.concatenate([indices, np.full(size - len(indices), indices[0])]).astype(int)


class Explorer:
    """One arena's closed loop: the world, the fused map along the way and the
    policies' scores. ``run(policy, key)`` returns the trajectory and the map's scores
    after every pose."""

    def __init__(self, arena: Arena, noise="realistic", seed: int = 0, settings: ExploreSettings = ExploreSettings(),
                 robot: Robot = Robot()):
        self.arena, self.noise, self.seed, self.settings, self.robot = arena, noise, seed, settings, robot
        self.prediction_robot = dataclasses.replace(robot, sweep_samples=settings.prediction_sweep_samples)
        self.mapper = FusedMapper(arena, noise, seed, settings.fused, robot=robot)
        self.graph = PoseGraph(arena, self.mapper.poses, robot, settings.step, settings.table_tops_block)
        self.max_candidates = max(len(m) for m in self.graph.moves) * int(np.max(np.bincount(self.graph.position)))
        self.truncated = 0  # samples whose whisk prediction left out an object within reach
        # A whisk frees space within reach of its pose, so it changes the unexplored
        # space of the poses within twice that (and a free cell's diagonal) only.
        self.refresh_distance = 2 * (robot.radius + robot.whisker_length) + REFRESH_MARGIN
        one_per_position = np.unique(self.graph.position, return_index=True)[1].tolist()
        self.max_refresh = max(len(self._near(i)) for i in one_per_position)
        self._unseen = None  # [P] each pose's information from unexplored space, kept up to date near the robot

    def reset(self) -> None:
        """Forget the map: a fresh mapper (the compiled programs are kept)."""
        self.mapper = FusedMapper(self.arena, self.noise, self.seed, self.settings.fused, robot=self.robot)
        self._unseen = None

    def _near(self, current: int) -> np.ndarray:
        """The poses whose unexplored space a whisk at pose ``current`` can change."""
        poses = self.mapper.poses
        return np.flatnonzero(np.linalg.norm(poses[:, :2] - poses[current, :2], axis=-1) <= self.refresh_distance)

    def scores(self, policy: str, key, current: int, candidates: np.ndarray, visited: np.ndarray | None = None
               ) -> np.ndarray:
        """Each candidate's score under ``policy`` (larger is chosen); ``visited [P]``
        the poses whisked so far (only ``current`` by default)."""
        s, mapper, poses = self.settings, self.mapper, self.mapper.poses
        # Drawn at one shape: a shape per number of candidates would compile each.
        k_draw, key = jax.random.split(key)
        draw = np.asarray(jax.random.uniform(k_draw, (self.max_candidates,)))[: len(candidates)]
        if policy == "random":
            return draw
        if policy == "coverage":
            distance = np.linalg.norm(poses[candidates, :2] - poses[current, :2], axis=-1)
            return -distance + 1e-3 * draw
        padded = _pad(candidates, self.max_candidates)
        params = mapper.params
        if visited is None:
            visited = np.zeros(len(poses), bool)
            visited[current] = True
        if policy == "corrected":
            run, frontier = mapper.run, s.frontier_discount > 0
            near, near_poses = self._near_padded(current) if frontier else (None, None)
            centre = jnp.asarray(poses[current, :2])
            if frontier:
                self._start_frontier(centre, near_poses, mapper.data.free)
            values, unseen, truncated = _corrected_decision(
                self.prediction_robot, centre, jnp.asarray(poses[padded]), near_poses, run.samples,
                int(s.fused.burn_in * run.samples.table_active.shape[0]), (params.table_width, params.table_breadth),
                params.leg_width, run.states, run.state_of_rung, mapper.model.wall_length, mapper.data.free,
                s.leg_density, float(s.wall_gap))
            self.truncated += int(truncated)
            values = np.asarray(values)[: len(candidates)]
            if frontier:
                beyond = self._pulled(near, np.asarray(unseen), visited)
                values = values + s.frontier_discount * beyond[self.graph.position[candidates]]
            return values
        if policy == "paper":
            hot = self._hot_samples(key)
            cells = foveal_cells(jnp.asarray(poses[current, :2]), s.foveal_half_width, s.foveal_resolution)
            centres = jnp.asarray(poses[padded, :2])
            values = np.asarray(_paper_scores(cells, centres, *hot, (params.table_width, params.table_breadth),
                                              params.leg_width, self.robot.radius + self.robot.whisker_length))
            # The paper's actions are cells: the heading is drawn at random (a tie-break).
            return values[: len(candidates)] + 1e-6 * draw
        raise ValueError(f"policy: unknown {policy!r}; choose from {POLICIES}")

    def _frontier(self, current: int, visited: np.ndarray, seen, walls) -> np.ndarray:
        """``[positions]`` the ``corrected`` policy's look beyond its next move: every
        unvisited pose's whisk information from unexplored space alone, discounted by
        the moves to it (``PoseGraph.frontier_pull``). Greedy information sees only the
        next move's whisks, and where those have been swept it picks among near-zero
        scores, so the robot dithers in explored space; the pull draws it to the
        nearest unexplored space instead.

        Only the poses near the robot are recomputed (``_near``, at one padded shape):
        elsewhere the unexplored space has not changed since the robot was last near,
        and before that it is the whole sweep (the value of a pose with nothing swept
        and no walls). Wall pieces the map finds or drops far from the robot reach a
        pose's value when the robot comes near it again. ``seen`` is the free space
        swept so far and ``walls [N, 4]`` the map's wall pieces."""
        near, padded = self._near_padded(current)
        centre = jnp.asarray(self.mapper.poses[current, :2])
        self._start_frontier(centre, padded, seen)
        value, truncated = _unseen_information(self.prediction_robot, centre, padded, walls, seen,
                                               self.settings.leg_density)
        self.truncated += int(truncated)
        return self._pulled(near, np.asarray(value), visited)

    def _near_padded(self, current: int):
        """``_near(current)`` and those poses ``[max_refresh, 3]`` on the device, padded
        to one shape."""
        near = self._near(current)
        return near, jnp.asarray(self.mapper.poses[_pad(near, self.max_refresh)])

    def _start_frontier(self, centre, padded, seen) -> None:
        """Every pose's unexplored-space information before any sweep, once per run (the
        same for every pose: nothing swept, no walls; computed at ``padded``, the poses
        near the robot)."""
        if seen.resolution * math.sqrt(2) > REFRESH_MARGIN:
            raise ValueError(f"seen: free-space cells of {seen.resolution} dm are coarser than the frontier's "
                             f"refresh margin ({REFRESH_MARGIN} dm) allows")
        if self._unseen is None:
            blank = eqx.tree_at(lambda f: f.free, seen, jnp.zeros_like(seen.free))
            nothing, _ = _unseen_information(self.prediction_robot, centre, padded, jnp.full((NEAREST_WALLS, 4), FAR),
                                             blank, self.settings.leg_density)
            self._unseen = np.full(len(self.mapper.poses), float(nothing[0]))

    def _pulled(self, near: np.ndarray, value: np.ndarray, visited: np.ndarray) -> np.ndarray:
        """``[positions]`` the frontier pull, with the unexplored-space information of the
        poses ``near`` now ``value`` (padded)."""
        self._unseen[near] = value[: len(near)]
        return self.graph.frontier_pull(np.where(visited, 0.0, self._unseen), self.settings.frontier_discount)

    def _hot_samples(self, key):
        """The paper's high-temperature phase from the chains' states: every rung at
        ``hot_beta`` for ``hot_steps`` steps, every step recorded; the chains go on
        from their own states afterwards."""
        s, mapper = self.settings, self.mapper
        problem = FusedProblem(mapper.model, mapper.data)
        rungs = s.fused.num_rungs
        run = run_fused(key, problem, mapper.states, jnp.full(rungs, s.hot_beta), s.hot_steps, 1,
                        config=mapper.config)
        flat = lambda x: x.reshape((-1,) + x.shape[2:])
        samples = run.samples
        return flat(samples.table_pose), flat(samples.table_active), flat(samples.leg_pose), flat(samples.leg_active)

    def run(self, policy: str, key, progress=None) -> dict:
        """The closed loop under ``policy`` for ``settings.num_poses`` whisks (plain
        data): the poses visited in order, the fused map's F1 (and precision, recall)
        after each, and the time of each decision (map update + scoring, s)."""
        if policy not in POLICIES:
            raise ValueError(f"policy: unknown {policy!r}; choose from {POLICIES}")
        self.reset()
        self.truncated = 0
        k_policy = key
        # Every policy of one arena and seed starts from the same pose.
        current = self.graph.start(jax.random.fold_in(jax.random.key(self.seed), 7))
        visited = np.zeros(len(self.mapper.poses), bool)
        trajectory, f1, precision, recall, update_s, decide_s = [], [], [], [], [], []
        for n in range(self.settings.num_poses):
            visited[current] = True
            trajectory.append(current)
            t0 = time.perf_counter()
            self.mapper.update_visited(visited)
            jax.block_until_ready(self.mapper.states.log_joint)
            t1 = time.perf_counter()
            metrics = self.mapper.result().metrics
            f1.append(metrics["f1"])
            precision.append(metrics["precision"])
            recall.append(metrics["recall"])
            if n + 1 == self.settings.num_poses:
                break
            t2 = time.perf_counter()
            candidates = self.graph.candidates(current, visited)
            if len(candidates):
                values = self.scores(policy, jax.random.fold_in(k_policy, n), current, candidates, visited)
                current = int(candidates[int(np.argmax(values))])
            else:
                towards = self.graph.step_towards_unvisited(current, visited)
                current = current if towards is None else towards
            update_s.append(t1 - t0)
            decide_s.append(time.perf_counter() - t2)
            if progress is not None:
                progress(n + 1)
        nan_to_none = lambda v: [None if (x is None or (isinstance(x, float) and math.isnan(x))) else x for x in v]
        return {"policy": policy, "trajectory": trajectory, "f1": nan_to_none(f1), "precision": nan_to_none(precision),
                "recall": nan_to_none(recall), "update_s": update_s, "score_s": decide_s,
                "poses_visited": int(visited.sum()), "poses_reachable": int((~self.graph.blocked).sum()),
                "prediction_truncated": self.truncated}


def poses_to_reach(curve, target: float) -> int | None:
    """The number of poses after which ``curve`` (F1 after each pose) first reaches
    ``target``, or None if it never does."""
    for i, value in enumerate(curve):
        if value is not None and value >= target - 1e-12:
            return i + 1
    return None
