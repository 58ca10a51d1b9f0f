"""Samplers over blackboard log-densities: kernels, annealing, parallel tempering."""

from tactile_bb.inference.blackboard import (
    KERNELS, MOVES, ChainState, MoveInfo, Problem, SamplerConfig, init_state, prune, refresh,
)
from tactile_bb.inference.proposals import ProposalScales
from tactile_bb.inference.sampler import RunResult, anneal, blackboard_step, init_states, parallel_tempering
from tactile_bb.inference.tempering import geometric_ladder, paper_schedule, run_tempered, swap_rungs
