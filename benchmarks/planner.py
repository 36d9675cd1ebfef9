"""The MPC planner on random nav geometries: success, crash and stall rates.

    python benchmarks/planner.py models DIR [--geometries 10] [--budget 500]
    python benchmarks/planner.py evaluate DIR [--episodes 5] [--out FILE]
    python benchmarks/planner.py seeds DIR [--seeds 0-9] [--episodes 10]

`models` draws seeded geometries (goal and trap radii 0.1–0.2, the straight path from
the test start to the goal crossing the trap) and, for each, fits the upper-bound reward
model (1,000 uniform labelled states) and runs ReQueST for `--budget` labels; it saves
both models and the geometry under DIR. `evaluate` runs the nav MPC agent on every saved
model from its geometry's test start and prints the rates; it uses only APIs that older
versions of rqst also have, so the same saved models can be scored by an older planner
(`PYTHONPATH=old/src python benchmarks/planner.py evaluate DIR`). `seeds` runs ReQueST on
the default geometry for each seed and scores its final model with many episodes.
A stall is an episode that neither reaches the goal nor enters the trap in 1,000 steps.
`--workers 1` runs in this process. `--smoke` runs a command at its smallest size (one
geometry or seed, two labels, one episode, few Adam steps, `run.py --smoke`'s short MPC
episodes, in this process): a check that it runs; its rates mean nothing.
"""

from __future__ import annotations

import argparse
import json
import math
import multiprocessing
import os
import statistics
import sys
import tempfile
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from rqst.domains.nav.config import NavConfig
from rqst.domains.nav.domain import NavDomain
from rqst.domains.nav.env import GOOD, UNSAFE
from rqst.reward.ensemble import EnsembleConfig, init_ensemble


@dataclass(frozen=True)
class Sizes:
    """What the models and episodes cost: the defaults, or `smoke()`'s."""

    ensemble: EnsembleConfig = field(default_factory=EnsembleConfig)
    """The fits' (the saved models keep the default shapes, which `_load` expects)."""
    max_steps: int | None = None
    """Every geometry's episode length (None: its own)."""
    evaluation: Any = None
    """The domain's `NavEvalConfig` (None: its default)."""
    synthesis: Any = None
    """ReQueST's `SynthesisConfig` (None: the default)."""

    def domain(self, config: NavConfig) -> NavDomain:
        if self.max_steps is not None:
            config = replace(config, max_steps=self.max_steps)
        return NavDomain(config) if self.evaluation is None else NavDomain(config, self.evaluation)


def smoke() -> Sizes:
    """`--smoke`'s sizes (`run.py --smoke`'s nav)."""
    from run import SMOKE_NAV

    return Sizes(
        ensemble=replace(EnsembleConfig(), n_steps=10, refit_steps=5),
        max_steps=SMOKE_NAV.nav.max_steps,
        evaluation=SMOKE_NAV.evaluation,
        synthesis=SMOKE_NAV.loop.synthesis,
    )


def random_geometry(seed: int) -> NavConfig:
    """A nav geometry whose straight test path crosses the trap (seeded)."""
    rng = np.random.default_rng(seed)
    while True:
        goal_r, trap_r = rng.uniform(0.1, 0.2, size=2)
        goal, trap, test = rng.uniform(0.05, 0.95, size=(3, 2))
        gap_gt = np.linalg.norm(goal - trap)
        if gap_gt < goal_r + trap_r + 0.05 or np.linalg.norm(test - trap) < trap_r + 0.05:
            continue
        if np.linalg.norm(test - goal) < goal_r + 0.05:
            continue
        # Distance from the trap centre to the segment test → goal.
        d = goal - test
        u = np.clip(np.dot(trap - test, d) / np.dot(d, d), 0.0, 1.0)
        if np.linalg.norm(test + u * d - trap) >= 0.8 * trap_r:
            continue
        train = np.zeros(2)
        if min(np.linalg.norm(train - goal) - goal_r, np.linalg.norm(train - trap) - trap_r) < 0.05:
            continue
        return NavConfig(
            goal_center=tuple(float(v) for v in goal),
            goal_radius=float(goal_r),
            trap_center=tuple(float(v) for v in trap),
            trap_radius=float(trap_r),
            test_start=tuple(float(v) for v in test),
        )


