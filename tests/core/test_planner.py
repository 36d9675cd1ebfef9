"""The planner core: picks, refinement, and nav's planner as one of its configurations."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.agent import MpcConfig, detour_starts, heading_starts, plan_return
from rqst.agent import plan as nav_plan
from rqst.domains.carracing.agent import DriverConfig
from rqst.domains.nav.config import NavConfig
from rqst.domains.nav.model import NavModel
from rqst.optimize import OptimConfig, refine_best
from rqst.planner import PlannerConfig, pick, plan
from rqst.reward.ensemble import EnsembleConfig, init_ensemble


def test_best_pick_takes_the_highest_finite_score():
    plans = jnp.arange(4.0)[:, None] * jnp.ones((4, 3))
    chosen, value = pick(plans, jnp.array([1.0, jnp.nan, 3.0, -2.0]), "best")
    np.testing.assert_array_equal(chosen, plans[2])
    assert float(value) == 3.0


def test_mppi_weights_plans_by_their_scores():
    plans = jnp.array([[0.0], [1.0]])
    scores = jnp.array([0.0, 1.0])
    cold, _ = pick(plans, scores, "mppi", temperature=1e-3)
    hot, _ = pick(plans, scores, "mppi", temperature=1e3)
    mid, value = pick(plans, scores, "mppi", temperature=1.0)
    w = np.exp(1.0) / (1 + np.exp(1.0))
    np.testing.assert_allclose(cold, [1.0], atol=1e-6)
    np.testing.assert_allclose(hot, [0.5], atol=1e-3)
    np.testing.assert_allclose(mid, [w], rtol=1e-5)
    np.testing.assert_allclose(value, w, rtol=1e-5)


def test_a_random_pick_never_scores_and_depends_on_its_key_only():
    plans = jnp.arange(50.0)[:, None]

    def never(_):
        raise AssertionError("a random pick read the score")

    a = plan(never, plans, how="random", key=jax.random.key(0)).params
    b = plan(None, plans, how="random", key=jax.random.key(0)).params
    c = plan(None, plans, how="random", key=jax.random.key(1)).params
    assert float(a[0]) == float(b[0]) and float(a[0]) != float(c[0])
    with pytest.raises(ValueError, match="key"):
        pick(plans, None, "random")


def test_picking_scores_the_warm_start_with_the_proposals():
    proposals = jnp.array([[1.0], [2.0]])

    def objective(p):
        return -jnp.sum((p - 5.0) ** 2)

    result = plan(objective, proposals, warm=jnp.array([4.0]))
    np.testing.assert_array_equal(result.params, [4.0])
    assert float(result.value) == -1.0 and int(result.n_steps) == 0
    given = plan(objective, proposals, scores=jnp.array([0.0, 100.0]))
    np.testing.assert_array_equal(given.params, [2.0])  # the scores given are the ones read


def test_refinement_is_refine_best():
    proposals = jnp.linspace(-2.0, 2.0, 6)[:, None]
    optim = OptimConfig(lr=0.1, max_steps=20, patience=5)

    def objective(p):
        return -jnp.sum((p - 0.7) ** 2) + 0.1 * jnp.sin(5 * p[0])

    ours = plan(objective, proposals, warm=jnp.array([1.5]), refine=optim, n_refine=3)
    ref = refine_best(objective, proposals, 3, jnp.array([1.5]), optim)
    np.testing.assert_array_equal(ours.params, ref.params)
    assert float(ours.value) == float(ref.value)


@pytest.mark.slow  # 25–40 s: second tier, the first being at its time limit
def test_nav_planner_is_byte_identical_to_candidates_refined_by_adam():
    """Nav's planner, now a configuration of the core, gives exactly what its candidates
    refined by `refine_best` gave before the core existed."""
    cfg = NavConfig()
    model = NavModel(
        start=jnp.asarray(cfg.train_start, jnp.float32),
        max_speed=cfg.max_speed,
        sigma=cfg.dynamics_sigma,
    )
    ens = init_ensemble(2, 3, EnsembleConfig(n_members=2, hidden=(8,)), key=jax.random.key(1))
    rewards = jnp.array([-1.0, 0.0, 1.0])
    config = MpcConfig(horizon=50, replan_every=10, action_repeat=5, n_candidates=8)
    z0 = jnp.array([0.2, -0.4])
    key = jax.random.key(3)
    for warm in (None, jnp.ones((config.n_free, 2))):
        planned = jax.jit(lambda z, w=warm: nav_plan(model, ens, rewards, z, w, config, key=key))
        free, value = planned(z0)

        def before(z, w=warm):
            k_head, k_detour = jax.random.split(key)
            args = (config.n_free, model.action_dim, config.heading_scale)
            cands = jnp.concatenate(
                [heading_starts(4, *args, key=k_head), detour_starts(4, *args, key=k_detour)]
            )

            def score(f):
                return plan_return(model, ens, rewards, z, f, config.action_repeat)

            optim = config.first if w is None else config.replan
            r = refine_best(score, cands, config.n_restarts, w, optim)
            return r.params, r.value

        ref_free, ref_value = jax.jit(before)(z0)
        np.testing.assert_array_equal(free, ref_free)
        assert float(value) == float(ref_value)


def test_every_planner_shares_the_core_checks_under_its_own_name():
    for cls in (PlannerConfig, MpcConfig, DriverConfig):
        with pytest.raises(ValueError, match=cls.__name__):
            cls(horizon=10, replan_every=20)
        with pytest.raises(ValueError, match="n_restarts"):
            cls(n_restarts=0)
