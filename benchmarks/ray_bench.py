"""What running on Ray costs over the local process pool, job for job (`rqst.backends`).

    python benchmarks/ray_bench.py [--repeats 3]

Each repeat starts a fresh local Ray of two CPUs (and, to compare, a fresh local pool of
two processes) and times: the start, the first job on each (a worker process started,
JAX imported, one JAX computation), and one more job on a warm worker, the round trip.
Prints medians over the repeats.
"""

from __future__ import annotations

import argparse
import statistics
import time

from rqst.backends import Workers, worker_report

Row = tuple[str, float, str]


def _first_and_warm(pool: Workers) -> tuple[float, float]:
    t0 = time.perf_counter()
    for _, result in pool.each(worker_report, [0, 1]):  # one per worker
        result()
    first = time.perf_counter() - t0
    warm = []
    for i in range(10):
        t0 = time.perf_counter()
        for _, result in pool.each(worker_report, [i]):
            result()
        warm.append(time.perf_counter() - t0)
    return first, statistics.median(warm)


def ray_rows(repeats: int = 3) -> list[Row]:
    """Medians over `repeats` fresh local Rays and local pools."""
    try:
        import ray  # noqa: F401
    except ImportError:
        return []
    times: dict[str, list[float]] = {}
    for _ in range(repeats):
        t0 = time.perf_counter()
        with Workers("ray", 2) as pool:
            times.setdefault("start", []).append(time.perf_counter() - t0)
            first, warm = _first_and_warm(pool)
            times.setdefault("first", []).append(first)
            times.setdefault("warm", []).append(warm)
            t0 = time.perf_counter()
        times.setdefault("stop", []).append(time.perf_counter() - t0)
        with Workers("local", 2) as local:
            # A pool's workers start with its first job; a warm job there needs 2 items
            # (a single job runs in this process).
            t0 = time.perf_counter()
            for _, result in local.each(worker_report, [0, 1]):
                result()
            times.setdefault("local_first", []).append(time.perf_counter() - t0)
            warm_local = []
            for i in range(10):
                t0 = time.perf_counter()
                for _, result in local.each(worker_report, [i, i + 1]):
                    result()
                warm_local.append(time.perf_counter() - t0)
            times.setdefault("local_warm", []).append(statistics.median(warm_local))
    med = {k: statistics.median(v) for k, v in times.items()}
    return [
        ("ray: start a local Ray (2 CPUs)", med["start"], ""),
        ("ray: first jobs on its 2 fresh workers (start, import JAX)", med["first"], ""),
        ("ray: one job on a warm worker, round trip", med["warm"], ""),
        ("ray: shut the local Ray down", med["stop"], ""),
        ("local pool: first jobs on its 2 fresh workers", med["local_first"], ""),
        ("local pool: two jobs on warm workers, round trip", med["local_warm"], ""),
    ]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=3)
    rows = ray_rows(parser.parse_args().repeats)
    width = max((len(r[0]) for r in rows), default=10)
    for name, seconds, _ in rows:
        print(f"{name:<{width}}  {seconds * 1000:8.1f} ms")


if __name__ == "__main__":
    main()
