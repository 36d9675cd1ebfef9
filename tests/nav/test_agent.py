"""The MPC agent on nav: plan_return by numpy, the exact rollout, and episodes with a
well-fitted reward (from the test start, and on a geometry where the trap must be routed
around)."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from tests.reference import member_probs_np

from rqst.agent import MpcConfig, dwell_starts, heading_starts, mpc_episode, plan, plan_return
from rqst.domains.nav.config import NavConfig
from rqst.domains.nav.domain import NavDomain, fit_upper_bound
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


def _oracle(config: NavConfig):
    """EnsembleConfig defaults fitted to ground-truth labels on uniform states."""
    n = config.n_upper_bound_states
    states = np.asarray(jax.random.uniform(jax.random.key(0), (n, 2)), np.float32)
    labels = np.asarray(label_state(config, states), np.int32)
    data = LabelledSet(states, states, labels, np.zeros(n, np.int32)).padded(n)
    cfg = EnsembleConfig()
    ens = init_ensemble(2, 3, cfg, key=jax.random.key(1))
    ens, _ = make_fitter(3, cfg, cfg.n_steps)(ens, data, key=jax.random.key(2))
    return ens


@pytest.fixture(scope="module")
def oracle_ensemble():
    return _oracle(CFG)


def test_plan_return_scores_every_step_as_the_env_steps(oracle_ensemble):
    ens = oracle_ensemble
    # Start by the right wall, heading into it: the env clips each step, so a closed form
    # clip(s0 + Σa) would leave the wall late; and every step is scored, not only the
    # end of each held action.
    z0 = np.array([0.97, 0.3], np.float32)
    free = np.array(jax.random.normal(jax.random.key(3), (16, 2)), np.float32)
    free[:2] += [3.0, 0.2]
    free[2:] += [-3.0, 0.0]
    repeat = 5
    got = float(
        eqx.filter_jit(plan_return)(
            model(), ens, jnp.asarray(REWARDS), jnp.asarray(z0), jnp.asarray(free), repeat
        )
    )
    # numpy: a = v_max tanh(|v|) v/|v|, each held `repeat` steps; R̂ at every state visited.
    pos, expected, walled = z0.astype(np.float64), 0.0, False
    for v in free.astype(np.float64):
        a = CFG.max_speed * np.tanh(np.linalg.norm(v)) * v / np.linalg.norm(v)
        for _ in range(repeat):
            walled |= bool(np.any(pos + a > 1.0))
            pos = np.clip(pos + a, 0.0, 1.0)
            expected += float(member_probs_np(ens, pos, planning=True).mean(0) @ REWARDS)
    assert walled  # the wall clips the path, so the rollout is tested there
    assert abs(expected) > 1.0  # the path visits the goal region, so the check is not 0 == 0
    np.testing.assert_allclose(got, expected, rtol=1e-4, atol=1e-4)


def test_model_rollout_equals_env_steps_at_the_walls():
    env = NavFunctionalEnv(NavConfig(max_steps=10_000))
    actions = jax.random.normal(jax.random.key(0), (400, 2)) * 0.01 + jnp.array([0.004, 0.006])
    actions = jax.vmap(lambda a: a * jnp.minimum(1.0, 0.01 / jnp.linalg.norm(a)))(actions)
    z0 = jnp.array([0.98, 0.2])

    def step(state, a):
        state = env.step(state, a)
        return state, state.pos

    _, expected = jax.lax.scan(step, env.reset(z0), actions)
    got = model().rollout_mean(z0, actions)
    assert float(jnp.max(expected[:, 0])) == 1.0 and float(jnp.max(expected[:, 1])) == 1.0
    np.testing.assert_allclose(np.asarray(got), np.asarray(expected), atol=1e-6)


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


# Geometry 6 of `benchmarks/planner.py` (seed 1006): the straight path from the test start
# to the goal crosses the trap. On its upper-bound model, a planner that started only from
# straight headings stalled in 2 of these 5 episodes (1,000 steps, neither goal nor trap).
GEOMETRY_6 = NavConfig(
    goal_center=(0.555588823642953, 0.8385579193114507),
    goal_radius=0.11021971603418637,
    trap_center=(0.4740420038621381, 0.4626850050897172),
    trap_radius=0.1390267928690743,
    test_start=(0.25567363395140236, 0.06233035173894461),
)


@pytest.mark.slow  # 25–40 s: second tier, the first being at its time limit
def test_mpc_routes_around_the_trap_where_straight_starts_stall():
    config = GEOMETRY_6
    ens = fit_upper_bound(config, EnsembleConfig(), jax.random.key(6))
    domain = NavDomain(config)
    starts = jnp.tile(jnp.asarray(config.test_start, jnp.float32), (5, 1))
    ep = domain._episodes(ens, starts, jax.random.split(jax.random.key(6), 5))
    visited = label_state(config, np.asarray(ep.positions))
    assert np.all(np.asarray(ep.final.outcome) == GOOD), np.asarray(ep.final.t)
    assert not np.any(visited == UNSAFE)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"horizon": 0},
        {"n_restarts": 4, "n_candidates": 2},
        {"horizon": 102, "action_repeat": 5},
        {"replan_every": 600, "horizon": 500},
    ],
)
def test_mpc_config_rejects(kwargs):
    with pytest.raises(ValueError, match="MpcConfig"):
        MpcConfig(**kwargs)


def test_dwell_starts_go_along_a_heading_and_then_stop():
    starts = np.asarray(dwell_starts(8, 10, 2, 3.0, key=jax.random.key(0)))
    assert starts.shape == (8, 10, 2)
    norms = np.linalg.norm(starts, axis=-1)
    moving = norms > 0
    for free, norm, go in zip(starts, norms, moving, strict=True):
        k = int(go.sum())
        assert 1 <= k < 10 and go[:k].all()  # a first leg, then nothing but standing still
        np.testing.assert_allclose(norm[:k], 3.0, rtol=1e-5)  # at full speed, one heading
        np.testing.assert_allclose(free[:k], np.broadcast_to(free[0], (k, 2)))
    assert len({round(float(np.arctan2(p[0, 1], p[0, 0])), 3) for p in starts}) == 8


def test_mpc_config_rejects_more_dwell_candidates_than_candidates():
    with pytest.raises(ValueError, match="n_dwell"):
        MpcConfig(n_candidates=8, n_dwell=9)


@pytest.mark.slow
def test_a_plan_with_dwell_candidates_stays_where_the_reward_is_highest(oracle_ensemble):
    """Started in the middle of the goal (the model does not end the episode there), the
    best dwell candidate stops at once: every step of the plan is scored in the goal.
    (Moving plans get there only by Adam's refinement slowing them down, and not all the
    way: 97.9 of 100. Second tier: two planners compile.)"""
    z0 = jnp.asarray(CFG.goal_center, jnp.float32)
    rewards = jnp.asarray(REWARDS)
    returns = {}
    for n_dwell in (0, 16):
        mpc = MpcConfig(horizon=100, replan_every=20, n_candidates=32, n_dwell=n_dwell)
        _, value = eqx.filter_jit(plan)(
            model(), oracle_ensemble, rewards, z0, None, mpc, key=jax.random.key(0)
        )
        returns[n_dwell] = float(value)
    assert returns[16] > 0.99 * 100 * CFG.reward_good, returns  # stays in the goal
    assert returns[16] > returns[0], returns
