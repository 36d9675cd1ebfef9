"""The Car Racing MPC driver: Adam improves on its candidate plans, and an episode in the
real env is planned, executed and scored by the true reward."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.agent import shift
from rqst.domains.carracing.agent import (
    PRIMITIVES,
    DriverConfig,
    MpcDriver,
    plan,
    plan_return,
)
from rqst.domains.carracing.env import CLASS_REWARDS, EnvConfig, LabelledCarRacing
from rqst.domains.carracing.model import WorldModel, free_from_action
from rqst.generative.mdnrnn import MdnRnn, MdnRnnConfig
from rqst.generative.vae import ConvVaeConfig, Vae
from rqst.reward.ensemble import EnsembleConfig, init_ensemble

RNN = MdnRnnConfig(latent_dim=4, hidden=8, n_mixtures=2)
CONFIG = DriverConfig(horizon=10, replan_every=4, n_restarts=2)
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
    prims = free_from_action(jnp.asarray(PRIMITIVES), eps=1e-2)
    best_candidate = max(
        float(plan_return(model, ens, REWARDS, s0, jnp.broadcast_to(p, (10, 3)))) for p in prims
    )
    free, value = jax.jit(lambda s: plan(model, ens, REWARDS, s, None, CONFIG))(s0)
    assert free.shape == (10, 3)
    np.testing.assert_allclose(value, plan_return(model, ens, REWARDS, s0, free), rtol=1e-4)
    assert float(value) > best_candidate + 0.05, (float(value), best_candidate)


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
