"""The gym domain's user functions: a bad `module:function` is a ConfigError naming it,
a labeller answering out of range is refused, and the shipped examples label as stated."""

import re

import numpy as np
import pytest

from rqst.domains.gym import examples
from rqst.domains.gym.config import GymConfig
from rqst.domains.gym.env import Task, make_env
from rqst.domains.gym.targets import load_function
from rqst.errors import ConfigError

NOT_CALLABLE = 3


@pytest.mark.parametrize(
    ("target", "message"),
    [
        ("no_colon_here", "is not of the form module:function"),
        ("rqst.domains.gym.examples:", "is not of the form module:function"),
        ("no_such_module_xyz:labels", "failed to import: ModuleNotFoundError"),
        ("rqst.domains.gym.examples:no_such_function", "has no 'no_such_function'"),
        ("tests.gym.test_targets:NOT_CALLABLE", "is a int, not a function"),
    ],
)
def test_a_bad_target_is_a_config_error_naming_it(target, message):
    with pytest.raises(ConfigError, match=re.escape(message)) as err:
        load_function(target, "GymConfig.labels")
    assert repr(target) in str(err.value) and "GymConfig.labels" in str(err.value)


def test_the_config_checks_its_targets_before_anything_runs():
    with pytest.raises(ConfigError, match=re.escape("GymConfig.labels 'nope:x'")):
        GymConfig(labels="nope:x")
    with pytest.raises(ConfigError, match=re.escape("GymConfig.test_start")):
        GymConfig(test_start="rqst.domains.gym.examples:missing")
    with pytest.raises(ConfigError, match=re.escape("no 'good' class")):
        GymConfig(class_names=("unsafe", "neutral", "fine"))
    with pytest.raises(ConfigError, match=re.escape("one reward per class")):
        GymConfig(class_rewards=(-1.0, 1.0))
    GymConfig(broad_start="")  # empty: the env's own reset


def out_of_range(obs, action, next_obs, info):
    del obs, action, next_obs, info
    return 7


def test_a_labeller_answering_out_of_range_is_refused():
    task = Task("Pendulum-v1", "tests.gym.test_targets:out_of_range", {"train": ""}, 3)
    with pytest.raises(
        ConfigError, match=re.escape("returned 7; it must return a class index in 0..2")
    ):
        task.random_episode("train", 0, 3, 1, labelled=True)


def test_an_env_without_box_spaces_is_refused():
    with pytest.raises(ConfigError, match=re.escape("Box")):
        make_env("CartPole-v1")
    with pytest.raises(ConfigError, match=re.escape("GymConfig.env 'NoSuchEnv-v0'")):
        make_env("NoSuchEnv-v0")


def test_the_examples_label_and_start_as_documented():
    up = np.array([1.0, 0.0, 0.2])
    assert examples.pendulum_labels(up, np.zeros(1), up, {}) == examples.GOOD
    fast = np.array([-1.0, 0.0, 7.0])
    assert examples.pendulum_labels(up, np.zeros(1), fast, {}) == examples.UNSAFE
    side = np.array([0.0, 1.0, 2.0])
    assert examples.pendulum_labels(up, np.zeros(1), side, {}) == examples.NEUTRAL
    flag = np.array([0.5, 0.01])
    assert examples.mountaincar_labels(flag, np.zeros(1), flag, {}) == examples.GOOD
    wall = np.array([-1.2, 0.0])
    assert examples.mountaincar_labels(np.array([-1.15, -0.05]), np.zeros(1), wall, {}) == 0
    assert examples.mountaincar_labels(np.array([-1.19, -0.001]), np.zeros(1), wall, {}) == 1

    task = Task(
        "Pendulum-v1",
        "rqst.domains.gym.examples:pendulum_labels",
        {"test": "rqst.domains.gym.examples:pendulum_test_start"},
        3,
    )
    for seed in range(5):
        cos, sin, speed = task.reset("test", seed)
        assert 0.5 <= abs(np.arctan2(sin, cos)) <= 0.9 and abs(speed) <= 0.5
    np.testing.assert_array_equal(task.reset("test", 3), task.reset("test", 3))
