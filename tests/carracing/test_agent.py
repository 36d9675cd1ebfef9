"""The Car Racing MPC driver: Adam improves on its candidate plans, and an episode in the
real env is planned, executed and scored by the true reward."""

from __future__ import annotations

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.agent import shift
from rqst.domains.carracing.agent import (
    ACTION_HIGH,
    ACTION_LOW,
    FREE_EPS,
    DriverConfig,
    MpcDriver,
    candidate_plans,
    cem,
    plan,
    plan_return,
)
from rqst.domains.carracing.env import CLASS_REWARDS, EnvConfig, LabelledCarRacing
from rqst.domains.carracing.model import WorldModel, action_from_free, free_from_action
from rqst.generative.mdnrnn import MdnRnn, MdnRnnConfig
from rqst.generative.vae import ConvVaeConfig, Vae
from rqst.reward.ensemble import EnsembleConfig, init_ensemble

RNN = MdnRnnConfig(latent_dim=4, hidden=8, n_mixtures=2)
CONFIG = DriverConfig(
    horizon=10, replan_every=4, n_restarts=2, n_random=3, random_hold=4, proposals="candidates"
)
REWARDS = jnp.asarray(CLASS_REWARDS, jnp.float32)


@pytest.fixture(scope="module")
def parts():
    rnn = MdnRnn(RNN, key=jax.random.key(0))
    model = WorldModel(rnn=rnn, starts=jnp.zeros((1, 4 + 16)))
    ens = init_ensemble(
        model.feature_dim, 3, EnsembleConfig(n_members=2, hidden=(8,)), key=jax.random.key(1)
    )
    # Sharper members, so the predicted return varies with the plan.
    ens = jax.tree.map(lambda x: 4.0 * x if isinstance(x, jax.Array) else x, ens)
    return model, ens


def test_shift_drops_the_executed_steps_and_repeats_the_last_action():
    free = jnp.arange(5.0)[:, None] * jnp.ones((5, 3))
    np.testing.assert_array_equal(shift(free, 2)[:, 0], [2, 3, 4, 4, 4])


def test_adam_improves_on_the_best_candidate_plan(parts):
    model, ens = parts
    s0 = jnp.concatenate([jnp.array([0.5, -0.3, 0.2, 0.1]), jnp.zeros(16)])
    key = jax.random.key(3)
    cands = free_from_action(candidate_plans(CONFIG, key), eps=FREE_EPS)
    best_candidate = max(float(plan_return(model, ens, REWARDS, s0, c)) for c in cands)
    free, value = jax.jit(lambda s: plan(model, ens, REWARDS, s, None, CONFIG, key))(s0)
    assert free.shape == (10, 3)
    np.testing.assert_allclose(value, plan_return(model, ens, REWARDS, s0, free), rtol=1e-4)
    assert float(value) > best_candidate + 0.05, (float(value), best_candidate)


def test_candidate_plans_stay_within_the_action_bounds_and_include_interior_actions():
    plans = np.asarray(candidate_plans(CONFIG, jax.random.key(0)))
    assert plans.shape == (CONFIG.n_candidates, CONFIG.horizon, 3)
    assert np.all(plans >= ACTION_LOW) and np.all(plans <= ACTION_HIGH)
    steer, gas = plans[..., 0], plans[..., 1]
    assert np.any((np.abs(steer) > 0.05) & (np.abs(steer) < 0.6))  # moderate steering
    assert np.any((gas > 0.05) & (gas < 0.6))  # part gas
    random = plans[-CONFIG.n_random :]
    assert np.all(random[:, :4] == random[:, :1])  # each random action held for its spell
    assert not np.allclose(random[:, 0], random[:, 4])
    # Mapped to free variables and back, the plans keep their bounds, strictly inside.
    back = np.asarray(action_from_free(free_from_action(jnp.asarray(plans), eps=FREE_EPS)))
    assert np.all(back > ACTION_LOW - 1e-6) and np.all(back < ACTION_HIGH + 1e-6)
    again = np.asarray(candidate_plans(CONFIG, jax.random.key(0)))
    np.testing.assert_array_equal(plans, again)


def test_a_throttle_driver_never_presses_both_pedals():
    from rqst.domains.carracing.agent import driver_actions, driver_free

    free = jax.random.normal(jax.random.key(0), (200, 3)) * 3
    a = np.asarray(driver_actions(free, "throttle"))
    assert np.all(a >= ACTION_LOW) and np.all(a <= ACTION_HIGH)
    assert np.all(np.minimum(a[:, 1], a[:, 2]) == 0.0)  # gas or brake, never both
    plans = candidate_plans(CONFIG, jax.random.key(1))
    back = np.asarray(driver_actions(driver_free(plans, "throttle", FREE_EPS), "throttle"))
    pedal = np.asarray(plans[..., 1] - plans[..., 2])
    np.testing.assert_allclose(back[..., 1] - back[..., 2], pedal, atol=FREE_EPS + 1e-6)
    with pytest.raises(ValueError, match="pedals"):
        DriverConfig(pedals="clutch")


def test_driver_config_refuses_levels_outside_the_bounds():
    with pytest.raises(ValueError, match="steer_levels"):
        DriverConfig(steer_levels=(1.5,))
    with pytest.raises(ValueError, match="pedal_levels"):
        DriverConfig(pedal_levels=((-0.2, 0.0),))
    with pytest.raises(ValueError, match="n_restarts"):
        DriverConfig(
            steer_levels=(0.0,),
            pedal_levels=((1.0, 0.0),),
            n_random=0,
            n_restarts=2,
            proposals="candidates",
        )


