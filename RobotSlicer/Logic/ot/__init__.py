"""The matching layer: robust optimal transport between two weighted clouds (paper Sec. 2) and its baselines.

- :mod:`.matching` -- :class:`RobotMatching` / :func:`robot_matching`: unbalanced entropic OT potentials (Eq.
  ``unbalanced_Sinkhorn``) and the matching ``v_i = (sum_j pi_ij y_j) / (sum_j pi_ij) - x_i`` with its confidence.
- :mod:`.reductions` -- the reductions of one problem (log-sum-exp, soft-max average, argmax) on dense torch, KeOps
  or a sparse support.
- :mod:`.sinkhorn` -- the one Sinkhorn loop (damped log-domain updates, epsilon schedule, marginal-residual test).
- :mod:`.sparse` -- the truncated multiscale Sinkhorn solver (the CPU ``sparse`` backend).
- :mod:`.support_index` -- exact queries of the pairs that carry mass (lifted KD-trees) for the sparse solver.
- :mod:`.features` -- geometric features (radius, vessel direction) appended to the points in the OT cost.
- :mod:`.projection` -- nearest-neighbour matching, the non-OT baseline.
"""

from .matching import MatchingResult, Potentials, RobotMatching, robot_matching
from .projection import nearest_neighbour_matching

__all__ = ["MatchingResult", "Potentials", "RobotMatching", "nearest_neighbour_matching", "robot_matching"]
