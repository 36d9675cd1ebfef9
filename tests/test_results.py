"""The interval over seeds every curve and table reports: the mean's t-interval, checked
for coverage at the seed counts experiments run, against the percentile bootstrap it
replaced."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from rqst.results import mean_ci


def test_mean_ci_is_the_t_interval():
    values = [0.1, 0.4, 0.5, 0.9, 0.6]
    mean, lo, hi = mean_ci(values)
    se = np.std(values, ddof=1) / np.sqrt(5)
    assert mean == pytest.approx(0.5)
    assert hi - mean == pytest.approx(mean - lo)
    assert hi - lo == pytest.approx(2 * stats.t.ppf(0.975, 4) * se)
    assert mean_ci([0.5]) == (0.5, 0.5, 0.5)
    with pytest.raises(ValueError, match="at least one"):
        mean_ci([])


def coverage(draws: np.ndarray, truth: float) -> float:
    """How often each row's interval holds the truth."""
    hits = [lo <= truth <= hi for _, lo, hi in map(mean_ci, draws)]
    return float(np.mean(hits))


def percentile_bootstrap_coverage(draws: np.ndarray, truth: float, rng) -> float:
    n = draws.shape[1]
    means = draws[:, rng.integers(0, n, (1000, n))].mean(-1)
    lo, hi = np.quantile(means, [0.025, 0.975], axis=1)
    return float(np.mean((lo <= truth) & (truth <= hi)))


@pytest.mark.parametrize("n", [3, 5, 10])
def test_the_t_interval_covers_95_percent_where_the_bootstrap_does_not(n):
    rng = np.random.default_rng(n)
    normal = rng.normal(0.0, 1.0, (3000, n))
    assert 0.935 < coverage(normal, 0.0) < 0.965
    # The percentile bootstrap the curves used before is too narrow at these n.
    assert percentile_bootstrap_coverage(normal, 0.0, rng) < {3: 0.8, 5: 0.87, 10: 0.93}[n]
    # Skewed draws: it undercovers too, but stays the better of the two.
    skewed = rng.exponential(1.0, (3000, n))
    t_cover = coverage(skewed, 1.0)
    assert t_cover > {3: 0.83, 5: 0.85, 10: 0.87}[n]
    assert t_cover > percentile_bootstrap_coverage(skewed, 1.0, rng) + 0.02
