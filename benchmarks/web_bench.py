"""The browser labelling app's waits: a 50-label session through its HTTP API, with the
domain's simulated labeller as the person (answering 1 s after each query is shown; for a
session of comparisons, 50 pairs answered by the simulated comparer),
timing each label from its POST until the page's next query is ready (`/api/state` shows
it and its image is drawn). As the page does, the model's view is fetched beside it after
each refit. Default configs (evaluations included). Median and worst, per domain.

    python benchmarks/web_bench.py [--smoke]

`--smoke`: 4-label sessions answered at once, on the tiny configs of `run.py --smoke` (a
check that it runs, not a timing). `--carracing DIR`: also Car Racing's sessions, 16
label queries and 16 comparisons, on the world model prepared in DIR (about 25 minutes
on a 2-core CPU, most of it the two evaluations each run makes).
"""

from __future__ import annotations

import argparse
import statistics
import sys
import tempfile
import threading
import time
from dataclasses import replace
from pathlib import Path

import httpx


def session(config, n_labels: int = 50, think_s: float = 1.0) -> tuple[list[float], float]:
    """Runs `config` with a WebUser answered over HTTP, `think_s` seconds after each query
    is shown (a person looks before answering); returns the waits and the time to the first
    query."""
    from rqst.loop import SimulatedUser
    from rqst.runner import build_domain, execute
    from rqst.users.web import View, WebUser

    domain = build_domain(config)
    user = WebUser(View.of(domain), browser=False, say=lambda line: None)
    t_start = time.perf_counter()
    runner = threading.Thread(
        target=execute, args=(config,), kwargs={"domain": domain, "user": user}
    )
    runner.start()
    waits: list[float] = []
    first = float("nan")
    base = user.url.split("/?")[0]
    with httpx.Client(base_url=base, params={"token": user.token}, timeout=120) as c:
        posted_at = None
        model_shown = None
        while True:
            try:
                s = c.get("/api/state").json()
            except httpx.TransportError:
                break
            pending = user.desk.current()
            if s["finished"]:
                break
            if s["query"] is None or pending is None or pending.id != s["query"]["id"]:
                time.sleep(0.002)
                continue
            drawing = None
            if s["model"] is not None and s["model"] != model_shown:
                model_shown = s["model"]  # the page fetches the model's view alongside
                drawing = threading.Thread(target=c.get, args=("/api/model.png",))
                drawing.start()
            pair = s["query"].get("pair")
            if pair is None:
                c.get(f"/api/query/{pending.id}/0.png")  # the page draws it
            elif c.get(f"/api/pair/{pending.id}.png").status_code == 404:  # two clips
                for side in "ab":
                    for t in range(pair["steps"]):
                        c.get(f"/api/pair/{pending.id}/{side}/{t}.png")
            now = time.perf_counter()
            if posted_at is None:
                first = now - t_start
            else:
                waits.append(now - posted_at)
            if pair is None:
                route = "/api/label"
                body = {"query": pending.id, "labels": domain.true_labels(pending.query).tolist()}
            else:
                route = "/api/compare"
                answer = SimulatedUser(domain).compare([pending.query])[0]
                body = {"query": pending.id, "answer": answer}
            time.sleep(think_s)
            if drawing is not None:
                drawing.join()
            posted_at = time.perf_counter()
            r = c.post(route, json=body)
            assert r.status_code == 200, r.text
    runner.join()
    return waits[: n_labels - 1], first


def rows(smoke: bool = False) -> list[tuple[str, float, str]]:
    from rqst.domains.mnist.run import MnistRunConfig
    from rqst.domains.nav.run import NavRunConfig

    n_labels, think_s = (4, 0.0) if smoke else (50, 1.0)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        kinds = (("nav", NavRunConfig, "labels"), ("mnist", MnistRunConfig, "labels"),
                 ("nav comparisons", NavRunConfig, "comparisons"))  # fmt: skip
        for name, cls, feedback in kinds:
            config = cls(run_dir=Path(tmp) / name.replace(" ", "-"), progress=False)
            config = replace(config, loop=replace(config.loop, budget=n_labels))
            config = replace(config, method=replace(config.method, feedback=feedback))
            if smoke:
                config = _smoke(config)
            out += _rows(name, *session(config, n_labels, think_s))
    return out


def _rows(name: str, waits: list[float], first: float) -> list[tuple[str, float, str]]:
    return [
        (f"{name} web: first query ready after start", first, ""),
        (f"{name} web: label → next query, median of {len(waits)}",
         statistics.median(waits), "≤ 0.3 s"),
        (f"{name} web: label → next query, worst", max(waits), "≤ 1 s"),
    ]  # fmt: skip


def carracing_rows(prepared: Path, n_answers: int = 16) -> list[tuple[str, float, str]]:
    """Car Racing's sessions (labels, then comparisons; `n_answers` each) on the world
    model prepared in `prepared`, default configs but one evaluation, at the end."""
    from rqst.domains.carracing.config import CarRacingConfig
    from rqst.domains.carracing.run import CarRacingRunConfig

    world = CarRacingConfig(prepared=prepared, prepare_missing=False)
    out = []
    with tempfile.TemporaryDirectory() as tmp:
        for feedback in ("labels", "comparisons"):
            name = "carracing" if feedback == "labels" else "carracing comparisons"
            config = CarRacingRunConfig(
                run_dir=Path(tmp) / feedback, progress=False, carracing=world
            )
            per_answer = config.loop.synthesis.length if feedback == "labels" else 1
            budget = n_answers * per_answer  # a label query is `length` labels, a pair one
            loop = replace(config.loop, budget=budget, eval_every=budget)
            config = replace(config, loop=loop, method=replace(config.method, feedback=feedback))
            out += _rows(name, *session(config, n_answers, think_s=1.0))
    return out


def _smoke(config):
    """`config` at `run.py --smoke`'s sizes (the loop's budget kept)."""
    from mnist_bench import SMOKE_VAE, smoke_loop
    from rqst.domains.nav.run import NavRunConfig
    from run import SMOKE_NAV

    if isinstance(config, NavRunConfig):
        loop = replace(SMOKE_NAV.loop, budget=config.loop.budget)
        return replace(config, loop=loop, nav=SMOKE_NAV.nav, evaluation=SMOKE_NAV.evaluation)
    loop = smoke_loop(budget=config.loop.budget, eval_every=config.loop.eval_every)
    return replace(config, loop=loop, mnist=replace(config.mnist, vae=SMOKE_VAE))


def main(argv: list[str] | None = None) -> int:
    from run import Rows, table

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--smoke", action="store_true", help="4-label sessions, tiny configs")
    parser.add_argument(
        "--carracing",
        type=Path,
        metavar="DIR",
        help="also time Car Racing (labels and comparisons, 16 answers each) on the world "
        "model prepared in DIR (`rqst carracing prepare --out DIR`)",
    )
    args = parser.parse_args(argv)
    measured = Rows()
    measured.extend(rows(args.smoke))
    if args.carracing is not None:
        measured.extend(carracing_rows(args.carracing))
    table(measured)
    return 0


if __name__ == "__main__":
    sys.exit(main())
