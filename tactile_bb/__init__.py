"""tactile_bb: Bayesian blackboard mapping from whisker touch, in JAX.

Data flow: strain -> reports -> shapelets -> blackboard -> map.
"""

from tactile_bb import geometry
from tactile_bb.compilation import use_compilation_cache
from tactile_bb.models import (
    Board, LegRow, Shapelets, TableRow, delta_leg, delta_table, evaluate_log_joint, log_joint,
    log_joint_terms, shapelet_cause_sums,
)
from tactile_bb.params import ModelParams

__version__ = "0.1.0"
