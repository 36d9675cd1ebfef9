"""The reward ensemble: class weights, fitting, masking and R̂ against numpy."""

import dataclasses
import functools

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.reference import member_probs_np

from rqst.reward.ensemble import (
    EnsembleConfig,
    RewardEnsemble,
    class_weights,
    init_ensemble,
    init_optimizer,
    make_fitter,
    make_trainer,
)
from rqst.types import ABSTAIN, LabelledSet, PaddedSet

REWARDS = np.array([-10.0, 0.0, 1.0], np.float32)


def padded(labels, capacity, features=None):
    labels = np.asarray(labels, np.int32)
    n = labels.shape[0]
    feats = np.zeros((n, 2), np.float32) if features is None else features
    return LabelledSet(feats, feats, labels, np.zeros(n, np.int32)).padded(capacity)


def test_class_weights_by_hand():
    # Counts (3, 1, 2) of 6 valid labels; one abstention and 3 padding rows are ignored.
    data = padded([0, 0, ABSTAIN, 0, 1, 2, 2], 10)
    w = np.asarray(class_weights(data, 3, balanced=True))
    np.testing.assert_allclose(w, [6 / (3 * 3), 6 / (3 * 1), 6 / (3 * 2)], rtol=1e-6)
    # Balanced: every present class carries the same total weight.
    counts = np.array([3, 1, 2])
    np.testing.assert_allclose(w * counts, np.full(3, 2.0), rtol=1e-6)


def test_class_weights_absent_class_and_unbalanced():
    data = padded([0, 0, 0, 2], 6)  # class 1 and class 3 absent (C = 4)
    w = np.asarray(class_weights(data, 4, balanced=True))
    np.testing.assert_allclose(w, [4 / (2 * 3), 0.0, 4 / (2 * 1), 0.0], rtol=1e-6)
    np.testing.assert_array_equal(np.asarray(class_weights(data, 4, balanced=False)), np.ones(4))


def test_reward_and_mean_probs_match_numpy():
    ens = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(0))
    ens = jax.tree.map(lambda x: 3.0 * x if isinstance(x, jax.Array) else x, ens)
    xs = np.array([[0.1, 0.9], [0.5, 0.5], [0.95, 0.05]], np.float32)

    @eqx.filter_jit
    def outputs(ens, x):
        r = jnp.asarray(REWARDS)
        return jax.vmap(lambda v: (ens.probs(v), ens.mean_probs(v), ens.reward(v, r)))(x)

    probs, mean, reward = (np.asarray(o) for o in outputs(ens, jnp.asarray(xs)))
    for i, x in enumerate(xs):
        p = member_probs_np(ens, x)
        np.testing.assert_allclose(probs[i], p, rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(mean[i], p.mean(0), rtol=1e-4, atol=1e-6)
        np.testing.assert_allclose(reward[i], float(p.mean(0) @ REWARDS), rtol=1e-4, atol=1e-5)
    assert np.ptp(reward) > 0.1  # R̂ varies, so the comparison is not of constants


def test_members_differ_after_init():
    ens = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(0))
    w = np.asarray(ens.members.layers[0].weight)
    assert w.shape[0] == 4
    assert not np.allclose(w[0], w[1])


def test_members_draw_their_own_minibatches():
    # Members that start identical stay identical only if they see the same batches.
    x, y = three_bands(150, jax.random.key(0))
    ens0 = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(2))
    same = jax.tree.map(lambda a: a.at[:].set(a[0]) if isinstance(a, jax.Array) else a, ens0)
    data = LabelledSet(x, x, y, np.zeros(150, np.int32)).padded(CAPACITY)
    for batch_size, differ in ((64, True), (0, False)):
        ens, _ = fitter(batch_size)(same, data, key=jax.random.key(3))
        w = np.asarray(ens.members.layers[0].weight)
        spread = float(np.max(np.abs(w - w[:1])))
        assert (spread > 1e-3) == differ, (batch_size, spread)