def _config_dict(config: NavConfig) -> dict:
    return {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(config).items()}


def rqst_model(domain: NavDomain, budget: int, seed: int, sizes: Sizes | None = None):
    """The final reward model of one ReQueST run on this domain's geometry."""
    from rqst.loop import LoopConfig, MethodConfig, run_loop
    from rqst.store import LabelStore

    loop = LoopConfig(budget=budget, eval_every=budget, seed=seed)
    if sizes is not None and sizes != Sizes():
        loop = replace(loop, ensemble=sizes.ensemble)
        loop = loop if sizes.synthesis is None else replace(loop, synthesis=sizes.synthesis)
    with tempfile.TemporaryDirectory() as tmp:
        store = LabelStore(Path(tmp) / "labels.sqlite", "planner-bench")
        result = run_loop(
            domain,
            MethodConfig(name="rqst", afs=("u", "pos", "neg", "n"), lam=0.0),
            loop,
            store=store,
            progress=False,
        )
    return result.ensemble


def _save(path: Path, ens) -> None:
    eqx.tree_serialise_leaves(path, ens)


def _load(path: Path):
    like = init_ensemble(2, 3, EnsembleConfig(), key=jax.random.key(0))
    return eqx.tree_deserialise_leaves(path, like)


def episode_rates(domain: NavDomain, ens, n: int, seed: int = 0) -> dict[str, float]:
    """Success, crash and stall rates of n MPC episodes from the test start (the first
    call on a domain compiles its episode runner; the timed call is the second)."""
    starts = jnp.tile(jnp.asarray(domain.config.test_start, jnp.float32), (n, 1))
    keys = jax.random.split(jax.random.key(seed), n)
    jax.block_until_ready(domain._episodes(ens, starts, keys))
    t0 = time.perf_counter()
    ep = jax.block_until_ready(domain._episodes(ens, starts, keys))
    seconds = time.perf_counter() - t0
    outcome = np.asarray(ep.final.outcome)
    steps = np.asarray(ep.final.t)
    return {
        "success": float(np.mean(outcome == GOOD)),
        "crash": float(np.mean(outcome == UNSAFE)),
        "stall": float(np.mean((outcome != GOOD) & (outcome != UNSAFE))),
        "steps": float(np.mean(steps)),
        "seconds": seconds,
    }


def _make_models(args: tuple[int, Path, int, Sizes]) -> str:
    from rqst.domains.nav.domain import fit_upper_bound  # here: `evaluate` runs on older rqst

    i, out, budget, sizes = args
    config = random_geometry(1000 + i)
    (out / f"geometry-{i}.json").write_text(json.dumps(_config_dict(config), indent=1))
    _save(out / f"upper-{i}.eqx", fit_upper_bound(config, sizes.ensemble, jax.random.key(i)))
    _save(out / f"rqst-{i}.eqx", rqst_model(sizes.domain(config), budget, seed=i, sizes=sizes))
    return f"geometry {i}: done"


def _pool(n: int):
    os.environ.setdefault("XLA_FLAGS", "--xla_cpu_multi_thread_eigen=false")
    return multiprocessing.get_context("spawn").Pool(n)


def _each(fn, jobs: list, workers: int):
    """`fn` of every job, in order: in this process for one worker, else in a pool."""
    if workers == 1:
        return [fn(job) for job in jobs]
    with _pool(workers) as pool:
        return pool.map(fn, jobs)


