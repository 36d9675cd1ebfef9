"""The paper's experiments as named, one-command configs."""

from rqst.experiments.registry import EXPERIMENTS, Experiment, get_experiment, register

__all__ = ["EXPERIMENTS", "Experiment", "get_experiment", "register"]
