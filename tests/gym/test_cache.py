"""The gym domain's cache of data and fitted dynamics: reused, not refitted, and a
damaged or foreign file is a clear error naming it."""

import importlib
import json
from dataclasses import replace

import jax
import numpy as np
import pytest

from rqst.domains.gym import data as gym_data
from rqst.domains.gym.config import DynamicsConfig, GymConfig
from rqst.domains.gym.data import CACHE_FORMAT, GymCacheError, cache_key, cache_path, prepare
from rqst.domains.gym.env import Task


def tiny(cache_dir) -> GymConfig:
    return GymConfig(
        preset="smoke",
        n_episodes=2,
        n_broad_episodes=3,
        episode_steps=10,
        fit_steps=5,
        dynamics=DynamicsConfig(n_members=2, hidden=(4,)),
        cache_dir=str(cache_dir),
    )


def task_of(config: GymConfig) -> Task:
    starts = {"train": config.train_start, "test": config.test_start, "broad": config.broad_start}
    return Task(config.env, config.labels, starts, 3)


@pytest.mark.slow  # a fit: its compile is seconds
def test_the_cache_is_reused_not_refitted(tmp_path, monkeypatch):
    config = tiny(tmp_path)
    task = task_of(config)
    first = prepare(config, task)
    path = cache_path(config)
    assert path.exists() and path.parent == tmp_path
    assert {"mse", "mse_copy", "nll", "fit_s"} <= set(first.metrics)

    def no_fit(*args, **kwargs):
        raise AssertionError("refitted although cached")

    monkeypatch.setattr(gym_data, "fit_dynamics", no_fit)
    again = prepare(config, task)
    np.testing.assert_array_equal(again.data.obs, first.data.obs)
    for a, b in zip(jax.tree.leaves(again.dynamics), jax.tree.leaves(first.dynamics), strict=True):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert again.metrics == first.metrics

    # What determines the data makes another file; what does not (the labeller) does not.
    assert cache_path(replace(config, data_seed=1)) != path
    assert cache_path(replace(config, labels="rqst.domains.gym.examples:lunar_labels")) == path

    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    with pytest.raises(GymCacheError, match="damaged"):
        prepare(config, task)


@pytest.mark.parametrize("content", [b"", b"not a zip file", None])
def test_a_damaged_cache_file_is_a_clear_error(tmp_path, content):
    config = tiny(tmp_path)
    path = cache_path(config)
    if content is None:  # a valid archive without the model's arrays
        np.savez(
            path,
            meta=np.asarray(
                json.dumps({"format": CACHE_FORMAT, "key": cache_key(config), "n_leaves": 3})
            ),
            metrics=np.asarray("{}"),
        )
    else:
        path.write_bytes(content)
    with pytest.raises(GymCacheError, match="damaged") as err:
        prepare(config, task_of(config))
    assert str(path) in str(err.value) and f"Delete {path} to collect and fit again" in str(
        err.value
    )


def test_a_cache_file_of_another_key_or_format_is_refused(tmp_path):
    config = tiny(tmp_path)
    other = replace(config, data_seed=1)
    for meta in ({"format": CACHE_FORMAT, "key": cache_key(other)}, {"format": "old"}):
        np.savez(cache_path(config), meta=np.asarray(json.dumps(meta)), metrics=np.asarray("{}"))
        with pytest.raises(GymCacheError, match="not this config's"):
            prepare(config, task_of(config))


def test_an_edited_start_function_changes_the_key(tmp_path, monkeypatch):
    module = tmp_path / "my_starts.py"
    module.write_text("def start(env, rng):\n    return env.reset()[0]\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    config = replace(tiny(tmp_path), train_start="my_starts:start")
    before = cache_path(config)
    assert cache_path(config) == before
    module.write_text("def start(env, rng):\n    return env.reset()[0] * 0\n")
    importlib.reload(importlib.import_module("my_starts"))
    assert cache_path(config) != before
