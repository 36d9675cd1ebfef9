"""The reward model: an ensemble of classifiers over outcome classes."""

from rqst.reward.ensemble import (
    EnsembleConfig,
    RewardEnsemble,
    init_ensemble,
    init_optimizer,
    make_fitter,
    make_trainer,
)

__all__ = [
    "EnsembleConfig",
    "RewardEnsemble",
    "init_ensemble",
    "init_optimizer",
    "make_fitter",
    "make_trainer",
]