def test_refits_with_the_carried_optimiser_state_continue_one_optimisation():
    # Full batch (no sampling): 2 runs of 20 steps with Adam's state carried equal one
    # run of 40 steps; restarting Adam in between (moments at zero) does not.
    x, y = three_bands(150, jax.random.key(0))
    cfg = EnsembleConfig(batch_size=0)
    ens0 = init_ensemble(2, 3, cfg, key=jax.random.key(2))
    data = LabelledSet(x, x, y, np.zeros(150, np.int32)).padded(CAPACITY)
    key = jax.random.key(3)
    twenty = make_trainer(3, cfg, 20)
    once, _, _ = make_trainer(3, cfg, 40)(ens0, init_optimizer(ens0, cfg), data, key=key)
    half, state, _ = twenty(ens0, init_optimizer(ens0, cfg), data, key=key)
    carried, _, _ = twenty(half, state, data, key=key)
    restarted, _, _ = twenty(half, init_optimizer(half, cfg), data, key=key)
    w = [np.asarray(e.members.layers[1].weight) for e in (once, carried, restarted)]
    np.testing.assert_allclose(w[1], w[0], rtol=1e-5, atol=1e-6)
    assert np.abs(w[2] - w[0]).max() > 1e-4


def three_bands(n: int, key) -> tuple[np.ndarray, np.ndarray]:
    """A separable toy set: class by x-coordinate band, imbalanced (x < 0.2 is class 0)."""
    x = np.asarray(jax.random.uniform(key, (n, 2)), np.float32)
    y = np.where(x[:, 0] < 0.2, 0, np.where(x[:, 0] < 0.6, 1, 2)).astype(np.int32)
    return x, y


CAPACITY = 160
N_STEPS = 400


@functools.cache
def fitter(batch_size: int):
    """One compiled fit per batch size, shared by the tests below (static shapes)."""
    cfg = EnsembleConfig(n_steps=N_STEPS, batch_size=batch_size)
    return make_fitter(3, cfg, N_STEPS)


@eqx.filter_jit
def all_probs(ens: RewardEnsemble, x):
    return jax.vmap(ens.probs)(x)


