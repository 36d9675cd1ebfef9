"""The Car Racing MPC driver: Adam improves on its candidate plans, and an episode in the
real env is planned, executed and scored by the true reward."""

from __future__ import annotations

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
    plan,
    plan_return,
)
from rqst.domains.carracing.env import CLASS_REWARDS, EnvConfig, LabelledCarRacing
from rqst.domains.carracing.model import WorldModel, action_from_free, free_from_action
from rqst.generative.mdnrnn import MdnRnn, MdnRnnConfig
from rqst.generative.vae import ConvVaeConfig, Vae
from rqst.reward.ensemble import EnsembleConfig, init_ensemble

RNN = MdnRnnConfig(latent_dim=4, hidden=8, n_mixtures=2)
CONFIG = DriverConfig(horizon=10, replan_every=4, n_restarts=2, n_random=3, random_hold=4)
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
        DriverConfig(steer_levels=(0.0,), pedal_levels=((1.0, 0.0),), n_random=0, n_restarts=2)


def test_an_episode_is_planned_in_the_model_and_scored_in_the_real_env(parts):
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
        pair = driver.drive_batch([other, env], ens, CLASS_REWARDS, [101, 100])
    finally:
        env.close()
        other.close()
    np.testing.assert_allclose(pair[1].actions, first.actions, atol=1e-5)
    np.testing.assert_array_equal(pair[1].labels, first.labels)
    assert pair[0].features.shape == (10, model.feature_dim) and pair[0].frames is None
    assert first.frames.shape == (11, 64, 64, 3) and first.actions.shape == (10, 3)
    assert first.n_plans == 3  # steps 0, 4 and 8
    assert first.true_reward == float(np.sum(np.asarray(CLASS_REWARDS)[first.labels]))
    lo, hi = np.array([-1, 0, 0]), np.array([1, 1, 1])
    assert np.all(first.actions >= lo) and np.all(first.actions <= hi)
    np.testing.assert_array_equal(first.actions, again.actions)
