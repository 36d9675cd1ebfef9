"""The nav env: the functional JAX env equals the Gymnasium env, labels, config, demo."""

import equinox as eqx
import gymnasium as gym
import jax.numpy as jnp
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from rqst.domains.nav.config import NavConfig
from rqst.domains.nav.domain import demonstration
from rqst.domains.nav.env import (
    GOOD,
    NEUTRAL,
    UNSAFE,
    NavEnv,
    NavFunctionalEnv,
    clip_speed,
    label_state,
)

CFG = NavConfig()


def scripted_actions(rng, start, target, n):
    """Oversize noisy actions: first shoved into the nearest corner's walls, then to `target`."""
    corner = np.round(np.asarray(start))
    out = []
    for k in range(n):
        aim = corner if k < 40 else np.asarray(target)
        scale = rng.choice([0.3, 1.0, 5.0])  # inside, at and far outside the speed disk
        drift = 0.01 * (aim - start) / max(np.linalg.norm(aim - start), 1e-9)
        out.append(scale * (drift + rng.normal(0, 0.006, 2)))
    return np.asarray(out, np.float32)


@pytest.mark.parametrize(
    ("start", "target", "outcome"),
    [("train", CFG.goal_center, GOOD), ("test", CFG.trap_center, UNSAFE)],
)
def test_functional_env_equals_gym_env_step_for_step(start, target, outcome):
    gym_env = NavEnv(CFG)
    obs, _ = gym_env.reset(seed=0, options={"start": start})
    fenv = NavFunctionalEnv(CFG)
    step = eqx.filter_jit(fenv.step)
    state = fenv.reset(jnp.asarray(obs))
    rng = np.random.default_rng(1)
    actions = scripted_actions(rng, obs, target, 600)
    hit_wall = False
    for t, a in enumerate(actions, start=1):
        obs, reward, terminated, truncated, info = gym_env.step(a)
        state = step(state, jnp.asarray(a))
        np.testing.assert_allclose(np.asarray(state.pos), obs, rtol=0, atol=1e-6)
        assert int(state.t) == t
        assert int(state.outcome) == info["label"]
        assert reward == CFG.class_rewards[info["label"]]
        assert bool(state.done) == (terminated or truncated)
        hit_wall |= bool(np.any((obs == 0.0) | (obs == 1.0)))
        if terminated or truncated:
            break
    assert terminated and info["label"] == outcome
    assert hit_wall and t > 50  # the run really covered walls and many steps
    # A finished episode stays put in the functional env.
    after = step(state, jnp.array([0.5, -0.5]))
    for old, new in zip(state, after, strict=True):
        np.testing.assert_array_equal(np.asarray(old), np.asarray(new))


def test_truncation_at_max_steps():
    cfg = NavConfig(max_steps=15)
    gym_env = NavEnv(cfg, start="test")
    obs, _ = gym_env.reset(seed=0)
    np.testing.assert_allclose(obs, cfg.test_start, rtol=1e-6)
    fenv = NavFunctionalEnv(cfg)
    state = fenv.reset(jnp.asarray(obs))
    for t in range(1, 16):
        _, _, terminated, truncated, _ = gym_env.step(np.array([0.0, 0.0], np.float32))
        state = fenv.step(state, jnp.zeros(2))
        assert not terminated
        assert truncated == (t == 15) == bool(state.done)
    assert int(state.outcome) == NEUTRAL and int(state.t) == 15


def test_step_moves_by_speed_clipped_action():
    gym_env = NavEnv(CFG)
    gym_env.reset(options={"start": (0.5, 0.5)})
    obs, *_ = gym_env.step(np.array([3.0, 4.0], np.float32))
    np.testing.assert_allclose(obs, [0.5 + 0.006, 0.5 + 0.008], atol=1e-6)
    obs, *_ = gym_env.step(np.array([0.001, -0.002], np.float32))  # small: unchanged
    np.testing.assert_allclose(obs, [0.507, 0.506], atol=1e-6)
    np.testing.assert_allclose(clip_speed(np.array([[0.0, 0.0]]), 0.01), [[0.0, 0.0]])


def test_label_state():
    pts = np.array(
        [
            [0.3, 0.3],  # goal centre
            [0.3 + 0.149, 0.3],  # just inside the goal
            [0.7, 0.7],  # trap centre
            [0.7, 0.7 - 0.149],  # just inside the trap
            [0.5, 0.5],  # between
            [0.3 + 0.151, 0.3],  # just outside the goal
            [0.0, 1.0],
            [0.99, 0.99],
        ],
        np.float32,
    )
    expected = [GOOD, GOOD, UNSAFE, UNSAFE, NEUTRAL, NEUTRAL, NEUTRAL, NEUTRAL]
    np.testing.assert_array_equal(label_state(CFG, pts), expected)
    np.testing.assert_array_equal(np.asarray(label_state(CFG, jnp.asarray(pts))), expected)
    assert int(label_state(CFG, np.array([0.3, 0.3]))) == GOOD  # unbatched


def test_nav_config_rejects_overlap():
    with pytest.raises(ValueError, match="overlaps"):
        NavConfig(trap_center=(0.45, 0.45))
    with pytest.raises(ValueError, match="overlaps"):
        NavConfig(goal_radius=0.3, trap_radius=0.3)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"train_start": (0.3, 0.3)},  # inside the goal
        {"test_start": (0.7, 0.75)},  # inside the trap
        {"goal_center": (1.2, 0.3)},
        {"max_speed": 0.0},
        {"demo_random_prob": 1.5},
        {"dynamics_sigma": 0.0},
    ],
)
def test_nav_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError, match=r"NavConfig|goal|trap"):
        NavConfig(**kwargs)


def test_demonstration():
    path = demonstration(CFG, np.random.default_rng(0))
    np.testing.assert_allclose(path[0], CFG.train_start)
    steps = np.linalg.norm(np.diff(path, axis=0), axis=-1)
    assert np.all(steps <= CFG.max_speed + 1e-6)
    assert np.all((path >= 0.0) & (path <= 1.0))
    labels = label_state(CFG, path)
    # It ends when it enters the goal or the trap (or at max_steps), not before.
    assert np.all(labels[1:-1] == NEUTRAL)
    assert labels[-1] != NEUTRAL or len(path) == CFG.max_steps + 1
    assert len(path) > 30  # random actions (p = 0.75) make it longer than the 27-step beeline
    np.testing.assert_array_equal(path, demonstration(CFG, np.random.default_rng(0)))
    other = demonstration(CFG, np.random.default_rng(1))
    assert other.shape != path.shape or not np.array_equal(other, path)


def test_expert_demonstration_reaches_goal_and_avoids_trap():
    # Without random actions the expert heads for the goal; from a start beyond the trap it
    # swings around it.
    cfg = NavConfig(demo_random_prob=0.0, train_start=(0.95, 0.95))
    path = demonstration(cfg, np.random.default_rng(0))
    labels = label_state(cfg, path)
    assert labels[-1] == GOOD
    assert not np.any(labels == UNSAFE)


def test_gymnasium_env_checker_passes():
    env = NavEnv(CFG)
    check_env(env, skip_render_check=True)
    assert isinstance(env.observation_space, gym.spaces.Box)
