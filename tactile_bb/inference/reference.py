"""A plain NumPy/Python blackboard sampler: the speed baseline for the JAX kernels.

One chain at a time, one hypothesis per step, every acceptance scored by the full
reference log-joint before and after the proposal (as a straightforward port of
Algorithm 1 would). It runs the orphan-leg birth/death, child birth/death,
re-parenting and pose-walk moves of ``tactile_bb.inference.blackboard`` with the
same proposal spreads and the ``"paper"`` (Barker) acceptance; table births are
left to the JAX sampler.
"""

from __future__ import annotations

import copy
import math

import numpy as np

from tactile_bb.models.reference import _corners, reference_log_joint


class _NumpyBoard:
    def __init__(self, board):
        for name in ("table_pose", "table_size", "table_texture", "table_active", "leg_pose", "leg_width",
                     "leg_texture", "leg_parent", "leg_corner", "leg_active"):
            setattr(self, name, np.array(getattr(board, name)))


def reference_sampler(rng: np.random.Generator, params, board, shapelets, num_steps: int, beta: float = 1.0,
                      scales=None) -> tuple[object, int]:
    """Run ``num_steps`` proposals on one chain; returns (final board, accepted count)."""
    from tactile_bb.inference.proposals import ProposalScales

    scales = ProposalScales() if scales is None else scales
    b = _NumpyBoard(board)
    sxy, sth, smask = np.asarray(shapelets.xy), np.asarray(shapelets.theta), np.asarray(shapelets.mask)
    live = np.flatnonzero(smask)
    width = float(params.leg_width)
    current = reference_log_joint(params, b, shapelets)
    accepted = 0
    for _ in range(num_steps):
        proposal = copy.deepcopy(b)
        move = rng.integers(5)
        legs = np.flatnonzero(b.leg_active)
        tables = np.flatnonzero(b.table_active)
        free = np.flatnonzero(~b.leg_active)
        if move == 0:  # orphan birth from a shapelet, or an orphan's death
            if rng.uniform() < 0.5 and len(free) and len(live):
                s = rng.choice(live)
                j = free[0]
                centre = sxy[s] - 0.5 * width * np.array([math.cos(sth[s]), math.sin(sth[s])])
                proposal.leg_pose[j] = [*(centre + rng.normal(0, scales.birth_xy, 2)), sth[s] + rng.normal(0, scales.birth_theta)]
                proposal.leg_active[j], proposal.leg_parent[j], proposal.leg_corner[j] = True, -1, -1
            elif len(legs):
                orphans = [j for j in legs if b.leg_parent[j] < 0]
                if not orphans:
                    continue
                proposal.leg_active[rng.choice(orphans)] = False
        elif move == 1:  # child birth at a table corner, or a child's death
            if rng.uniform() < 0.5 and len(free) and len(tables):
                k, c, j = rng.choice(tables), rng.integers(4), free[0]
                corner = _corners(*b.table_pose[k], b.table_size[k, 0], b.table_size[k, 1])[c]
                proposal.leg_pose[j] = [corner[0] + rng.normal(0, scales.child_xy), corner[1] + rng.normal(0, scales.child_xy),
                                        b.table_pose[k, 2] + rng.normal(0, scales.child_theta)]
                proposal.leg_active[j], proposal.leg_parent[j], proposal.leg_corner[j] = True, k, c
            else:
                children = [j for j in legs if b.leg_parent[j] >= 0]
                if not children:
                    continue
                proposal.leg_active[rng.choice(children)] = False
        elif move == 2 and len(legs):  # change of parent among nearby corners
            j = rng.choice(legs)
            options = [(-1, -1)] + [(k, c) for k in tables for c, xy in
                                    enumerate(_corners(*b.table_pose[k], b.table_size[k, 0], b.table_size[k, 1]))
                                    if math.dist(xy, b.leg_pose[j, :2]) < 0.6]
            proposal.leg_parent[j], proposal.leg_corner[j] = options[rng.integers(len(options))]
        elif move == 3 and len(legs):
            j = rng.choice(legs)
            proposal.leg_pose[j] += rng.normal(0, [scales.walk_leg_xy, scales.walk_leg_xy, scales.walk_leg_theta])
        elif move == 4 and len(tables):
            k = rng.choice(tables)
            proposal.table_pose[k] += rng.normal(0, [scales.walk_table_xy, scales.walk_table_xy, scales.walk_table_theta])
        else:
            continue
        new = reference_log_joint(params, proposal, shapelets)
        if rng.uniform() < 1.0 / (1.0 + math.exp(-beta * (new - current))):
            b, current = proposal, new
            accepted += 1
    return b, accepted
