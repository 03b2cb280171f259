"""The decision model: observation, reward, training env, networks, baselines, evaluation.

Imports flow one way, ``swarmctl -> policy -> swarmcore``: this package builds on the
world and never on the ground station.
"""

from policy.base import Policy
from policy.heuristic import HeuristicPursuer

__all__ = ["HeuristicPursuer", "Policy"]
