"""The MDN-RNN as ReQueST's generative model: exact action bounds, shooting through the
MDN's own weights, the collocation log-likelihood, real start states, and synthesis
through it for every λ."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.acquisition import parse_acquisition
from rqst.domains.carracing.model import (
    SPEED_SCALE,
    CarRnnConfig,
    WorldModel,
    action_from_free,
    free_from_action,
    real_states,
    speed_of,
)
from rqst.generative.mdnrnn import MdnRnn, MdnRnnConfig
from rqst.optimize import OptimConfig
from rqst.reward.ensemble import EnsembleConfig, init_ensemble
from rqst.synthesis import SynthesisConfig, make_synthesiser
from rqst.types import PaddedSet

CONFIG = MdnRnnConfig(latent_dim=3, hidden=8, n_mixtures=2, temperature=0.7)


@pytest.fixture(scope="module")
def world():
    rnn = MdnRnn(CONFIG, key=jax.random.key(0))
    z = jax.random.normal(jax.random.key(1), (21, 3))
    a = action_from_free(jax.random.normal(jax.random.key(2), (20, 3)))
    feats, starts = real_states(rnn, z, a)
    return WorldModel(rnn=rnn, starts=starts, temperature=0.7), z, a, feats


def test_actions_are_mapped_exactly_into_their_bounds():
    v = jnp.array([[-50.0, -50.0, 50.0], [0.0, 0.0, 0.0], [50.0, 50.0, -50.0]])
    a = np.asarray(action_from_free(v))
    assert a.min() >= -1.0 and a[:, 1:].min() >= 0.0 and a.max() <= 1.0
    np.testing.assert_allclose(a.min(axis=0), [-1.0, 0.0, 0.0], atol=1e-6)
    np.testing.assert_allclose(a.max(axis=0), [1.0, 1.0, 1.0], atol=1e-6)
    np.testing.assert_allclose(a[1], [0.0, 0.5, 0.5])
    b = jnp.array([[0.3, 0.9, 0.0], [-1.0, 1.0, 0.2]])
    np.testing.assert_allclose(action_from_free(free_from_action(b)), b, atol=2e-4)


def test_shooting_rolls_the_mdn_forward_with_its_own_weights(world):
    model, _, _, _ = world
    s0 = model.starts[5]
    params = model.init_query(s0, 4, True, key=jax.random.key(3))
    assert set(params) == {"actions"}
    traj = model.query_trajectory(params, s0, True)
    z, state = model.split_state(s0)
    for t, a in enumerate(action_from_free(params["actions"])):
        state, mix = model.rnn.step(state, z, a)
        z = mix.tempered(0.7).mean()
        want = np.concatenate([z, state[1], state[0]])  # [z, c, h]
        np.testing.assert_allclose(traj.features[t], want, atol=1e-5)
    assert traj.states.shape == (5, 3) and float(traj.log_prob) == 0.0
    np.testing.assert_allclose(
        model.rollout(s0, action_from_free(params["actions"])), traj.features, atol=1e-6
    )


def test_collocation_log_prob_is_minus_the_cross_entropy_to_the_mdns_weights(world):
    model, _, _, _ = world
    s0 = model.starts[2]
    shoot = model.query_trajectory(model.init_query(s0, 3, True, key=jax.random.key(4)), s0, True)
    actions = model.init_query(s0, 3, True, key=jax.random.key(4))["actions"]
    # ψ_t along the shooting path; logits m_t = log ψ_t reproduce it exactly.
    z, state = model.split_state(s0)
    log_psi = []
    for a in action_from_free(actions):
        state, mix = model.rnn.step(state, z, a)
        mix = mix.tempered(0.7)
        log_psi.append(jax.nn.log_softmax(mix.logits, axis=-1))
        z = mix.mean()
    log_psi = jnp.stack(log_psi)
    same = model.query_trajectory({"actions": actions, "logits": log_psi}, s0, False)
    np.testing.assert_allclose(same.features, shoot.features, atol=1e-5)
    entropy = -jnp.sum(jnp.exp(log_psi) * log_psi)
    np.testing.assert_allclose(same.log_prob, -entropy, rtol=1e-5)
    # Sharper weights on ψ's most probable components score higher (−CE, not −KL).
    sharp = jnp.where(log_psi == log_psi.max(axis=-1, keepdims=True), 0.0, -30.0)
    lp_sharp = model.query_trajectory({"actions": actions, "logits": sharp}, s0, False).log_prob
    assert float(lp_sharp) > float(same.log_prob)


def test_real_states_continue_the_real_episode(world):
    model, z, a, feats = world
    assert feats.shape == (20, 3 + 16) and model.starts.shape == (21, 3 + 16)
    # One collocation step from the real state at t with the real action, all mass on a
    # mixture whose mean is z_{t+1}'s prediction: the hidden state is the real h_{t+1}.
    t = 7
    traj = model.query_trajectory(
        {"actions": free_from_action(a[t : t + 1], eps=1e-7)}, model.starts[t], True
    )
    np.testing.assert_allclose(traj.features[0, 3:], feats[t, 3:], atol=1e-3)
    np.testing.assert_allclose(traj.states[0], z[t])


def test_the_speed_head_is_the_mdnrnns_auxiliary_target_in_speed_units():
    config = CarRnnConfig(latent_dim=3, hidden=8, n_mixtures=2, speed_weight=0.5)
    assert (config.aux_weight, config.aux_scale) == (0.5, SPEED_SCALE)
    rnn = MdnRnn(config, key=jax.random.key(0))
    h = jax.random.normal(jax.random.key(1), (8,))
    np.testing.assert_allclose(speed_of(rnn, h), rnn.aux(h) * SPEED_SCALE)
    # A config without the head initialises the same LSTM and mixture head.
    plain = MdnRnn(CarRnnConfig(latent_dim=3, hidden=8, n_mixtures=2), key=jax.random.key(0))
    np.testing.assert_array_equal(plain.head.weight, rnn.head.weight)
    with pytest.raises(ValueError, match="no speed head"):
        speed_of(plain, h)
    with pytest.raises(ValueError, match="speed_weight must be >= 0"):
        CarRnnConfig(speed_weight=-1.0)


@pytest.mark.parametrize("lam", [0.0, 1.0, math.inf])
def test_all_afs_synthesise_finite_queries_through_the_world_model(world, lam):
    model, _, _, feats = world
    ens = init_ensemble(
        model.feature_dim, 3, EnsembleConfig(n_members=2, hidden=(8,)), key=jax.random.key(6)
    )
    ref = PaddedSet(
        features=feats[:6],
        embeds=feats[:6, :3],
        labels=jnp.array([0, 1, 2, 1, 1, 0], jnp.int32),
        traj_ids=jnp.zeros(6, jnp.int32),
        mask=jnp.ones(6, bool),
    )
    config = SynthesisConfig(length=5, optim=OptimConfig(lr=0.05, max_steps=20))
    # One hybrid of all four AFs: one compile per λ covers each AF's code path.
    synth = make_synthesiser(model, parse_acquisition("u+pos+neg+n"), lam, config)
    traj, value, steps, nonfinite = synth(
        ens, ref, jnp.array([-1.0, 0.0, 10.0]), key=jax.random.key(7)
    )
    assert traj.features.shape == (5, 3 + 16) and traj.states.shape == (6, 3)
    assert np.isfinite(float(value)) and not bool(nonfinite) and int(steps) >= 1
