"""How often each interval over seeds holds the true mean, at the seed counts experiments
run: Student's t-interval (what every curve and table reports, `rqst.results.mean_ci`),
the percentile bootstrap (what they reported before) and scipy's BCa bootstrap.

    python benchmarks/interval_coverage.py [--reps 2000] [--resamples 999] [--smoke]

Draws `--reps` samples of n = 3, 5 and 10 from a normal, an exponential and a lognormal
(σ = 1) distribution and prints, for each, the fraction of 95% intervals that cover the
distribution's mean (near 0.95 is right; below is too narrow). `--smoke`: 20 samples of 19
resamples (a check that it runs; the fractions mean nothing).
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
from scipy import stats

from rqst.results import mean_ci

DISTRIBUTIONS = {
    "normal": (lambda rng, shape: rng.normal(0.0, 1.0, shape), 0.0),
    "exponential": (lambda rng, shape: rng.exponential(1.0, shape), 1.0),
    "lognormal": (lambda rng, shape: rng.lognormal(0.0, 1.0, shape), float(np.exp(0.5))),
}


def covered(lo: np.ndarray, hi: np.ndarray, truth: float) -> float:
    return float(np.mean((lo <= truth) & (truth <= hi)))


def coverage_row(draws: np.ndarray, truth: float, resamples: int, rng) -> dict[str, float]:
    """Coverage of the three intervals over the rows of `draws` [reps, n]."""
    t = np.array([mean_ci(row)[1:] for row in draws])
    n = draws.shape[1]
    means = draws[:, rng.integers(0, n, (resamples, n))].mean(-1)
    pct = np.quantile(means, [0.025, 0.975], axis=1)
    bca = stats.bootstrap(
        (draws,), np.mean, axis=-1, vectorized=True, method="BCa", n_resamples=resamples, rng=rng
    ).confidence_interval
    return {
        "t": covered(t[:, 0], t[:, 1], truth),
        "percentile bootstrap": covered(pct[0], pct[1], truth),
        "BCa bootstrap": covered(np.asarray(bca.low), np.asarray(bca.high), truth),
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--reps", type=int, default=2000)
    parser.add_argument("--resamples", type=int, default=999)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--smoke", action="store_true", help="the smallest sizes")
    args = parser.parse_args(argv)
    if args.smoke:  # smoke sizes unless given
        parser.set_defaults(reps=20, resamples=19)
        args = parser.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    print(f"coverage of 95% intervals for the mean, {args.reps} samples each")
    print("| draws | n | t-interval | percentile bootstrap | BCa bootstrap |")
    print("|---|---|---|---|---|")
    for name, (draw, truth) in DISTRIBUTIONS.items():
        for n in (3, 5, 10):
            with np.errstate(all="ignore"):
                row = coverage_row(draw(rng, (args.reps, n)), truth, args.resamples, rng)
            print(f"| {name} | {n} | " + " | ".join(f"{v:.3f}" for v in row.values()) + " |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
