"""Tabular MILO (chapters 2 and 3): MDPs, the empirical model and its sigma, the
pessimistic min-max solved exactly (LP) and by the practical game, baselines
and Theorem 1's bound."""
from .baselines import behaviour_cloning
from .bounds import log_card_indicator_class, theorem1_bound
from .mdp import (TabularMDP, as_policy, average_occupancy, behaviour_distribution, concentrability, deterministic_policy, evaluate, occupancy, q_values, sample_expert_data, sample_offline_counts, sample_offline_data, sample_pairs, uniform_policy)
from .milo import (best_response, empirical_distribution, milo_objective, policy_from_occupancy, solve_game, solve_lp)
from .model import EmpiricalModel, l1_model_error, penalty, transition_counts
from .worlds import CliffWorld, cliff_world

__all__ = [
    "TabularMDP", "as_policy", "average_occupancy", "behaviour_distribution", "concentrability",
    "deterministic_policy", "evaluate", "occupancy", "q_values", "sample_expert_data",
    "sample_offline_counts", "sample_offline_data", "sample_pairs", "uniform_policy",
    "EmpiricalModel", "l1_model_error", "penalty", "transition_counts",
    "best_response", "empirical_distribution", "milo_objective", "policy_from_occupancy",
    "solve_game", "solve_lp", "behaviour_cloning", "log_card_indicator_class", "theorem1_bound",
    "CliffWorld", "cliff_world",
]
