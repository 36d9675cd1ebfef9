"""Query synthesis: gradients of J(τ) + λ·log p(τ) vs finite differences, and its behaviour."""

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.acquisition import parse_acquisition
from rqst.domains.nav.config import NavConfig
from rqst.domains.nav.env import GOOD, UNSAFE, label_state
from rqst.domains.nav.model import NavModel
from rqst.optimize import OptimConfig
from rqst.reward.ensemble import EnsembleConfig, init_ensemble, make_fitter
from rqst.synthesis import SynthesisConfig, check_lambda, make_synthesiser
from rqst.types import LabelledSet, PaddedSet

AFS = ["u", "pos", "neg", "n", "u+0.5*n"]
LAMBDAS = [0.0, 1.0, math.inf]


def synthesis_objective(model, acquisition, lam, ens, ref, class_rewards):
    """J(τ) + λ·log p(τ) exactly as `make_synthesiser` builds it (exact novelty)."""
    shooting = math.isinf(lam)
    af = acquisition.bind(ens, ref, class_rewards)

    def objective(params):
        traj = model.query_trajectory(params, model.start, shooting)
        value = af(traj.features, traj.embeds)
        if shooting or lam == 0.0:
            return value
        return value + lam * traj.log_prob

    return objective


def flat_fd_grad(f, params, eps=1e-6):
    leaves, treedef = jax.tree.flatten(params)
    sizes = [leaf.size for leaf in leaves]
    flat = np.concatenate([np.asarray(leaf, np.float64).ravel() for leaf in leaves])

    def unflatten(v):
        out, i = [], 0
        for leaf, n in zip(leaves, sizes, strict=True):
            out.append(jnp.asarray(v[i : i + n].reshape(leaf.shape), jnp.float64))
            i += n
        return jax.tree.unflatten(treedef, out)

    g = np.zeros_like(flat)
    for i in range(flat.size):
        e = np.zeros_like(flat)
        e[i] = eps
        g[i] = (float(f(unflatten(flat + e))) - float(f(unflatten(flat - e)))) / (2 * eps)
    return g, unflatten


@pytest.mark.parametrize("lam", LAMBDAS, ids=["lam0", "lam1", "shooting"])
@pytest.mark.parametrize("af_name", AFS)
def test_synthesis_gradient_matches_finite_differences(af_name, lam):
    with jax.enable_x64(True):
        # An interior start so that shooting is not stuck on the box edge; tanh members so
        # the objective is smooth; σ = 0.05 keeps λ·log p(τ) of a modest scale.
        model = NavModel(start=jnp.array([0.4, 0.6], jnp.float64), max_speed=0.05, sigma=0.05)
        cfg = EnsembleConfig(n_members=3, hidden=(8, 8), activation="tanh")
        ens = init_ensemble(2, 3, cfg, key=jax.random.key(1))
        ens = jax.tree.map(lambda x: 4.0 * x if isinstance(x, jax.Array) else x, ens)
        ref_states = jax.random.uniform(jax.random.key(2), (6, 2), jnp.float64)
        ref = PaddedSet(
            features=ref_states,
            embeds=ref_states,
            labels=jnp.zeros(6, jnp.int32),
            traj_ids=jnp.array([0, 0, 1, 1, 1, 0], jnp.int32),
            mask=jnp.array([True, True, True, True, True, False]),
        )
        rewards = jnp.array([-10.0, 0.0, 1.0], jnp.float64)
        objective = synthesis_objective(model, parse_acquisition(af_name), lam, ens, ref, rewards)
        params = model.init_query(model.start, 3, math.isinf(lam), key=jax.random.key(7))
        params = jax.tree.map(lambda x: jnp.asarray(x, jnp.float64), params)
        assert jax.tree.leaves(params)[0].dtype == jnp.float64

        auto = jax.jit(jax.grad(objective))(params)
        auto_flat = np.concatenate([np.asarray(x).ravel() for x in jax.tree.leaves(auto)])
        fd, _ = flat_fd_grad(jax.jit(objective), params)

    assert np.all(np.isfinite(auto_flat))
    assert np.max(np.abs(fd)) > 1e-6  # a zero gradient would make the check vacuous
    np.testing.assert_allclose(auto_flat, fd, rtol=1e-5, atol=1e-7 * max(1.0, np.abs(fd).max()))


def test_log_prob_term_matters_for_collocation():
    # λ = 1 changes the gradient w.r.t. the states (else the λ branch would be dead code).
    model = NavModel(start=jnp.array([0.4, 0.6]), max_speed=0.05, sigma=0.05)
    ens = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(1))
    ref = LabelledSet(
        np.zeros((1, 2), np.float32),
        np.zeros((1, 2), np.float32),
        np.ones(1, np.int32),
        np.zeros(1, np.int32),
    ).padded(4)
    rewards = jnp.array([-10.0, 0.0, 1.0])
    params = model.init_query(model.start, 2, False, key=jax.random.key(0))
    acq = parse_acquisition("u")
    g0 = jax.jit(jax.grad(synthesis_objective(model, acq, 0.0, ens, ref, rewards)))(params)
    g1 = jax.jit(jax.grad(synthesis_objective(model, acq, 1.0, ens, ref, rewards)))(params)
    assert float(jnp.max(jnp.abs(g1["states"] - g0["states"]))) > 1.0


# --- make_synthesiser on nav ---------------------------------------------------------------

