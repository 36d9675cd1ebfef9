"""The gym domain's dynamics ensemble: its density by hand, its soft bounds, and a fit
that recovers a known linear system."""

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.stats import norm

from rqst.domains.gym.config import DynamicsConfig
from rqst.domains.gym.model import (
    Stats,
    fit_dynamics,
    held_out_metrics,
    init_dynamics,
    make_model,
    soft_bound,
)


def _swish(x):
    return x / (1.0 + np.exp(-x))


def _softplus(x):
    return np.log1p(np.exp(x))


def _member_forward(model, e, x):
    """Member e's MLP in numpy (swish hidden layers, linear output)."""
    layers = model.members.layers
    h = x
    for i, layer in enumerate(layers):
        h = np.asarray(layer.weight[e]) @ h + np.asarray(layer.bias[e])
        if i < len(layers) - 1:
            h = _swish(h)
    return h


def test_log_prob_is_the_equal_mixture_of_the_members_gaussians_by_hand():
    rng = np.random.default_rng(0)
    obs, act = rng.normal(size=(50, 2)), rng.normal(size=(50, 1))
    nxt = obs + 0.1 * rng.normal(size=(50, 2))
    stats = Stats.of(obs, act, nxt)
    config = DynamicsConfig(n_members=3, hidden=(8, 8), min_log_var=-4.0, max_log_var=0.5)
    model = init_dynamics(config, 2, 1, stats, key=jax.random.key(1))
    s, a, s1 = obs[0].astype(np.float32), act[0].astype(np.float32), nxt[0].astype(np.float32)

    x = (np.concatenate([s, a]) - stats.in_mean) / stats.in_std
    densities = []
    for e in range(3):
        out = _member_forward(model, e, x)
        mu, raw = out[:2], out[2:]
        lv = 0.5 - _softplus(0.5 - raw)
        lv = -4.0 + _softplus(lv + 4.0)
        mean = s + stats.out_mean + mu * stats.out_std
        sd = np.sqrt(np.exp(lv)) * stats.out_std
        densities.append(np.prod(norm.pdf(s1, mean, sd)))
    expected = np.log(np.mean(densities))

    got, means, mean = _density(model, jnp.asarray(s), jnp.asarray(a), jnp.asarray(s1))
    np.testing.assert_allclose(float(got), expected, rtol=1e-4, atol=1e-4)
    np.testing.assert_allclose(np.asarray(mean), np.asarray(means).mean(0), rtol=1e-6)


@eqx.filter_jit
def _density(model, s, a, s1):
    return model.log_prob(s, a, s1), model.predict(s, a)[0], model.mean_next(s, a)


def test_soft_bound_keeps_log_variance_inside_its_bounds():
    x = jnp.asarray([-1e3, -5.0, 0.0, 5.0, 1e3])
    y = np.asarray(soft_bound(x, -3.0, 1.0))
    # Soft, as in PETS: the upper bound is exceeded by at most softplus's excess there.
    assert np.all(y >= -3.0) and np.all(y <= 1.0 + np.log1p(np.exp(-4.0)))
    assert np.all(np.diff(y) >= 0)
    np.testing.assert_allclose(float(soft_bound(jnp.asarray(-1.0), -3.0, 1.0)), -1.0, atol=0.2)


@pytest.mark.slow  # a fit: its compile is seconds
def test_fit_recovers_a_linear_system_on_a_tiny_budget():
    rng = np.random.default_rng(0)
    A = np.array([[0.9, 0.2], [-0.3, 0.8]])
    B = np.array([[0.5], [-0.4]])
    sigma = 0.01

    def draw(n):
        s = rng.uniform(-1, 1, size=(n, 2))
        a = rng.uniform(-1, 1, size=(n, 1))
        s1 = s @ A.T + a @ B.T + sigma * rng.normal(size=(n, 2))
        return s.astype(np.float32), a.astype(np.float32), s1.astype(np.float32)

    train, test = draw(2000), draw(500)
    config = DynamicsConfig(n_members=2, hidden=(32, 32), lr=3e-3, batch_size=128)
    model = init_dynamics(config, 2, 1, Stats.of(*train), key=jax.random.key(0))
    before = held_out_metrics(model, *map(jnp.asarray, test))
    fitted, losses = fit_dynamics(model, *train, config, 300, key=jax.random.key(1))
    after = {k: float(v) for k, v in held_out_metrics(fitted, *map(jnp.asarray, test)).items()}
    # Normalised MSE: the best constant change scores 1; the fit must be far below it.
    assert after["mse"] < 0.05 * after["mse_mean_change"], after
    assert after["mse"] < 0.05 * after["mse_copy"], after
    assert after["nll"] < float(before["nll"]) - 1.0
    assert float(losses[-20:].mean()) < float(losses[:20].mean())

    gym_model = make_model(fitted, *train, np.array([-1.0]), np.array([1.0]))
    feats = jax.vmap(gym_model.features)(*map(jnp.asarray, test))
    for got, want in zip(gym_model.decode(np.asarray(feats)), test, strict=True):
        np.testing.assert_allclose(got, want, atol=1e-4)
    assert np.all(np.asarray(gym_model.action_from_free(jnp.asarray([50.0]))) <= 1.0)
    box = gym_model.state_from_free(jnp.asarray([-50.0, 50.0]))
    np.testing.assert_allclose(np.asarray(box), [gym_model.obs_low[0], gym_model.obs_high[1]])
