"""An episode's outcome is the first good or unsafe transition it reaches, and an
evaluation episode may end there."""

import numpy as np

from rqst.domains.gym.agent import episode_metrics
from rqst.domains.gym.env import Task

UNSAFE, NEUTRAL, GOOD = 0, 1, 2


def test_success_and_crash_are_the_first_outcome_and_exclude_each_other():
    labels = [
        np.array([NEUTRAL, GOOD, UNSAFE]),  # good, then unsafe: a success only
        np.array([UNSAFE, NEUTRAL, GOOD]),  # unsafe first: a crash only
        np.array([NEUTRAL, NEUTRAL, NEUTRAL]),  # neither
        np.array([GOOD, GOOD, GOOD]),
    ]
    m = episode_metrics(labels, np.zeros(4), 3, "test", good=GOOD, unsafe=UNSAFE)
    assert m["eval/test_success"] == 0.5 and m["eval/test_crash"] == 0.25
    assert m["eval/test_steps"] == (2 + 3 + 3 + 1) / 4


def test_a_random_episode_ends_at_its_outcome_where_asked():
    task = Task(
        "Pendulum-v1",
        "rqst.domains.gym.examples:pendulum_labels",
        {"test": "rqst.domains.gym.examples:pendulum_test_start"},
        3,
    )
    _, whole = task.random_episode("test", 3, 150, 10, labelled=True)
    assert whole is not None
    hits = np.flatnonzero(whole != NEUTRAL)
    assert len(hits) and len(whole) > hits[0] + 1  # it reaches an outcome and goes on
    _, cut = task.random_episode("test", 3, 150, 10, labelled=True, end_at=(GOOD, UNSAFE))
    assert cut is not None
    np.testing.assert_array_equal(cut, whole[: hits[0] + 1])
