"""Named experiments: every method × seed of one question, then tables and figures."""

from rqst.experiments.registry import Experiment, experiment_names, get_experiment

__all__ = ["Experiment", "experiment_names", "get_experiment"]
