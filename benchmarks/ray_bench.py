"""What running on Ray costs over the local process pool, job for job (`rqst.backends`).

    python benchmarks/ray_bench.py [--repeats 3] [--smoke]

Each repeat starts a fresh local Ray of two CPUs and, to compare, a fresh local pool of
two processes, and times on each: the start, the first two jobs (a worker process
started, JAX imported, one JAX computation each), two more jobs on the warm workers (the
round trip), and the stop. Prints medians over the repeats. `--smoke`: one repeat, one warm
round trip (a check that it runs, not a timing).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time

from rqst.backends import Workers, worker_report

Row = tuple[str, float, str]


def _first_and_warm(pool: Workers, warm: int = 10) -> tuple[float, float]:
    """The time of the first two jobs (one per fresh worker) and the median round trip of
    two more on the warm workers, over `warm` round trips (two jobs, as one job alone runs
    in this process locally)."""

    def two(i: int) -> float:
        t0 = time.perf_counter()
        for _, result in pool.each(worker_report, [i, i + 1]):
            result()
        return time.perf_counter() - t0

    return two(0), statistics.median(two(i) for i in range(warm))


def ray_rows(repeats: int = 3, warm: int = 10) -> list[Row]:
    """Medians over `repeats` fresh local Rays and local pools of 2 workers (`warm`: round
    trips on the warm workers in each)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return []
    times: dict[str, list[float]] = {}
    for _ in range(repeats):
        for backend in ("ray", "local"):
            t0 = time.perf_counter()
            with Workers(backend, 2) as pool:
                times.setdefault(f"{backend} start", []).append(time.perf_counter() - t0)
                first, trip = _first_and_warm(pool, warm)
                times.setdefault(f"{backend} first", []).append(first)
                times.setdefault(f"{backend} warm", []).append(trip)
                t0 = time.perf_counter()
            times.setdefault(f"{backend} stop", []).append(time.perf_counter() - t0)
    med = {k: statistics.median(v) for k, v in times.items()}
    return [
        (f"{where}: {what}", med[f"{backend} {key}"], "")
        for backend, where in (("ray", "ray (local, 2 CPUs)"), ("local", "local pool (2)"))
        for key, what in (
            ("start", "start"),
            ("first", "first 2 jobs, on fresh workers (process start, import JAX)"),
            ("warm", "2 jobs on warm workers, round trip"),
            ("stop", "stop"),
        )
    ]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--warm", type=int, default=10, help="round trips on warm workers")
    parser.add_argument("--smoke", action="store_true", help="one repeat, one round trip")
    args = parser.parse_args(argv)
    if args.smoke:  # smoke sizes unless given
        parser.set_defaults(repeats=1, warm=1)
        args = parser.parse_args(argv)
    rows = ray_rows(args.repeats, args.warm)
    width = max((len(r[0]) for r in rows), default=10)
    for name, seconds, _ in rows:
        print(f"{name:<{width}}  {seconds * 1000:8.1f} ms")
    return 0


if __name__ == "__main__":
    sys.exit(main())