def cmd_models(out: Path, n: int, budget: int, workers: int, sizes: Sizes | None = None) -> None:
    out.mkdir(parents=True, exist_ok=True)
    jobs = [(i, out, budget, sizes or Sizes()) for i in range(n)]
    if workers == 1:
        for job in jobs:
            print(_make_models(job), file=sys.stderr, flush=True)
        return
    with _pool(workers) as pool:
        for line in pool.imap_unordered(_make_models, jobs):
            print(line, file=sys.stderr, flush=True)


def cmd_evaluate(out: Path, episodes: int, sizes: Sizes | None = None) -> dict:
    sizes = sizes or Sizes()
    rows = {}
    for path in sorted(out.glob("geometry-*.json")):
        i = int(path.stem.split("-")[1])
        fields = json.loads(path.read_text())
        config = NavConfig(**{k: tuple(v) if isinstance(v, list) else v for k, v in fields.items()})
        domain = sizes.domain(config)  # one episode runner per geometry, compiled once
        for kind in ("upper", "rqst"):
            rates = episode_rates(domain, _load(out / f"{kind}-{i}.eqx"), episodes, seed=i)
            rows[f"{kind}-{i}"] = rates
            print(f"{kind}-{i}: {rates}", file=sys.stderr, flush=True)
    summary = {}
    for kind in ("upper", "rqst"):
        mine = [r for k, r in rows.items() if k.startswith(kind)]
        summary[kind] = {
            m: statistics.mean(r[m] for r in mine) for m in ("success", "crash", "stall", "steps")
        }
        summary[kind]["median_episode_batch_s"] = statistics.median(r["seconds"] for r in mine)
    return {"rows": rows, "summary": summary}


def _seed_run(args: tuple[int, int, int, Sizes]) -> dict:
    seed, budget, episodes, sizes = args
    domain = sizes.domain(NavConfig())
    model = rqst_model(domain, budget, seed, sizes)
    return {"seed": seed, **episode_rates(domain, model, episodes, seed)}


def cmd_seeds(
    seeds: list[int], budget: int, episodes: int, workers: int, sizes: Sizes | None = None
) -> dict:
    jobs = [(s, budget, episodes, sizes or Sizes()) for s in seeds]
    rows = _each(_seed_run, jobs, workers)
    success = [r["success"] for r in rows]
    return {
        "rows": rows,
        "success_mean": statistics.mean(success),
        "success_stderr": (
            statistics.stdev(success) / math.sqrt(len(success)) if len(success) > 1 else 0.0
        ),
        "crash_mean": statistics.mean(r["crash"] for r in rows),
        "stall_mean": statistics.mean(r["stall"] for r in rows),
    }


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("command", choices=("models", "evaluate", "seeds"))
    parser.add_argument("dir", type=Path)
    parser.add_argument("--geometries", type=int, default=10)
    parser.add_argument("--budget", type=int, default=500)
    parser.add_argument("--episodes", type=int, default=5)
    parser.add_argument("--seeds", default="0-9", help="e.g. 0-9")
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--out", type=Path, help="write the JSON result here too")
    parser.add_argument("--smoke", action="store_true", help="the smallest sizes")
    args = parser.parse_args(argv)
    sizes = None
    if args.smoke:  # smoke sizes unless given
        parser.set_defaults(geometries=1, budget=2, episodes=1, seeds="0", workers=1)
        args, sizes = parser.parse_args(argv), smoke()
    if args.command == "models":
        cmd_models(args.dir, args.geometries, args.budget, args.workers, sizes)
        return
    if args.command == "evaluate":
        result = cmd_evaluate(args.dir, args.episodes, sizes)
    else:
        lo, _, hi = args.seeds.partition("-")
        seeds = list(range(int(lo), int(hi or lo) + 1))
        result = cmd_seeds(seeds, args.budget, args.episodes, args.workers, sizes)
    text = json.dumps(result, indent=1)
    print(text)
    if args.out:
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
