"""Mapping: the paper's per-pose experiment, the fused map of the arena, and their scores.

``per_pose`` runs the paper's experiment (every pose an independent problem over its
seven most recent reports); ``fused`` infers one board of the whole arena from every
report, walls and free space included, reads its map from the posterior samples
(``summary``) and stops its rounds once the ladders agree (``stopping``); ``scoring``
scores either against the arena. Imports run one way: ``scoring`` <- ``per_pose``;
``scoring`` and ``summary`` <- ``stopping``; all of them <- ``fused``.
"""

from tactile_bb.mapping.per_pose import MappingResult, MappingSettings, polish_tables, run_mapping, simulate_shapelets
from tactile_bb.mapping.scoring import settings_dict
