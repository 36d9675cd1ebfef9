"""Parallel experiment workers: each pinned to its own cores with valid XLA flags, and
the same results as one process."""

from __future__ import annotations

import os

import pytest

from rqst.backends import WORKER_XLA_FLAGS, worker_core_sets, worker_pool, worker_report
from rqst.experiments.run import run_experiment
from rqst.results import read_results


def test_core_sets_are_disjoint_shares():
    assert worker_core_sets(2, [0, 1, 2, 3]) == [[0, 1], [2, 3]]
    assert worker_core_sets(3, [0, 1, 2, 3]) == [[0], [1], [2]]
    assert worker_core_sets(4, [0, 1]) == [[0], [1], [0], [1]]
    assert worker_core_sets(1, [4, 5]) == [[4, 5]]


@pytest.mark.skipif(not hasattr(os, "sched_getaffinity"), reason="no CPU affinity here")
def test_workers_run_pinned_with_valid_xla_flags():
    cores = sorted(os.sched_getaffinity(0))
    flags = os.environ.get("XLA_FLAGS")
    with worker_pool(2) as pool:
        reports = list(pool.map(worker_report, range(4)))
    share = max(1, len(cores) // 2)
    for report in reports:
        assert len(report["cores"]) == share, reports
        assert set(report["cores"]) <= set(cores)
        assert WORKER_XLA_FLAGS in report["xla_flags"]
        assert report["jax_sum"] == 4.0  # XLA started: every flag is one it knows
    assert os.environ.get("XLA_FLAGS") == flags
    assert sorted(os.sched_getaffinity(0)) == cores  # the parent is left as it was


def test_two_workers_give_the_results_of_one_and_share_compiled_programs(nav_q5, tmp_path):
    _, base, _, one_worker = nav_q5
    out = tmp_path / "w2"
    run_experiment("nav-q5", seeds=1, out=out, workers=2, base=base)  # seed 0 of each
    kept = [
        [r for r in rows if not r["metric"].startswith("time/") and r["seed"] == 0]
        for rows in (one_worker, read_results(out / "results.csv"))
    ]
    assert kept[0] == kept[1] and len(kept[0]) > 0
    # The workers shared a compilation cache: the second run of a program loads it.
    assert any((out / "runs" / ".xla-cache").iterdir())
