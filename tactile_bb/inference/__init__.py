"""Samplers over blackboard log-densities: kernels, annealing, parallel tempering."""

from tactile_bb.inference.blackboard import (
    MOVES, ChainState, MoveInfo, Problem, SamplerConfig, domain_around, init_state, prune, refresh, support_ok,
)
from tactile_bb.inference.moves import KERNELS
from tactile_bb.inference.proposals import ProposalScales
from tactile_bb.inference.sampler import TRACE_COUNTS, RunResult, anneal, anneal_many, blackboard_step, init_states, parallel_tempering
from tactile_bb.inference.tempering import geometric_ladder, paper_schedule, run_tempered, swap_rungs
from tactile_bb.inference.diagnostics import ess, rhat, run_diagnostics
