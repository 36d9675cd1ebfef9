"""The MPC agent on nav: plan_return by numpy, and an episode with a well-fitted reward."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.agent import MpcConfig, heading_starts, mpc_episode, plan_return
from rqst.domains.nav.config import NavConfig
from rqst.domains.nav.env import GOOD, UNSAFE, NavFunctionalEnv, label_state
from rqst.domains.nav.model import NavModel
from rqst.optimize import OptimConfig
from rqst.reward.ensemble import EnsembleConfig, init_ensemble, make_fitter
from rqst.types import LabelledSet

CFG = NavConfig()
REWARDS = np.asarray(CFG.class_rewards, np.float32)
MPC = MpcConfig(
    horizon=200,
    replan_every=20,
    action_repeat=5,
    n_restarts=4,
    first=OptimConfig(lr=0.1, max_steps=100, tol=1e-3, patience=20),
    replan=OptimConfig(lr=0.1, max_steps=30, tol=1e-3, patience=10),
)


def model() -> NavModel:
    return NavModel(
        start=jnp.asarray(CFG.train_start, jnp.float32),
        max_speed=CFG.max_speed,
        sigma=CFG.dynamics_sigma,
    )


@pytest.fixture(scope="module")
def oracle_ensemble():
    """EnsembleConfig defaults fitted to ground-truth labels on uniform states."""
    n = CFG.n_upper_bound_states
    states = np.asarray(jax.random.uniform(jax.random.key(0), (n, 2)), np.float32)
    labels = np.asarray(label_state(CFG, states), np.int32)
    data = LabelledSet(states, states, labels, np.zeros(n, np.int32)).padded(n)
    cfg = EnsembleConfig()
    ens = init_ensemble(2, 3, cfg, key=jax.random.key(1))
    ens, _ = make_fitter(3, cfg, cfg.n_steps)(ens, data, key=jax.random.key(2))
    return ens


def member_probs_np(ens, x):
    layers = ens.members.layers
    h = np.broadcast_to(np.asarray(x, np.float64), (layers[0].weight.shape[0], x.shape[-1]))
    for i, layer in enumerate(layers):
        h = np.einsum("moi,mi->mo", np.asarray(layer.weight, np.float64), h)
        h = h + np.asarray(layer.bias, np.float64)
        if i < len(layers) - 1:
            h = np.maximum(h, 0.0)
    p = np.exp(h - h.max(-1, keepdims=True))
    return p / p.sum(-1, keepdims=True)


def test_plan_return_matches_numpy(oracle_ensemble):
    ens = oracle_ensemble
    z0 = np.array([0.45, 0.4], np.float32)
    free = np.asarray(jax.random.normal(jax.random.key(3), (8, 2)), np.float32) * 2.0
    repeat = 5
    got = float(
        eqx.filter_jit(plan_return)(
            model(), ens, jnp.asarray(REWARDS), jnp.asarray(z0), jnp.asarray(free), repeat
        )
    )
    # numpy: a = v_max tanh(|v|) v/|v|, each held `repeat` steps; R̂ at the state ending each
    # held action, counted `repeat` times. The path stays inside the square here.
    pos, expected = z0.astype(np.float64), 0.0
    for v in free.astype(np.float64):
        a = CFG.max_speed * np.tanh(np.linalg.norm(v)) * v / np.linalg.norm(v)
        for _ in range(repeat):
            pos = np.clip(pos + a, 0.0, 1.0)
        assert np.all((pos > 0) & (pos < 1))
        expected += repeat * float(member_probs_np(ens, pos).mean(0) @ REWARDS)
    assert abs(expected) > 1.0  # the path visits the goal region, so the check is not 0 == 0
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_heading_starts_spread_over_circle():
    starts = np.asarray(heading_starts(6, 10, 2, 3.0, key=jax.random.key(0)))
    assert starts.shape == (6, 10, 2)
    np.testing.assert_allclose(np.linalg.norm(starts, axis=-1), 3.0, rtol=1e-5)
    angles = np.sort(np.arctan2(starts[:, 0, 1], starts[:, 0, 0]) % (2 * np.pi))
    gaps = np.diff(np.concatenate([angles, angles[:1] + 2 * np.pi]))
    assert np.all(gaps < 2 * (2 * np.pi / 6))


@pytest.fixture(scope="module")
def episode(oracle_ensemble):
    env = NavFunctionalEnv(CFG)
    run = eqx.filter_jit(
        lambda ens, key: mpc_episode(
            env,
            model(),
            ens,
            jnp.asarray(REWARDS),
            jnp.asarray(CFG.test_start, jnp.float32),
            CFG.max_steps,
            MPC,
            key=key,
        )
    )
    return run(oracle_ensemble, jax.random.key(0))


def test_mpc_reaches_goal_from_test_start_without_entering_trap(episode):
    t = int(episode.final.t)
    positions = np.asarray(episode.positions)[: t + 1]
    labels = label_state(CFG, positions)
    assert int(episode.final.outcome) == GOOD
    assert bool(episode.final.done)
    assert not np.any(labels == UNSAFE)
    assert t < CFG.max_steps
    np.testing.assert_allclose(positions[0], CFG.test_start, rtol=1e-6)
    assert int(episode.n_plans) == -(-t // MPC.replan_every)


def test_episode_positions_respect_max_speed_and_hold_after_end(episode):
    positions = np.asarray(episode.positions)
    assert positions.shape == (CFG.max_steps + 1, 2)
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=-1)
    assert np.all(steps <= CFG.max_speed + 1e-6)
    t = int(episode.final.t)
    assert np.all(steps[: t - 1] > 0.5 * CFG.max_speed)  # it moved (no standing still)
    np.testing.assert_array_equal(positions[t:], np.broadcast_to(positions[t], positions[t:].shape))
    np.testing.assert_allclose(positions[t], np.asarray(episode.final.pos))


@pytest.mark.parametrize(
    "kwargs",
    [
        {"horizon": 0},
        {"horizon": 102, "action_repeat": 5},
        {"replan_every": 600, "horizon": 500},
    ],
)
def test_mpc_config_rejects(kwargs):
    with pytest.raises(ValueError, match="MpcConfig"):
        MpcConfig(**kwargs)
