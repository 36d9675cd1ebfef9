"""The Car Racing planner's prior proposals: rollouts of the behaviour prior in the dream,
scored by Σ R̂ and picked, refined under the prior's penalty, or picked at random as the
prior-alone control that never reads R̂."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.domains.carracing.agent import (
    ACTION_HIGH,
    ACTION_LOW,
    FREE_EPS,
    DriverConfig,
    MpcDriver,
    actions_return,
    ar_noise,
    penalised_return,
    plan_prior,
    prior_proposals,
    world_disagreement,
)
from rqst.domains.carracing.env import CLASS_REWARDS
from rqst.domains.carracing.model import WorldModel, free_from_action
from rqst.generative.mdnrnn import MdnRnn, MdnRnnConfig
from rqst.generative.policy import BehaviourPrior, PolicyConfig
from rqst.generative.vae import ConvVaeConfig, Vae
from rqst.optimize import OptimConfig
from rqst.reward.ensemble import EnsembleConfig, init_ensemble

RNN = MdnRnnConfig(latent_dim=4, hidden=8, n_mixtures=2)
CONFIG = DriverConfig(horizon=12, replan_every=4, n_proposals=24, n_restarts=2, proposals="prior")
REWARDS = jnp.asarray(CLASS_REWARDS, jnp.float32)


@pytest.fixture(scope="module")
def parts():
    model = WorldModel(rnn=MdnRnn(RNN, key=jax.random.key(0)), starts=jnp.zeros((1, 4 + 16)))
    prior = BehaviourPrior(
        model.feature_dim,
        ACTION_LOW,
        ACTION_HIGH,
        PolicyConfig(width=16, n_components=2),
        key=jax.random.key(4),
    )
    ens = init_ensemble(
        model.feature_dim, 3, EnsembleConfig(n_members=2, hidden=(8,)), key=jax.random.key(1)
    )
    ens = jax.tree.map(lambda x: 4.0 * x if isinstance(x, jax.Array) else x, ens)
    s0 = jnp.concatenate([jnp.array([0.5, -0.3, 0.2, 0.1]), jnp.zeros(16)])
    return model, prior, ens, s0


def test_ar_noise_is_standard_normal_with_lag_one_correlation_rho():
    eps = np.asarray(ar_noise(jax.random.key(0), (4000, 30, 3), 0.9))
    assert abs(eps.std() - 1.0) < 0.03 and abs(eps[:, -1].std() - 1.0) < 0.05
    lag1 = np.corrcoef(eps[:, 1:].ravel(), eps[:, :-1].ravel())[0, 1]
    assert abs(lag1 - 0.9) < 0.01, lag1
    white = np.asarray(ar_noise(jax.random.key(0), (4000, 30, 3), 0.0))
    assert abs(np.corrcoef(white[:, 1:].ravel(), white[:, :-1].ravel())[0, 1]) < 0.02


def test_prior_proposals_stay_within_the_bounds_and_follow_the_dream(parts):
    model, prior, _, s0 = parts
    actions, feats = prior_proposals(model, prior, s0, CONFIG, jax.random.key(2))
    assert actions.shape == (24, 12, 3) and feats.shape == (24, 12, model.feature_dim)
    a = np.asarray(actions)
    assert np.all(a >= ACTION_LOW) and np.all(a <= ACTION_HIGH)
    assert len(np.unique(a[:, 0, 0])) == 24  # every proposal its own draw
    # The features are the world model's mean rollout of each proposal's actions.
    np.testing.assert_allclose(feats[5], model.rollout(s0, actions[5]), atol=1e-5)
    again, _ = prior_proposals(model, prior, s0, CONFIG, jax.random.key(2))
    np.testing.assert_array_equal(a, again)


def test_the_best_pick_is_the_proposal_with_the_highest_return(parts):
    model, prior, ens, s0 = parts
    key = jax.random.key(3)
    actions, _ = prior_proposals(model, prior, s0, CONFIG, jax.random.split(key)[0])
    returns = np.asarray(
        jax.jit(jax.vmap(lambda a: actions_return(model, ens, REWARDS, s0, a)))(actions)
    )
    chosen, value = plan_prior(model, prior, ens, REWARDS, s0, None, CONFIG, key)
    best = int(np.argmax(returns))
    assert len(set(np.round(returns, 3).tolist())) > 20  # the proposals differ in return
    np.testing.assert_array_equal(chosen, actions[best])
    np.testing.assert_allclose(value, returns[best], rtol=1e-4)
    # A warm start that scores higher than every proposal is kept.
    warm = actions[best]
    _, again = plan_prior(model, prior, ens, REWARDS, s0, warm, CONFIG, jax.random.key(9))
    assert float(again) >= returns[best] - 1e-4


def test_the_penalty_gradient_matches_finite_differences(parts):
    model, prior, ens, s0 = parts
    actions, _ = prior_proposals(model, prior, s0, CONFIG, jax.random.key(5))
    free = free_from_action(actions[0], eps=FREE_EPS)

    f = jax.jit(lambda x: penalised_return(model, ens, REWARDS, prior, 0.7, s0, x))
    grad = jax.jit(jax.grad(f))(free)
    for i in range(3):
        d = jax.random.normal(jax.random.key(10 + i), free.shape)
        d = d / jnp.linalg.norm(d)
        h = 1e-2
        fd = (float(f(free + h * d)) - float(f(free - h * d))) / (2 * h)
        np.testing.assert_allclose(float(jnp.sum(grad * d)), fd, rtol=0.03, atol=0.02)
    # The penalty is β Σ log π_β of the plan's actions: at β = 0 only Σ R̂ is left.
    no_penalty = penalised_return(model, ens, REWARDS, prior, 0.0, s0, free)
    from rqst.domains.carracing.model import action_from_free

    plain = actions_return(model, ens, REWARDS, s0, action_from_free(free))
    np.testing.assert_allclose(no_penalty, plain, rtol=1e-5)


@pytest.mark.slow  # Adam through the dream (compiles for ~10 s): `make test-slow`
def test_refinement_under_the_penalty_improves_the_penalised_return(parts):
    model, prior, ens, s0 = parts
    few = OptimConfig(lr=5e-2, max_steps=30)
    config = DriverConfig(
        horizon=12,
        replan_every=4,
        n_proposals=24,
        n_restarts=2,
        prior_refine=True,
        first=few,
        proposals="prior",
    )
    key = jax.random.key(6)
    actions, _ = prior_proposals(model, prior, s0, config, jax.random.split(key)[0])

    def f(a):
        return penalised_return(
            model, ens, REWARDS, prior, 1.0, s0, free_from_action(a, eps=FREE_EPS)
        )

    best_proposal = float(jnp.max(jax.jit(jax.vmap(f))(actions)))
    chosen, value = plan_prior(model, prior, ens, REWARDS, s0, None, config, key)
    assert float(value) > best_proposal + 1e-3, (float(value), best_proposal)
    a = np.asarray(chosen)
    assert np.all(a >= ACTION_LOW) and np.all(a <= ACTION_HIGH)


def test_the_prior_alone_control_never_reads_the_reward_model(parts):
    model, prior, ens, _ = parts
    vae = Vae(
        ConvVaeConfig(latent_dim=4, channels=(4, 8, 8, 8), decoder_hidden=()),
        key=jax.random.key(2),
    )
    control = dataclasses.replace(CONFIG, pick="random")
    driver = MpcDriver(vae=vae, model=model, config=control, prior=prior)
    other = jax.tree.map(lambda x: -3.0 * x if isinstance(x, jax.Array) else x, ens)
    poisoned = jax.tree.map(lambda x: x * jnp.nan if isinstance(x, jax.Array) else x, ens)
    z = jnp.array([[0.5, -0.3, 0.2, 0.1], [0.1, 0.0, -0.2, 0.4]])
    state = (jnp.zeros((2, 8)), jnp.zeros((2, 8)))
    tracks = jnp.array([100, 101])

    def plans(e, previous=None):
        return np.asarray(driver.plan_batch(e, REWARDS, z, state, previous, tracks, jnp.asarray(0)))

    first = plans(ens)
    for e in (other, poisoned, None):
        np.testing.assert_array_equal(plans(e), first)
    assert np.all(np.isfinite(first))
    # Picking by Σ R̂ does read it: the two reward models choose different plans.
    best = MpcDriver(vae=vae, model=model, config=CONFIG, prior=prior)
    a = best.plan_batch(ens, REWARDS, z, state, None, tracks, jnp.asarray(0))
    b = best.plan_batch(other, REWARDS, z, state, None, tracks, jnp.asarray(0))
    assert not np.allclose(a, b)
    # The planner's draws follow the run's seed.
    c = driver.plan_batch(None, REWARDS, z, state, None, tracks, jnp.asarray(0), jnp.asarray(1))
    assert not np.allclose(c, first)


def test_prior_proposals_need_a_prior_and_refuse_the_candidate_options(parts):
    model, *_ = parts
    vae = Vae(
        ConvVaeConfig(latent_dim=4, channels=(4, 8, 8, 8), decoder_hidden=()),
        key=jax.random.key(2),
    )
    with pytest.raises(ValueError, match="fit-prior"):
        MpcDriver(vae=vae, model=model, config=CONFIG)
    MpcDriver(vae=vae, model=model, config=DriverConfig(proposals="candidates"))
    with pytest.raises(ValueError, match="proposals candidates"):
        DriverConfig(proposals="prior", search="cem")
    with pytest.raises(ValueError, match="pick"):
        DriverConfig(pick="worst")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="noise_correlation"):
        DriverConfig(noise_correlation=1.0)


def test_a_pessimistic_pick_takes_the_best_mean_minus_kappa_spread(parts):
    model, prior, ens, s0 = parts
    config = dataclasses.replace(CONFIG, pessimism=3.0)
    key = jax.random.key(7)
    actions, feats = prior_proposals(model, prior, s0, config, jax.random.split(key)[0])

    def members(f):
        probs = jax.nn.softmax(jax.vmap(ens.logits)(f) + ens.log_prior, -1)
        return jnp.sum(probs @ REWARDS, axis=0)

    sums = np.asarray(jax.vmap(members)(feats))  # [K, m]
    pessimistic = sums.mean(1) - 3.0 * sums.std(1)
    chosen, value = plan_prior(model, prior, ens, REWARDS, s0, None, config, key)
    np.testing.assert_array_equal(chosen, actions[int(np.argmax(pessimistic))])
    np.testing.assert_allclose(value, pessimistic.max(), rtol=1e-4, atol=1e-4)
    assert int(np.argmax(pessimistic)) != int(np.argmax(sums.mean(1)))  # it changes the pick


def test_the_world_models_disagreement_is_their_spread_and_changes_the_pick(parts):
    model, prior, ens, s0 = parts
    other = WorldModel(rnn=MdnRnn(RNN, key=jax.random.key(11)), starts=model.starts)
    s1 = s0.at[4:].set(0.1)  # the other model's own LSTM state
    key = jax.random.key(7)
    actions, feats = prior_proposals(model, prior, s0, CONFIG, jax.random.split(key)[0])
    # One model, or a copy of itself, disagrees with nothing.
    np.testing.assert_allclose(world_disagreement(model, actions[0], feats[0], ()), 0.0)
    same = world_disagreement(model, actions[0], feats[0], ((model, s0),))
    np.testing.assert_allclose(same, 0.0, atol=1e-6)
    # Two models: Σ_t of the root mean over dimensions of the variance of z_{t+1}.
    z0, z1 = np.asarray(feats[0, :, :4]), np.asarray(other.rollout(s1, actions[0])[:, :4])
    expected = np.sum(np.sqrt(np.mean(np.var(np.stack([z0, z1]), axis=0), axis=-1)))
    got = world_disagreement(model, actions[0], feats[0], ((other, s1),))
    np.testing.assert_allclose(got, expected, rtol=1e-5)
    # The pick maximises Σ R̂ − κ_w Σ u_t, and a large κ_w changes it.
    config = dataclasses.replace(CONFIG, disagreement=100.0)
    spread = jax.vmap(lambda a, f: world_disagreement(model, a, f, ((other, s1),)))
    returns = jax.vmap(lambda a: actions_return(model, ens, REWARDS, s0, a))(actions)
    score = np.asarray(returns - 100.0 * spread(actions, feats))
    chosen, value = plan_prior(model, prior, ens, REWARDS, s0, None, config, key, ((other, s1),))
    np.testing.assert_array_equal(chosen, actions[int(np.argmax(score))])
    np.testing.assert_allclose(value, score.max(), rtol=1e-4, atol=1e-4)
    assert int(np.argmax(score)) != int(np.argmax(np.asarray(returns)))
    with pytest.raises(ValueError, match="disagreement"):
        DriverConfig(proposals="candidates", disagreement=1.0)
    vae = Vae(
        ConvVaeConfig(latent_dim=4, channels=(4, 8, 8, 8), decoder_hidden=()),
        key=jax.random.key(2),
    )
    with pytest.raises(ValueError, match="others"):
        MpcDriver(vae=vae, model=model, config=config, prior=prior)
    # The driver keeps the other model's LSTM state and plans with it.
    driver = MpcDriver(vae=vae, model=model, config=config, prior=prior, others=(other,))
    z = jnp.array([[0.5, -0.3, 0.2, 0.1]])
    state = (jnp.zeros((1, 8)), jnp.zeros((1, 8)))
    states = (state,)
    moved = driver.advance_others(states, z, jnp.array([[0.3, 0.5, 0.0]]))
    np.testing.assert_allclose(
        moved[0][0][0],
        other.rnn.step((state[0][0], state[1][0]), z[0], jnp.array([0.3, 0.5, 0.0]))[0][0],
        rtol=1e-5,
    )
    planned = driver.plan_batch(
        ens, REWARDS, z, state, None, jnp.array([100]), jnp.asarray(0), jnp.asarray(0), states
    )
    assert planned.shape == (1, CONFIG.horizon, 3) and np.all(np.isfinite(planned))