NAV = NavConfig()
SMALL = SynthesisConfig(n_restarts=4, novelty_samples=0, optim=OptimConfig(max_steps=300))


def nav_model() -> NavModel:
    return NavModel(
        start=jnp.asarray(NAV.train_start, jnp.float32),
        max_speed=NAV.max_speed,
        sigma=NAV.dynamics_sigma,
    )


@functools.cache
def synthesiser(af: str, lam: float):
    return make_synthesiser(nav_model(), parse_acquisition(af), lam, SMALL)


@pytest.fixture(scope="module")
def fitted():
    """An ensemble fitted to ground-truth labels on uniform states, and its data."""
    states = np.asarray(jax.random.uniform(jax.random.key(0), (600, 2)), np.float32)
    labels = np.asarray(label_state(NAV, states), np.int32)
    data = LabelledSet(states, states, labels, np.arange(600, dtype=np.int32)).padded(600)
    cfg = EnsembleConfig(n_steps=600)
    ens = init_ensemble(2, 3, cfg, key=jax.random.key(1))
    ens, _ = make_fitter(3, cfg, cfg.n_steps)(ens, data, key=jax.random.key(2))
    return ens, data


def test_shooting_query_stays_within_max_speed_of_start(fitted):
    ens, data = fitted
    synth = make_synthesiser(nav_model(), parse_acquisition("pos"), math.inf, SMALL)
    rewards = jnp.asarray(NAV.class_rewards)
    traj, value, _, nonfinite = synth(ens, data, rewards, key=jax.random.key(0))
    states = np.asarray(traj.states)
    np.testing.assert_allclose(states[0], NAV.train_start)
    assert np.linalg.norm(states[1] - states[0]) <= NAV.max_speed + 1e-6
    # ... and it still moved (the optimiser pushed towards higher reward).
    assert np.linalg.norm(states[1] - states[0]) > 0.5 * NAV.max_speed
    assert float(nonfinite) == 0.0
    np.testing.assert_allclose(np.asarray(traj.features), states[1:])
    assert np.isfinite(float(value))


@pytest.mark.parametrize(("af", "cls"), [("pos", GOOD), ("neg", UNSAFE)])
def test_unconstrained_query_lands_where_reward_is_extreme(fitted, af, cls):
    ens, data = fitted
    rewards = jnp.asarray(NAV.class_rewards)
    synth = synthesiser(af, 0.0)
    traj, value, _, _ = synth(ens, data, rewards, key=jax.random.key(3))
    s1 = np.asarray(traj.states[1])
    assert int(label_state(NAV, s1)) == cls, s1
    grid = jnp.stack(jnp.meshgrid(jnp.linspace(0, 1, 41), jnp.linspace(0, 1, 41)), -1)
    r_grid = np.asarray(jax.vmap(lambda x: ens.reward(x, rewards))(grid.reshape(-1, 2)))
    r = float(ens.reward(jnp.asarray(s1), rewards))
    sign = 1.0 if af == "pos" else -1.0
    # Within 5% of the grid's best: the optimiser found the extreme of R̂, not just any point.
    best = sign * r_grid.max() if af == "pos" else sign * r_grid.min()
    assert sign * r >= best - 0.05 * abs(best)
    np.testing.assert_allclose(float(value), sign * r, rtol=1e-5)


def test_large_lambda_collocation_query_is_nearly_feasible(fitted):
    # λ·log p(τ) with a large λ pulls the free state s1 onto s0 + a, i.e. within max_speed
    # of s0 up to a few σ.
    ens, data = fitted
    rewards = jnp.asarray(NAV.class_rewards)
    cfg = SynthesisConfig(n_restarts=4, novelty_samples=0, optim=OptimConfig(lr=0.1))
    synth = make_synthesiser(nav_model(), parse_acquisition("pos"), 1e3, cfg)
    traj, _, _, nonfinite = synth(ens, data, rewards, key=jax.random.key(3))
    s0, s1 = np.asarray(traj.states)
    assert np.linalg.norm(s1 - s0) <= NAV.max_speed + 3 * NAV.dynamics_sigma
    assert float(nonfinite) == 0.0
    # A tiny λ barely constrains: the same AF still reaches the far-away goal.
    weak = make_synthesiser(nav_model(), parse_acquisition("pos"), 1e-4, cfg)
    s1_weak = np.asarray(weak(ens, data, rewards, key=jax.random.key(3))[0].states[1])
    assert np.linalg.norm(s1_weak - s0) > 0.2


def test_synthesiser_is_deterministic_by_key(fitted):
    ens, data = fitted
    rewards = jnp.asarray(NAV.class_rewards)
    synth = synthesiser("u+n", 0.0)
    a = synth(ens, data, rewards, key=jax.random.key(5))[0].states
    b = synth(ens, data, rewards, key=jax.random.key(5))[0].states
    c = synth(ens, data, rewards, key=jax.random.key(6))[0].states
    np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    assert not np.array_equal(np.asarray(a), np.asarray(c))


@pytest.mark.parametrize("lam", [-1.0, float("nan"), -math.inf])
def test_check_lambda_rejects(lam):
    with pytest.raises(ValueError, match="λ must be >= 0"):
        check_lambda(lam)
    with pytest.raises(ValueError, match="λ must be >= 0"):
        make_synthesiser(nav_model(), parse_acquisition("u"), lam, SMALL)


@pytest.mark.parametrize("lam", [0.0, 0.1, math.inf])
def test_check_lambda_accepts(lam):
    assert check_lambda(lam) == lam