def accuracy(ens: RewardEnsemble, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Accuracy of argmax p̄ and of each member: [1 + m]."""
    probs = np.asarray(all_probs(ens, jnp.asarray(x)))  # [N, m, C]
    mean = probs.mean(1).argmax(-1) == y
    members = (probs.argmax(-1) == y[:, None]).mean(0)
    return np.concatenate([[mean.mean()], members])


@pytest.mark.parametrize("batch_size", [0, 64])
def test_fit_reaches_high_accuracy_on_separable_set(batch_size):
    x, y = three_bands(150, jax.random.key(0))
    xt, yt = three_bands(1000, jax.random.key(1))
    ens0 = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(2))
    data = LabelledSet(x, x, y, np.zeros(150, np.int32)).padded(CAPACITY)
    ens, loss = fitter(batch_size)(ens0, data, key=jax.random.key(3))
    before, after = accuracy(ens0, xt, yt), accuracy(ens, xt, yt)
    assert np.all(after >= 0.95), after
    assert after[0] > before[0] + 0.3
    assert np.isfinite(float(loss))


def test_fit_is_deterministic_by_key():
    x, y = three_bands(100, jax.random.key(0))
    ens0 = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(2))
    data = LabelledSet(x, x, y, np.zeros(100, np.int32)).padded(CAPACITY)
    fit = fitter(64)
    a, _ = fit(ens0, data, key=jax.random.key(0))
    b, _ = fit(ens0, data, key=jax.random.key(0))
    c, _ = fit(ens0, data, key=jax.random.key(1))
    wa, wb, wc = (np.asarray(e.members.layers[0].weight) for e in (a, b, c))
    np.testing.assert_array_equal(wa, wb)
    assert not np.array_equal(wa, wc)


@pytest.mark.parametrize("batch_size", [0, 64])
def test_masked_rows_do_not_affect_fit(batch_size):
    n = 60
    x, y = three_bands(n, jax.random.key(0))
    clean = LabelledSet(x, x, y, np.zeros(n, np.int32)).padded(CAPACITY)
    rng = np.random.default_rng(0)
    n_pad = CAPACITY - n
    # Padding rows with garbage features and labels, and an abstained row in the middle.
    mask = clean.mask.at[5].set(False)
    clean = PaddedSet(clean.features, clean.embeds, clean.labels, clean.traj_ids, mask)
    garbage = PaddedSet(
        features=clean.features.at[n:]
        .set(jnp.asarray(rng.normal(0, 50, (n_pad, 2))))
        .at[5]
        .set(jnp.array([90.0, -90.0])),
        embeds=clean.embeds,
        labels=clean.labels.at[n:].set(jnp.asarray(rng.integers(0, 3, n_pad))).at[5].set(2),
        traj_ids=clean.traj_ids,
        mask=mask,
    )
    fit = fitter(batch_size)
    ens0 = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(1))
    a, loss_a = fit(ens0, clean, key=jax.random.key(2))
    b, loss_b = fit(ens0, garbage, key=jax.random.key(2))
    for la, lb in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        if isinstance(la, jax.Array):
            np.testing.assert_allclose(np.asarray(la), np.asarray(lb), rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(float(loss_a), float(loss_b), rtol=1e-5)
    # The control: if those rows were valid they would change the fit.
    unmasked = PaddedSet(
        garbage.features, garbage.embeds, garbage.labels, garbage.traj_ids, jnp.ones_like(mask)
    )
    c, _ = fit(ens0, unmasked, key=jax.random.key(2))
    wa, wc = np.asarray(a.members.layers[0].weight), np.asarray(c.members.layers[0].weight)
    assert not np.allclose(wa, wc, atol=1e-4)


@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"n_members": 1}, "n_members"),
        ({"n_steps": 0}, "n_steps"),
        ({"lr": 0.0}, "lr"),
        ({"batch_size": -1}, "batch_size"),
        ({"activation": "gelu"}, "activation"),
    ],
)
def test_ensemble_config_rejects(kwargs, match):
    with pytest.raises(ValueError, match=match):
        EnsembleConfig(**kwargs)


def test_a_balanced_fit_recovers_the_true_posterior_for_its_reward():
    """A skewed toy (class 0 at 10 %, x ~ N(−1, 1); class 2 at 90 %, x ~ N(1, 1)): the
    class-balanced fit's own probabilities are the equal-prior posterior, and the agent's
    R̂ is computed from the true one, p(c | x) ∝ p_bal(c | x) π_c."""
    rng = np.random.default_rng(0)
    n = 4000
    y = np.where(rng.random(n) < 0.1, 0, 2).astype(np.int32)
    x = (np.where(y == 0, -1.0, 1.0) + rng.standard_normal(n)).astype(np.float32)[:, None]
    data = LabelledSet(x, x, y, np.zeros(n, np.int32)).padded(n)
    cfg = EnsembleConfig(hidden=(16,), n_steps=2000, lr=3e-3, batch_size=512)
    grid = jnp.linspace(-2.0, 2.0, 21)[:, None]

    def fitted(config):
        ens = init_ensemble(1, 3, config, key=jax.random.key(0))
        return make_fitter(3, config, config.n_steps)(ens, data, key=jax.random.key(1))[0]

    def truth(prior0):  # p(class 0 | x) for a prior of prior0 on class 0
        l0, l2 = np.exp(-0.5 * (grid[:, 0] + 1) ** 2), np.exp(-0.5 * (grid[:, 0] - 1) ** 2)
        return prior0 * l0 / (prior0 * l0 + (1 - prior0) * l2)

    pi0 = float(np.mean(y == 0))
    ens = fitted(cfg)
    balanced = np.asarray(jax.vmap(ens.mean_probs)(grid))[:, 0]
    corrected = np.asarray(jax.vmap(ens.planning_probs)(grid))[:, 0]
    np.testing.assert_allclose(balanced, truth(0.5), atol=0.08)
    np.testing.assert_allclose(corrected, truth(pi0), atol=0.06)
    assert np.max(np.abs(corrected - balanced)) > 0.3  # the correction matters here
    r = jnp.asarray(REWARDS)
    rewards = np.asarray(jax.vmap(lambda v: ens.planning_reward(v, r))(grid))
    np.testing.assert_allclose(rewards, -10.0 * corrected + 1.0 * (1 - corrected), atol=1e-4)
    # The acquisition functions' R̂ stays the balanced one.
    acquired = np.asarray(jax.vmap(lambda v: ens.reward(v, r))(grid))
    np.testing.assert_allclose(
        acquired, np.asarray(jax.vmap(ens.mean_probs)(grid)) @ REWARDS, atol=1e-4
    )
    # Switched off, R̂ reads the balanced posterior.
    off = fitted(dataclasses.replace(cfg, prior_correction=False))
    np.testing.assert_allclose(
        np.asarray(jax.vmap(off.planning_probs)(grid)), np.asarray(jax.vmap(off.mean_probs)(grid))
    )
