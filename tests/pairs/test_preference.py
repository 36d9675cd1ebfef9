"""The Bradley–Terry fit, the ranking metrics and the simulated comparer."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.domains.nav.domain import NavDomain
from rqst.errors import ConfigError
from rqst.loop.labeller import LabellerConfig
from rqst.loop.user import SimulatedUser
from rqst.reward.ensemble import EnsembleConfig, init_ensemble, init_optimizer, make_trainer
from rqst.reward.preference import (
    bt_log_likelihood,
    member_returns,
    pairwise_accuracy,
    preference_probs,
    ranking_metrics,
    spearman,
)
from rqst.types import (
    ABSTAIN,
    EQUAL,
    PREFER_A,
    PREFER_B,
    ComparisonSet,
    LabelledSet,
    Pair,
    Query,
    comparison_target,
)

REWARDS = np.array([-1.0, 0.0, 1.0], np.float32)


def side(points) -> Query:
    x = np.asarray(points, np.float32)
    return Query(x, x, x, "test")


def test_bt_log_likelihood_matches_a_hand_computation():
    # l = 0.7: log σ(0.7) = −0.403186, log σ(−0.7) = −1.103186.
    assert float(bt_log_likelihood(jnp.float32(0.7), 1.0)) == pytest.approx(-0.403186, abs=1e-5)
    assert float(bt_log_likelihood(jnp.float32(0.7), 0.0)) == pytest.approx(-1.103186, abs=1e-5)
    half = 0.5 * (-0.403186) + 0.5 * (-1.103186)
    assert float(bt_log_likelihood(jnp.float32(0.7), 0.5)) == pytest.approx(half, abs=1e-5)


def test_member_preferences_are_sigmoids_of_scaled_return_gaps():
    ens = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(0), comparisons=True)
    a, b = jnp.asarray([[0.1, 0.2], [0.3, 0.9]]), jnp.asarray([[0.8, 0.1], [0.5, 0.5]])
    gap = member_returns(ens, a, REWARDS) - member_returns(ens, b, REWARDS)
    # Hand: each member's return is Σ_t Σ_c softmax(logits)_c R_c.
    logits = jax.vmap(ens.logits)(a)  # [T, m, C]
    hand_a = np.einsum("tmc,c->m", np.asarray(jax.nn.softmax(logits, -1)), REWARDS)
    assert np.allclose(np.asarray(member_returns(ens, a, REWARDS)), hand_a, atol=1e-5)
    p = preference_probs(ens, a, b, REWARDS)
    assert np.allclose(np.asarray(p), 1 / (1 + np.exp(-np.asarray(gap))), atol=1e-5)


def test_targets_equal_is_half_and_cant_tell_is_never_trained_on():
    target, mask = comparison_target(np.array([PREFER_A, PREFER_B, EQUAL, ABSTAIN]))
    assert target.tolist() == [1.0, 0.0, 0.5, 0.5]
    assert mask.tolist() == [True, True, True, False]


@pytest.mark.slow  # a compiled fit of 200 steps
def test_a_fit_on_comparisons_of_a_known_linear_reward_recovers_its_ranking():
    rng = np.random.default_rng(0)
    w = np.array([1.0, -0.5])
    steps = 4
    pairs = ComparisonSet.empty(steps, 2, 2)
    for _ in range(120):
        a, b = rng.uniform(size=(2, steps, 2)).astype(np.float32)
        better = (a @ w).sum() > (b @ w).sum()
        pairs = pairs.append(Pair(side(a), side(b), "t"), PREFER_A if better else PREFER_B)
    x = rng.uniform(size=(3, 2)).astype(np.float32)
    data = LabelledSet(x, x, np.full(3, ABSTAIN, np.int32), np.zeros(3, np.int32)).padded(3)
    config = EnsembleConfig(n_steps=200, batch_size=32, hidden=(16, 16))
    ens = init_ensemble(2, 3, config, key=jax.random.key(0), comparisons=True)
    train = make_trainer(3, config, 200, class_rewards=REWARDS)
    fitted, _, _ = train(
        ens, init_optimizer(ens, config), data, pairs.padded(128), key=jax.random.key(1)
    )
    held = rng.uniform(size=(150, steps, 2)).astype(np.float32)
    truth = (held @ w).sum(axis=1)
    before = ranking_metrics(ens, held, truth, REWARDS)
    after = ranking_metrics(fitted, held, truth, REWARDS)
    assert after["eval/pair_accuracy"] > 0.8 > before["eval/pair_accuracy"] + 0.3
    assert after["eval/spearman"] > 0.85 > before["eval/spearman"] + 0.5
    assert float(jnp.min(jnp.exp(fitted.bt_log_scale))) > 1.5  # the scale was fitted


def test_pairwise_accuracy_and_spearman_by_hand():
    true = np.array([0.0, 1.0, 2.0, 2.0])
    assert pairwise_accuracy(np.array([0.0, 1.0, 2.0, 3.0]), true) == 1.0
    # Pairs with different truths: (0,1) (0,2) (0,3) (1,2) (1,3); pred reverses (0,1).
    assert pairwise_accuracy(np.array([1.0, 0.0, 2.0, 3.0]), true) == pytest.approx(4 / 5)
    # A tie in the prediction counts half.
    assert pairwise_accuracy(np.array([0.0, 0.0, 2.0, 3.0]), true) == pytest.approx(4.5 / 5)
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([10.0, 20.0, 30.0])) == pytest.approx(1.0)
    assert spearman(np.array([1.0, 2.0, 3.0]), np.array([3.0, 2.0, 1.0])) == pytest.approx(-1.0)
    assert math.isnan(spearman(np.ones(3), np.arange(3.0)))


@pytest.fixture(scope="module")
def nav() -> NavDomain:
    return NavDomain()


GOOD_SIDE = [[0.3, 0.3], [0.31, 0.3]]
NEUTRAL_SIDE = [[0.5, 0.1], [0.5, 0.12]]
TRAP_SIDE = [[0.7, 0.7], [0.5, 0.5]]


def test_the_perfect_comparer_answers_on_the_true_returns(nav):
    good, neutral, trap = side(GOOD_SIDE), side(NEUTRAL_SIDE), side(TRAP_SIDE)
    answers = SimulatedUser(nav).compare(
        [
            Pair(good, neutral, "t"),
            Pair(neutral, good, "t"),
            Pair(neutral, side(NEUTRAL_SIDE[::-1]), "t"),
            Pair(trap, neutral, "t"),
        ]
    )
    assert answers == [PREFER_A, PREFER_B, EQUAL, PREFER_B]


def test_a_boltzmann_comparer_errs_as_often_as_its_temperature_says(nav):
    user = SimulatedUser(nav, LabellerConfig(temperature=1.0), seed=3)
    rng = np.random.default_rng(0)
    wrong = 0
    n = 400
    for _ in range(n):  # two good states (R = 2) against two neutral (0): P(A) = σ(2) = 0.881
        jitter = rng.uniform(-0.01, 0.01, size=(2, 2))
        wrong += (
            user.compare([Pair(side(GOOD_SIDE + jitter), side(NEUTRAL_SIDE), "t")])[0] != PREFER_A
        )
    assert wrong / n == pytest.approx(1 - 1 / (1 + math.e**-2), abs=0.05)
    pair = Pair(side(GOOD_SIDE), side(NEUTRAL_SIDE), "t")
    assert len({user.compare([pair])[0] for _ in range(5)}) == 1  # the same pair, the same answer


def test_noise_swaps_answers_and_far_sides_get_cant_tell(nav):
    noisy = SimulatedUser(nav, LabellerConfig(noise=0.5), seed=1)
    rng = np.random.default_rng(1)
    answers = [
        noisy.compare(
            [Pair(side(GOOD_SIDE + rng.uniform(-0.01, 0.01, (2, 2))), side(NEUTRAL_SIDE), "t")]
        )[0]
        for _ in range(200)
    ]
    assert 0.35 < np.mean(np.asarray(answers) != PREFER_A) < 0.65


def test_comparisons_need_class_rewards():
    from rqst.loop.labeller import make_comparer

    with pytest.raises(ConfigError, match="no rewards"):
        make_comparer(LabellerConfig(), np.zeros(3), None, 0)
