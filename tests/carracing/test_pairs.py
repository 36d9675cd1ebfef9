"""Car Racing's side of comparisons: the held-out ranking set of real segments and the
real-env baselines' comparison form (pairs of one real episode's segments)."""

from __future__ import annotations

import jax
import numpy as np
import pytest

from rqst.configs import ConfigError
from rqst.domain import LearnerState
from rqst.domains.carracing.config import CarEvalConfig, CarRacingConfig
from rqst.domains.carracing.domain import (
    RANKING_PER_DRIVER,
    RANKING_STEPS,
    CarRacingDomain,
    ranking_segments,
)
from rqst.domains.carracing.prepare import split
from rqst.domains.carracing.prepared import load_prepared
from rqst.reward.ensemble import EnsembleConfig, init_ensemble
from rqst.reward.preference import ranking_metrics
from rqst.types import Pair

T = 10
EVAL = CarEvalConfig(n_tracks=1, steps=20)
ENSEMBLE = EnsembleConfig(hidden=(32, 32), n_steps=200, refit_steps=50)
REWARDS = np.array([-1.0, 0.0, 10.0], np.float32)


def episode(i: int, driver: str, length: int, seed: int) -> tuple[str, np.ndarray, np.ndarray]:
    """A made-up episode whose features say where they come from: (episode, step)."""
    steps = np.arange(length, dtype=np.float32)
    features = np.stack([np.full(length, i, np.float32), steps], axis=1)
    labels = np.random.default_rng(seed).integers(0, 3, length).astype(np.int8)
    return driver, features, labels


def test_ranking_segments_spread_each_drivers_windows_with_their_true_returns():
    episodes = {
        4: episode(4, "cautious", 30, 0),
        1: episode(1, "competent", 12, 1),
        2: episode(2, "cautious", 20, 2),
        7: episode(7, "random", 3, 3),  # shorter than a segment: none of it
    }
    r = ranking_segments(episodes, REWARDS, steps=5, per_driver=6)
    # Drivers in the collection's order, each at most per_driver; a short one gives all
    # its windows (competent: 12 - 5 + 1 = 8 > 6; cautious: 16 + 26 windows).
    assert r.drivers == ("competent",) * 6 + ("cautious",) * 6
    assert r.features.shape == (12, 5, 2) and r.returns.shape == (12,)
    for k in range(12):
        i, t = int(r.episodes[k]), int(r.starts[k])
        driver, features, labels = episodes[i]
        assert driver == r.drivers[k]
        np.testing.assert_array_equal(r.features[k], features[t : t + 5])
        assert r.returns[k] == REWARDS[labels[t : t + 5]].sum()
    # Evenly spaced over the windows of the driver's episodes in order: the first window
    # of its first episode to the last window of its last.
    assert (r.episodes[6], r.starts[6]) == (2, 0) and (r.episodes[11], r.starts[11]) == (4, 25)
    assert (r.starts[:6] == [0, 1, 3, 4, 6, 7]).all()
    again = ranking_segments(dict(reversed(episodes.items())), REWARDS, steps=5, per_driver=6)
    np.testing.assert_array_equal(again.features, r.features)
    np.testing.assert_array_equal(again.returns, r.returns)
    few = ranking_segments(episodes, REWARDS, steps=5, per_driver=40)
    assert few.drivers.count("competent") == 8 and few.drivers.count("cautious") == 40
    assert len(set(zip(few.episodes, few.starts, strict=True))) == 48  # all different


def test_ranking_segments_refuse_episodes_too_short_for_any():
    with pytest.raises(ValueError, match="No episode has 5"):
        ranking_segments({0: episode(0, "random", 4, 0)}, REWARDS, steps=5)


@pytest.fixture(scope="module")
def prepared(smoke_prepared):
    config = CarRacingConfig(prepared=smoke_prepared, preset="smoke", n_starts=64)
    return config, load_prepared(config, progress=False)


def make_domain(prepared, length: int = T) -> CarRacingDomain:
    config, world = prepared
    return CarRacingDomain(
        config, EVAL, ensemble=ENSEMBLE, length=length, progress=False, prepared=world
    )


@pytest.fixture(scope="module")
def domain(prepared):
    return make_domain(prepared)