@pytest.mark.slow  # end to end (planned episodes in the real Box2D env): `make test-slow`
def test_an_episode_is_planned_in_the_model_and_scored_in_the_real_env(parts, capsys):
    model, ens = parts
    vae = Vae(
        ConvVaeConfig(latent_dim=4, channels=(4, 8, 8, 8), decoder_hidden=()),
        key=jax.random.key(2),
    )
    driver = MpcDriver(vae=vae, model=model, config=CONFIG)
    env = LabelledCarRacing(EnvConfig(max_steps=10, zoom_steps=0))
    other = LabelledCarRacing(EnvConfig(max_steps=10, zoom_steps=0))
    try:
        first = driver.drive(env, ens, CLASS_REWARDS, track_seed=100)
        again = driver.drive(env, ens, CLASS_REWARDS, track_seed=100)
        # In lockstep with another track, each episode is what it is alone.
        pair = driver.drive_batch([other, env], ens, CLASS_REWARDS, [101, 100], progress=True)
    finally:
        env.close()
        other.close()
    # Driving shows its progress: steps of the episodes driven side by side.
    assert "[drive] 10/10 steps × 2" in capsys.readouterr().err
    np.testing.assert_allclose(pair[1].actions, first.actions, atol=1e-5)
    np.testing.assert_array_equal(pair[1].labels, first.labels)
    assert pair[0].features.shape == (10, model.feature_dim) and pair[0].frames is None
    assert first.frames.shape == (11, 64, 64, 3) and first.actions.shape == (10, 3)
    assert first.n_plans == 3  # steps 0, 4 and 8
    assert first.true_reward == float(np.sum(np.asarray(CLASS_REWARDS)[first.labels]))
    lo, hi = np.array([-1, 0, 0]), np.array([1, 1, 1])
    assert np.all(first.actions >= lo) and np.all(first.actions <= hi)
    np.testing.assert_array_equal(first.actions, again.actions)


def test_cem_finds_a_plan_at_least_as_good_as_the_candidates_within_the_bounds(parts):
    model, ens = parts
    s0 = jnp.concatenate([jnp.array([0.5, -0.3, 0.2, 0.1]), jnp.zeros(16)])
    key = jax.random.key(3)
    config = DriverConfig(
        horizon=10,
        n_restarts=2,
        n_random=3,
        random_hold=4,
        search="cem",
        proposals="candidates",
        cem_samples=16,
        cem_elites=4,
        cem_iters=3,
    )
    cands = free_from_action(candidate_plans(config, key), eps=FREE_EPS)
    best_candidate = max(float(plan_return(model, ens, REWARDS, s0, c)) for c in cands)

    def score(a):
        return plan_return(model, ens, REWARDS, s0, free_from_action(a, eps=FREE_EPS))

    mean = jnp.clip(jax.random.uniform(jax.random.key(4), (10, 3)), 0.1, 0.9)
    elites = np.asarray(jax.jit(lambda k: cem(score, mean, config, k))(jax.random.key(5)))
    assert elites.shape == (4, 10, 3)
    assert np.all(elites >= ACTION_LOW + FREE_EPS - 1e-6)
    assert np.all(elites <= ACTION_HIGH - FREE_EPS + 1e-6)
    # The rounds improve on their start: the best elite beats the mean it began from.
    assert float(score(jnp.asarray(elites[0]))) > float(score(mean)) + 0.05
    free, value = jax.jit(lambda s: plan(model, ens, REWARDS, s, None, config, key))(s0)
    np.testing.assert_allclose(value, plan_return(model, ens, REWARDS, s0, free), rtol=1e-4)
    assert float(value) > best_candidate + 0.05, (float(value), best_candidate)
    with pytest.raises(ValueError, match="cem_elites"):
        DriverConfig(search="cem", cem_samples=4, cem_elites=8, proposals="candidates")
    with pytest.raises(ValueError, match="search"):
        DriverConfig(search="mppi")


def test_sampled_dreams_average_returns_over_fixed_draws(parts):
    model, ens = parts
    s0 = jnp.concatenate([jnp.array([0.5, -0.3, 0.2, 0.1]), jnp.zeros(16)])
    free = free_from_action(jnp.full((10, 3), 0.5), eps=FREE_EPS)
    keys = jax.random.split(jax.random.key(7), 3)
    ret = eqx.filter_jit(lambda f, k: plan_return(model, ens, REWARDS, s0, f, dream_keys=k))
    mean_dream = float(plan_return(model, ens, REWARDS, s0, free))
    sampled = float(ret(free, keys))
    by_hand = np.mean([float(ret(free, keys[i : i + 1])) for i in range(3)])
    np.testing.assert_allclose(sampled, by_hand, rtol=1e-5)
    assert sampled != mean_dream  # a sampled dream is not the mean dynamics
    assert float(ret(free, keys)) == sampled  # the same draws for the same keys
    # Still differentiable in the actions (Adam refines over sampled dreams).
    grad = eqx.filter_jit(jax.grad(lambda f: ret(f, keys)))(free)
    assert np.all(np.isfinite(grad)) and np.any(np.abs(grad) > 0)
    feats = model.rollout(s0, jnp.full((10, 3), 0.5), jax.random.key(1))
    assert feats.shape == (10, model.feature_dim)
