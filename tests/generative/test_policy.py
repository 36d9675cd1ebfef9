"""The behaviour prior: a fit recovers a known policy, resumes after a kill, and its
figures are what they say."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import rqst.generative.policy as policy_module
from rqst.generative.policy import PolicyConfig, evaluate_policy, fit_policy

LOW, HIGH = np.array([-10.0, -10.0]), np.array([10.0, 10.0])


def linear_gaussian(n: int, seed: int = 0):
    rng = np.random.default_rng(seed)
    x = rng.normal(size=(n, 5)).astype(np.float32)
    w = np.array([[0.5, -0.2], [0.0, 0.4], [-0.3, 0.1], [0.2, 0.0], [0.1, 0.3]])
    sigma = np.array([0.1, 0.3])
    a = (x @ w + 0.2 + sigma * rng.normal(size=(n, 2))).astype(np.float32)
    return x, a, w, sigma


def test_a_fit_on_a_linear_gaussian_policy_recovers_it():
    x, a, w, sigma = linear_gaussian(3000)
    config = PolicyConfig(width=32, n_steps=1500, n_components=1)
    prior, history = fit_policy(x, a, LOW, HIGH, config)
    assert history["nll"][-100:].mean() < history["nll"][:10].mean() - 1.0
    tx, ta, _, _ = linear_gaussian(500, seed=1)
    dists = jax.vmap(prior)(jnp.asarray(tx))
    mean = np.asarray(dists.mean[:, 0])
    error = np.abs(mean - (tx @ w + 0.2))
    assert error.mean() < 0.05 and np.quantile(error, 0.95) < 0.12, error.mean()
    std = np.exp(np.asarray(dists.log_std[:, 0]))
    np.testing.assert_allclose(np.median(std, axis=0), sigma, rtol=0.25)
    # Its held-out NLL is near the true policy's (Σ_j log σ_j √(2πe)).
    true_nll = float(np.sum(np.log(sigma * np.sqrt(2 * np.pi * np.e))))
    held = evaluate_policy(prior, tx, ta)
    assert abs(held["nll"] - true_nll) < 0.15, (held["nll"], true_nll)
    np.testing.assert_allclose(held["action_mae"], sigma * np.sqrt(2 / np.pi), rtol=0.3)


def test_a_mixture_policy_finds_two_modes():
    rng = np.random.default_rng(0)
    x = rng.normal(size=(2000, 3)).astype(np.float32)
    side = np.where(rng.uniform(size=2000) < 0.5, -1.0, 1.0)
    a = (side[:, None] * 0.8 + 0.05 * rng.normal(size=(2000, 1))).astype(np.float32)
    lo, hi = np.array([-1.0]), np.array([1.0])
    one, _ = fit_policy(x, a, lo, hi, PolicyConfig(width=32, n_steps=800, n_components=1))
    two, _ = fit_policy(x, a, lo, hi, PolicyConfig(width=32, n_steps=800, n_components=2))
    assert evaluate_policy(two, x, a)["nll"] < evaluate_policy(one, x, a)["nll"] - 1.0
    modes = np.sort(np.asarray(two(jnp.asarray(x[0])).mean[:, 0]))
    np.testing.assert_allclose(modes, [-0.8, 0.8], atol=0.1)


def test_a_killed_fit_resumes_to_the_same_prior(tmp_path, monkeypatch):
    x, a, _, _ = linear_gaussian(500)
    config = PolicyConfig(width=16, n_steps=60, steps_per_chunk=20, batch_size=32)
    whole, whole_history = fit_policy(x, a, LOW, HIGH, config)
    state = tmp_path / "state.eqx"
    real_chunk, calls = policy_module._train_chunk, []

    def dies_on_the_second_chunk(*args, **kwargs):
        calls.append(1)
        if len(calls) == 2:
            raise KeyboardInterrupt
        return real_chunk(*args, **kwargs)

    monkeypatch.setattr(policy_module, "_train_chunk", dies_on_the_second_chunk)
    with pytest.raises(KeyboardInterrupt):
        fit_policy(x, a, LOW, HIGH, config, checkpoint=state)
    monkeypatch.setattr(policy_module, "_train_chunk", real_chunk)
    assert state.exists()
    resumed, history = fit_policy(x, a, LOW, HIGH, config, checkpoint=state)
    assert not state.exists()  # cleared once the fit is done
    for p, q in zip(jax.tree.leaves(resumed), jax.tree.leaves(whole), strict=True):
        np.testing.assert_array_equal(np.asarray(p), np.asarray(q))
    np.testing.assert_array_equal(history["nll"], whole_history["nll"])


def test_sampled_actions_follow_the_component_and_scale():
    x, a, _, _ = linear_gaussian(500)
    prior, _ = fit_policy(x, a, LOW, HIGH, PolicyConfig(width=16, n_steps=50, n_components=1))
    d = prior(jnp.asarray(x[0]))
    np.testing.assert_allclose(d.action(0.3, jnp.zeros(2), 1.0), d.mean[0])
    step = d.action(0.3, jnp.ones(2), 2.0) - d.mean[0]
    np.testing.assert_allclose(step, 2.0 * jnp.exp(d.log_std[0]), rtol=1e-6)
    np.testing.assert_allclose(prior.clip(jnp.array([20.0, -20.0])), [10.0, -10.0])


def test_bad_settings_and_data_are_refused():
    with pytest.raises(ValueError, match="n_components"):
        PolicyConfig(n_components=0)
    with pytest.raises(ValueError, match="min_std"):
        PolicyConfig(min_std=0.0)
    with pytest.raises(ValueError, match="as many states as actions"):
        fit_policy(np.zeros((3, 2)), np.zeros((2, 2)), LOW, HIGH, PolicyConfig())
