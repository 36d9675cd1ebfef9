"""The shared Adam core: optimum, best iterate, NaN handling, tolerance stop, restarts."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rqst.optimize import OptimConfig, maximize, maximize_restarts

TARGET = jnp.array([0.3, -1.2, 2.0])


def quadratic(p):
    return -jnp.sum((p["x"] - TARGET) ** 2) + 5.0


def test_maximize_reaches_optimum_of_concave_quadratic():
    cfg = OptimConfig(lr=0.05, max_steps=3000, tol=1e-9, patience=200)
    res = jax.jit(lambda p: maximize(quadratic, p, cfg))({"x": jnp.zeros(3)})
    np.testing.assert_allclose(np.asarray(res.params["x"]), np.asarray(TARGET), atol=2e-3)
    np.testing.assert_allclose(float(res.value), 5.0, atol=1e-4)
    np.testing.assert_allclose(float(res.value), float(quadratic(res.params)), rtol=1e-6)
    assert float(res.nonfinite) == 0.0


def test_maximize_keeps_best_iterate_when_objective_gets_worse():
    # f rises with slope 1 up to x = 1, then drops to -100 and is flat: Adam's momentum
    # carries the iterate past the cliff, so only best-iterate tracking returns x <= 1.
    def cliff(x):
        return jnp.where(x <= 1.0, x, -100.0)

    cfg = OptimConfig(lr=0.25, max_steps=40, tol=1e-6, patience=40)
    res = maximize(cliff, jnp.asarray(0.0), cfg)
    assert float(res.params) <= 1.0
    assert float(res.value) >= 0.7
    np.testing.assert_allclose(float(res.value), float(cliff(res.params)))
    assert float(res.nonfinite) == 0.0


def test_maximize_skips_nonfinite_steps_and_flags_them():
    # A NaN band across the path from 0 to the optimum at 3.
    def banded(x):
        f = -((x - 3.0) ** 2)
        return jnp.where((x > 1.0) & (x < 1.3), jnp.nan, f)

    cfg = OptimConfig(lr=0.1, max_steps=400, tol=1e-6, patience=400)
    res = maximize(banded, jnp.asarray(0.0), cfg)
    assert float(res.nonfinite) == 1.0
    assert bool(jnp.isfinite(res.value))
    assert not 1.0 < float(res.params) < 1.3
    np.testing.assert_allclose(float(res.value), float(banded(res.params)))
    # The best iterate beats the best point before the band.
    assert float(res.value) > float(banded(jnp.asarray(1.0)))


def test_maximize_nan_gradient_is_flagged_and_never_best():
    # Finite value but a NaN gradient (sqrt at 0): the start point. The result stays finite.
    def f(x):
        return -jnp.sqrt(jnp.sum(x**2)) + 0.0 * jnp.sum(x)

    res = maximize(f, jnp.zeros(2), OptimConfig(lr=0.1, max_steps=20, patience=20))
    assert float(res.nonfinite) == 1.0
    assert bool(jnp.all(jnp.isfinite(res.params)))


def test_tolerance_stop_takes_fewer_than_max_steps():
    cfg = OptimConfig(lr=0.05, max_steps=5000, tol=1e-3, patience=10)
    res = maximize(quadratic, {"x": jnp.zeros(3)}, cfg)
    assert int(res.n_steps) < 1000
    assert float(res.value) > 4.9


def test_patience_counts_steps_without_improvement_exactly():
    # A constant objective improves only on the first step (from -inf).
    res = maximize(lambda x: jnp.sum(0.0 * x), jnp.zeros(2), OptimConfig(patience=7))
    assert int(res.n_steps) == 8


def test_max_steps_caps_the_run():
    res = maximize(quadratic, {"x": jnp.zeros(3)}, OptimConfig(lr=1e-4, max_steps=13))
    assert int(res.n_steps) == 13


def multimodal(x):
    # Local maxima near x = 0 (value 1) and x ≈ ±2.09 (value ≈ 0.56).
    return jnp.cos(3.0 * x[0]) - 0.1 * x[0] ** 2


def test_maximize_restarts_picks_best_start():
    cfg = OptimConfig(lr=0.05, max_steps=500, tol=1e-7, patience=50)
    starts = jnp.array([[-2.1], [2.0], [0.15], [4.2]])
    singles = [float(maximize(multimodal, s, cfg).value) for s in starts]
    assert max(singles) - sorted(singles)[-2] > 0.3  # only one start finds the global max
    res = maximize_restarts(multimodal, starts, cfg)
    np.testing.assert_allclose(float(res.value), max(singles), rtol=1e-5)
    assert abs(float(res.params[0])) < 0.05
    np.testing.assert_allclose(float(res.value), 1.0, atol=1e-3)


@pytest.mark.parametrize("kwargs", [{"lr": 0.0}, {"lr": -1.0}, {"max_steps": 0}, {"patience": 0}])
def test_optim_config_rejects_bad_values(kwargs):
    with pytest.raises(ValueError, match="OptimConfig"):
        OptimConfig(**kwargs)


def test_maximize_works_in_float64():
    with jax.enable_x64(True):
        res = maximize(lambda x: -jnp.sum((x - 1.0) ** 2), jnp.zeros(2, jnp.float64), OptimConfig())
        assert res.value.dtype == jnp.float64
        np.testing.assert_allclose(np.asarray(res.params), 1.0, atol=1e-3)


def test_refine_best_starts_from_the_best_candidates_and_always_the_warm_start():
    from rqst.optimize import refine_best

    def objective(x):
        return -jnp.sum((x - 2.0) ** 2)

    candidates = jnp.array([[10.0], [1.5], [jnp.nan], [-4.0], [2.7]])
    config = OptimConfig(lr=0.1, max_steps=1, patience=1)
    # One Adam step (0.1) from the two best, 1.5 and 2.7 (never the NaN one): 1.6 wins.
    result = refine_best(objective, candidates, 2, None, config)
    assert float(result.params[0]) == pytest.approx(1.6, abs=1e-3)
    # With one start, the warm start takes its place however badly it scores.
    result = refine_best(objective, candidates, 1, jnp.array([50.0]), config)
    assert float(result.params[0]) == pytest.approx(49.9, abs=1e-3)
