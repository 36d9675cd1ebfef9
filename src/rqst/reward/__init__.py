"""The reward model: an ensemble of classifiers over outcome classes."""

from rqst.reward.ensemble import (
    EnsembleConfig,
    RewardEnsemble,
    init_ensemble,
    make_fitter,
)

__all__ = ["EnsembleConfig", "RewardEnsemble", "init_ensemble", "make_fitter"]
