"""Parallel experiment workers: each pinned to its own cores with valid XLA flags, and
the same results as one process."""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rqst.backends import WORKER_XLA_FLAGS, worker_core_sets, worker_pool, worker_report
from rqst.experiments.run import run_experiment
from rqst.results import read_results
from tests.conftest import RQST_AS_FROM_A_TERMINAL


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


@pytest.mark.slow  # a system test of several processes: `make test-slow`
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


def _children(pid: int) -> list[int]:
    """Live processes whose parent is `pid` (from /proc)."""
    out = []
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            with contextlib.suppress(OSError, IndexError, ValueError):
                fields = (entry / "stat").read_text().rsplit(")", 1)[1].split()
                if int(fields[1]) == pid and fields[0] != "Z":
                    out.append(int(entry.name))
    return out


def _alive(pids: list[int]) -> list[int]:
    alive = []
    for pid in pids:
        with contextlib.suppress(OSError, IndexError):
            if (Path("/proc") / str(pid) / "stat").read_text().rsplit(")", 1)[1].split()[0] != "Z":
                alive.append(pid)
    return alive


def _wait_until(condition, timeout_s: float) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if condition():
            return True
        time.sleep(0.1)
    return condition()


# A terminal's Ctrl-C reaches the whole process group; SIGTERM (a scheduler, `kill`) the
# command alone.
_RQST = RQST_AS_FROM_A_TERMINAL


@pytest.mark.slow  # a system test of several processes: `make test-slow`
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
@pytest.mark.parametrize(("how", "code"), [("ctrl-c", 130), ("sigterm", 143)])
def test_stopping_a_collection_stops_its_workers_and_keeps_its_episodes(tmp_path, how, code):
    from rqst.domains.carracing.collect import load_episode

    out = tmp_path / "prep"
    args = ["carracing", "collect", "--preset", "smoke", "--out", str(out), "--workers", "2"]
    args += ["--collect.n-episodes", "12", "--collect.steps", "100", "--no-progress"]
    log = tmp_path / "log.txt"
    with log.open("w") as sink:
        proc = subprocess.Popen(
            [sys.executable, "-c", _RQST, *args],
            start_new_session=True,
            stdout=sink,
            stderr=subprocess.STDOUT,
        )
    try:
        assert _wait_until(lambda: any(out.glob("*/ep_*.npz")), 180), "no episode was written"
        workers = _children(proc.pid)
        assert len(workers) >= 2  # the two collecting workers (and multiprocessing's tracker)
        if how == "ctrl-c":
            os.killpg(proc.pid, signal.SIGINT)
        else:
            proc.send_signal(signal.SIGTERM)
        started = time.monotonic()
        assert proc.wait(timeout=20) == code
        assert time.monotonic() - started < 10
        assert _wait_until(lambda: not _alive(workers), 10), f"orphaned: {_alive(workers)}"
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    text = log.read_text()
    assert "nothing is lost that was stored" in text, text
    episodes = sorted(out.glob("*/ep_*.npz"))
    assert 1 <= len(episodes) < 12  # stopped early, and what was finished is kept, whole
    for path in episodes:
        load_episode(path)
    assert not list(out.glob("*/.ep_*.tmp"))  # nothing half-written left in place


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="needs /proc")
def test_workers_exit_when_their_parent_is_killed():
    script = (
        "import time; from rqst.backends import worker_pool\n"
        "with worker_pool(2) as pool:\n"
        "    jobs = [pool.submit(time.sleep, 120) for _ in range(2)]\n"
        "    while len(pool._processes) < 2 or not all(jobs[i].running() for i in range(2)):\n"
        "        time.sleep(0.01)\n"
        "    print(' '.join(str(p) for p in pool._processes), flush=True)\n"
        "    time.sleep(120)\n"
    )
    command = [sys.executable, "-c", script]
    with subprocess.Popen(command, stdout=subprocess.PIPE, text=True) as proc:
        try:
            line = proc.stdout.readline() if proc.stdout else ""
            workers = [int(p) for p in line.split()]
            assert len(workers) == 2 and not set(workers) - set(_children(proc.pid))
            proc.kill()  # no handler runs: the workers must notice by themselves
            proc.wait(timeout=10)
            assert _wait_until(lambda: not _alive(workers), 10), f"orphaned: {_alive(workers)}"
        finally:
            if proc.poll() is None:
                proc.kill()
