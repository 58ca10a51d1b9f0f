"""Exploration: which pose to whisk next, given the fused map.

``occupancy`` rasterises posterior samples onto a local grid and computes the
paper's entropy change (eqs. 31-36) and its correction; ``information`` the
expected information of a whisk, free and unexplored space included; ``loop`` the
closed loop of moves, whisks and map updates under each policy; ``experiment`` the
resumable many-arena comparison behind ``tactile-bb explore``.
"""