def test_the_ranking_set_is_every_held_out_drivers_real_segments(domain, prepared):
    world = domain.world
    train, held = split(world.config)
    features, returns = domain.ranking_set()
    r = domain.ranking_segments()
    k = len(returns)
    assert features.shape == (k, RANKING_STEPS, domain.feature_dim) and returns.shape == (k,)
    assert features.dtype == np.float32 and k > 0
    policies = world.config.collect.policies
    assert set(r.drivers) == {policies[i % len(policies)] for i in held}
    assert all(r.drivers.count(d) <= RANKING_PER_DRIVER for d in r.drivers)
    assert set(r.episodes.tolist()) <= set(held) and not set(r.episodes.tolist()) & set(train)
    held_x, held_y = domain._held  # what the classification metrics read, episode by episode
    length = world.config.collect.steps
    for j in range(k):
        at = held.index(int(r.episodes[j])) * length + int(r.starts[j])
        np.testing.assert_array_equal(features[j], held_x[at : at + RANKING_STEPS])
        assert returns[j] == domain.class_rewards[held_y[at : at + RANKING_STEPS]].sum()
    assert len(np.unique(returns)) > 1  # something to rank
    assert domain.ranking_set()[0] is features  # made once
    # Fixed for the prepared world model, whatever the query length.
    other_features, other_returns = make_domain(prepared, length=2 * T).ranking_set()
    np.testing.assert_array_equal(other_features, features)
    np.testing.assert_array_equal(other_returns, returns)


def test_a_model_that_knows_the_held_out_labels_ranks_them_better_than_a_random_one(domain):
    features, returns = domain.ranking_set()
    knows = domain.fit_offline(*domain._held, key=jax.random.key(0))
    guesses = init_ensemble(domain.feature_dim, 3, ENSEMBLE, key=jax.random.key(1))
    good = ranking_metrics(knows, features, returns, domain.class_rewards)
    bad = ranking_metrics(guesses, features, returns, domain.class_rewards)
    assert good["eval/pair_accuracy"] > 0.8 and good["eval/spearman"] > 0.8
    assert good["eval/pair_accuracy"] > bad["eval/pair_accuracy"] + 0.2


@pytest.mark.parametrize("name", ["random-rollout", "mpc-rollout"])
def test_the_pair_baseline_pairs_distinct_segments_of_one_real_episode(domain, name):
    ens = init_ensemble(domain.feature_dim, 3, ENSEMBLE, key=jax.random.key(0))
    state = LearnerState(ens, None, 0)  # type: ignore[arg-type]  # a baseline reads no labels
    key = jax.random.key(3)
    n = 2
    pairs = list(domain.pair_baseline_source(name, n, domain.length).propose(state, key=key))
    assert len(pairs) == n and all(isinstance(p, Pair) for p in pairs)
    e = domain.model.latent_dim
    starts = []
    for pair in pairs:
        assert pair.source == name and pair.steps == domain.baseline_length == T
        for side in (pair.a, pair.b):
            assert side.features.shape == (T, domain.feature_dim)
            assert side.embeds.shape == (T, e) and side.states.shape == (T + 1, e)
            assert side.source == name
        assert pair.info["start_a"] != pair.info["start_b"]
        assert not np.array_equal(pair.a.features, pair.b.features)
        starts += [pair.info["start_a"], pair.info["start_b"]]
    # Each of the episode's 2n segments in one pair: no two sides overlap.
    assert sorted(starts) == [j * T for j in range(2 * n)]
    if name == "random-rollout":
        # The label baseline's real data at the same key: the episode's first n segments.
        labelled = domain.baseline_queries(name, ens, n, 0, key=key)
        by_start = {p.info["start_a"]: p.a for p in pairs} | {p.info["start_b"]: p.b for p in pairs}
        for j, query in enumerate(labelled):
            np.testing.assert_array_equal(by_start[j * T].features, query.features)
            np.testing.assert_array_equal(by_start[j * T].states, query.states)


def test_only_the_real_env_baselines_have_a_comparison_form(domain):
    with pytest.raises(ConfigError, match="no comparison form of the baseline 'random-states'"):
        domain.pair_baseline_source("random-states", 2, domain.length)
    with pytest.raises(ConfigError, match="no comparison form"):
        domain.pair_baseline_source("no-such-baseline", 2, domain.length)
    with pytest.raises(ValueError, match="n >= 1"):
        domain.pair_baseline_source("random-rollout", 0, domain.length)
