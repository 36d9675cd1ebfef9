"""`make bench`: the speed figures the issues name, as medians of several runs.

    python benchmarks/run.py [--smoke] [--repeats 5] [--skip-run] [--skip-experiment]
        [--skip-mnist] [--skip-ray] [--skip-web] [--skip-carracing]

Prints one table: on nav, median time to synthesise one query per AF, one MPC replan
(H = 500) and one full test episode, one ReQueST run (500 queries, evaluating every 20)
and the wall time of `rqst experiment nav-q1 --seeds 3`; on MNIST, the VAE fit, one
query per AF, one run (1,000 queries) and `rqst experiment mnist-q1 --seeds 3`; the
labelling app's wait from a label to the next query (50-label sessions, nav and MNIST);
Ray's overheads per job (`ray_bench.py`) and nav-q1's wall time on Ray; Car Racing's
figures (`carracing_bench.py`).

`--smoke` runs every one of them at its smallest size (one repeat, a few labels and steps,
tiny networks, Car Racing's `smoke` world model prepared in a temporary directory unless
`--carracing-prepared` is given): its figures say nothing of speed; it checks that every
benchmark still runs.
"""

from __future__ import annotations

import argparse
import dataclasses
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np

from rqst.agent import MpcConfig
from rqst.domains.nav.config import NavConfig, NavEvalConfig
from rqst.loop import LoopConfig
from rqst.optimize import OptimConfig
from rqst.reward import EnsembleConfig
from rqst.synthesis import SynthesisConfig


@dataclass(frozen=True)
class NavSizes:
    """The nav figures' configs: the defaults, or `SMOKE_NAV`'s."""

    nav: NavConfig = field(default_factory=NavConfig)
    evaluation: NavEvalConfig = field(default_factory=NavEvalConfig)
    loop: LoopConfig = field(default_factory=LoopConfig)
    truth_steps: int = 3000
    """Adam steps of the ground-truth-like reward model the agent's figures plan with."""


SMOKE_NAV = NavSizes(
    nav=NavConfig(max_steps=50),
    evaluation=NavEvalConfig(
        n_episodes=1,
        train_env=False,
        mpc=MpcConfig(
            horizon=50,
            replan_every=25,
            n_restarts=1,
            n_candidates=8,
            first=OptimConfig(lr=0.1, max_steps=5, patience=5),
            replan=OptimConfig(lr=0.1, max_steps=3, patience=3),
        ),
    ),
    loop=LoopConfig(
        budget=4,
        eval_every=4,
        ensemble=EnsembleConfig(n_members=2, hidden=(8,), n_steps=10, refit_steps=5),
        synthesis=SynthesisConfig(novelty_samples=16, optim=OptimConfig(max_steps=5)),
    ),
    truth_steps=10,
)
"""`--smoke`: the same figures of a tiny ensemble, few Adam steps and short episodes."""

SMOKE_EXPERIMENT = (
    "--seeds",
    "1",
    "--methods",
    "1",
    "--workers",
    "1",
    "--loop.ensemble.n-members",
    "2",
    "--loop.ensemble.n-steps",
    "10",
    "--loop.ensemble.refit-steps",
    "5",
    "--loop.synthesis.optim.max-steps",
    "5",
)
"""`--smoke`: the options that shrink every experiment's runs to one tiny run (with the
budget each domain's adds)."""
SMOKE_EXPERIMENT_NAV = (
    "--loop.budget",
    "4",
    "--loop.eval-every",
    "4",
    "--nav.max-steps",
    "50",
    "--evaluation.n-episodes",
    "1",
    "--evaluation.no-train-env",
    "--evaluation.mpc.horizon",
    "50",
    "--evaluation.mpc.replan-every",
    "25",
    "--evaluation.mpc.first.max-steps",
    "5",
    "--evaluation.mpc.replan.max-steps",
    "3",
)
SMOKE_EXPERIMENT_CAR = (
    "--loop.budget",
    "50",
    "--loop.eval-every",
    "50",
    "--evaluation.n-tracks",
    "1",
    "--evaluation.steps",
    "10",
    "--evaluation.driver.horizon",
    "8",
    "--evaluation.driver.n-proposals",
    "4",
)


def median_time(fn: Callable[[], object], repeats: int) -> float:
    """Median wall time of `fn()` over `repeats` calls, after one warm-up call."""
    jax.block_until_ready(fn())
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return statistics.median(times)


def nav_micro(repeats: int, sizes: NavSizes | None = None) -> list[tuple[str, float, str]]:
    from rqst.agent import plan
    from rqst.domains.nav.domain import NavDomain
    from rqst.loop import MethodConfig, SynthesisSource
    from rqst.reward import init_ensemble, make_fitter
    from rqst.types import LabelledSet

    sizes = sizes or NavSizes()
    domain, loop = NavDomain(sizes.nav, sizes.evaluation), sizes.loop
    query, labels = domain.initial_data(key=jax.random.key(0))[0]
    data = LabelledSet(query.features, query.embeds, labels, np.zeros(len(labels), np.int32))
    padded = data.padded(domain.capacity(loop.budget))
    ens = init_ensemble(2, 3, loop.ensemble, key=jax.random.key(0))
    ens, _ = make_fitter(3, loop.ensemble, loop.ensemble.n_steps)(
        ens, padded, key=jax.random.key(1)
    )
    source = SynthesisSource(domain, MethodConfig().resolve(domain.default_lams), loop.synthesis)
    rewards = jnp.asarray(domain.class_rewards)
    rows = []
    for name, synth in zip(source.names, source.synths, strict=True):
        keys = iter(range(10_000))
        t = median_time(
            lambda s=synth, ks=keys: s(ens, padded, rewards, key=jax.random.key(next(ks))),
            repeats,
        )
        rows.append((f"nav: synthesise one query, J={name}", t, "≤ 0.05 s"))
    rows.extend(fit_rows("nav", ens, padded, 3, loop.ensemble, repeats))
    # Ground-truth-like reward so the agent behaves as after learning.
    states = np.asarray(jax.random.uniform(jax.random.key(3), (1000, 2)), np.float32)
    from rqst.domains.nav.env import label_state

    truth = LabelledSet(
        states, states, np.asarray(label_state(domain.config, states)), np.zeros(1000, np.int32)
    ).padded(1000)
    good, _ = make_fitter(3, loop.ensemble, sizes.truth_steps)(ens, truth, key=jax.random.key(4))
    mpc = domain.evaluation.mpc
    z0 = jnp.asarray(domain.config.test_start)
    replan = eqx.filter_jit(lambda e, k: plan(domain.model, e, rewards, z0, None, mpc, key=k)[1])
    rows.append(
        (
            f"nav: one MPC plan from scratch (H={mpc.horizon})",
            median_time(lambda: replan(good, jax.random.key(5)), repeats),
            "",
        )
    )
    warm = jnp.zeros((mpc.n_free, 2))
    replan_warm = eqx.filter_jit(
        lambda e, k: plan(domain.model, e, rewards, z0, warm, mpc, key=k)[1]
    )
    rows.append(
        (
            f"nav: one warm-started MPC replan (H={mpc.horizon})",
            median_time(lambda: replan_warm(good, jax.random.key(6)), repeats),
            "",
        )
    )
    starts = jnp.asarray([domain.config.test_start])
    rows.append(
        (
            "nav: one full test episode (MPC agent)",
            median_time(lambda: domain._episodes(good, starts, jax.random.key(7)[None]), repeats),
            "",
        )
    )
    return rows


def fit_rows(domain: str, ens, data, n_classes: int, cfg, repeats: int):
    """The per-iteration cost of a warm refit and of the paper's fresh refit."""
    from rqst.reward import init_optimizer, make_fitter, make_trainer

    refit = make_trainer(n_classes, cfg, cfg.refit_steps)
    state = init_optimizer(ens, cfg)
    fresh = make_fitter(n_classes, cfg, cfg.n_steps)
    return [
        (
            f"{domain}: warm refit of the ensemble ({cfg.refit_steps} steps)",
            median_time(lambda: refit(ens, state, data, key=jax.random.key(2)), repeats),
            "",
        ),
        (
            f"{domain}: fresh refit, the paper's ({cfg.n_steps} steps)",
            median_time(lambda: fresh(ens, data, key=jax.random.key(2)), max(repeats // 2, 1)),
            "",
        ),
    ]


def nav_run(sizes: NavSizes | None = None) -> tuple[str, float, str]:
    from rqst.domains.nav.run import NavRunConfig
    from rqst.runner import execute

    with tempfile.TemporaryDirectory() as tmp:
        config = NavRunConfig(run_dir=Path(tmp) / "run", progress=False)
        if sizes is not None:
            config = NavRunConfig(
                run_dir=config.run_dir,
                loop=sizes.loop,
                nav=sizes.nav,
                evaluation=sizes.evaluation,
                progress=False,
            )
        t0 = time.perf_counter()
        execute(config)
        return (
            f"nav: one ReQueST run ({config.loop.budget} queries, "
            f"eval every {config.loop.eval_every})",
            time.perf_counter() - t0,
            "≤ 120 s",
        )


def experiment(
    name: str, target: str, *options: str, shown: str = "", smoke: tuple[str, ...] = ()
) -> tuple[str, float, str]:
    """Wall time of `rqst experiment NAME --seeds 3 [options]` in a fresh directory
    (`shown`: the options the row names; `smoke`: options in place of `--seeds 3` that
    shrink it to one tiny run)."""
    seeds = smoke or ("--seeds", "3")
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        subprocess.run(
            [
                sys.executable,
                "-m",
                "rqst.cli",
                "experiment",
                name,
                *seeds,
                "--out",
                str(Path(tmp) / name),
                *options,
            ],
            check=True,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        size = " (smoke)" if smoke else " --seeds 3"
        command = f"rqst experiment {name}{size}{' ' + shown if shown else ''}"
        return (f"`{command}` wall time", time.perf_counter() - t0, target)


def mnist(repeats: int, run: bool, smoke: bool = False) -> list[tuple[str, float, str]]:
    from mnist_bench import SMOKE_VAE, smoke_loop, time_queries, time_runs
    from rqst.domains.mnist.config import MnistConfig, default_loop_config
    from rqst.domains.mnist.domain import MnistDomain

    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        config = MnistConfig(cache_dir=str(Path(tmp) / "cache"))
        loop = default_loop_config()
        if smoke:
            config, loop = dataclasses.replace(config, vae=SMOKE_VAE), smoke_loop()
        domain = MnistDomain(config, ensemble=loop.ensemble, progress=False)
        rows.append(
            (
                f"mnist: VAE fit (4,000 images, {config.vae.n_steps:,} steps)",
                domain.vae_seconds,
                "≤ 120 s",
            )
        )
        repeats_q = repeats if smoke else max(repeats, 3)
        for key, value in time_queries(domain, loop, repeats=repeats_q).items():
            if key.startswith("query_s/"):
                rows.append((f"mnist: synthesise one query, J={key[8:]}", value, "≤ 0.05 s"))
            elif key.startswith("query_steps/"):
                rows.append((f"mnist: Adam steps of one query, J={key[12:]}", value, "count"))
        from mnist_bench import _initial_set
        from rqst.reward import init_ensemble

        data = _initial_set(domain, loop)
        ens = init_ensemble(domain.feature_dim, 10, loop.ensemble, key=jax.random.key(0))
        rows.extend(fit_rows("mnist", ens, data, 10, loop.ensemble, repeats))
        if run:
            report = time_runs(domain, loop, Path(tmp))
            rows.append(
                (
                    f"mnist: one ReQueST run ({loop.budget:,} queries, eval every "
                    f"{loop.eval_every})",
                    report["run_s/rqst"],
                    "",
                )
            )
    return rows


def shown(seconds: float, target: str) -> tuple[str, str]:
    """A row's figure as printed (a count, a rate or a time) and its target."""
    if target == "count":
        return f"{seconds:.0f}", ""
    if target == "rate" or target.endswith("/s"):  # a rate, with or without a target
        return f"{seconds:.1f} /s", "" if target == "rate" else target
    return (f"{seconds * 1000:.1f} ms" if seconds < 1 else f"{seconds:.1f} s"), target


class Rows(list):
    """The table's rows, each printed as it is measured, so a benchmark that fails keeps
    every figure measured before it on screen."""

    def append(self, row: tuple[str, float, str]) -> None:
        super().append(row)
        figure, target = shown(row[1], row[2])
        print(f"  {row[0]}: {figure}" + (f" (target {target})" if target else ""), flush=True)

    def extend(self, rows) -> None:  # type: ignore[override]
        for row in rows:
            self.append(row)


def table(rows: list[tuple[str, float, str]]) -> None:
    """Prints the rows again as one table."""
    width = max(len(r[0]) for r in rows)
    print(f"\n{'benchmark':<{width}}  {'median':>10}  target")
    for name, seconds, target in rows:
        figure, target = shown(seconds, target)
        print(f"{name:<{width}}  {figure:>10}  {target}")


SMOKE_MNIST = (
    "--loop.budget",
    "2",
    "--loop.eval-every",
    "2",
    "--mnist.vae.encoder-hidden",
    "16",
    "--mnist.vae.decoder-hidden",
    "16",
    "--mnist.vae.batch-size",
    "16",
    "--mnist.vae.n-steps",
    "10",
    "--mnist.vae.steps-per-chunk",
    "10",
    "--loop.ensemble.hidden",
    "8",
)
"""`--smoke`: mnist-q1's VAE and ensemble as small as `mnist_bench.py --smoke`'s."""


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--smoke", action="store_true", help="every benchmark at its smallest size, one repeat"
    )
    parser.add_argument("--repeats", type=int, default=5, help="timed repeats per micro-benchmark")
    parser.add_argument("--skip-run", action="store_true", help="skip the 500-query run")
    parser.add_argument("--skip-experiment", action="store_true", help="skip nav-q1 and mnist-q1")
    parser.add_argument("--skip-mnist", action="store_true", help="skip the MNIST figures")
    parser.add_argument(
        "--skip-ray", action="store_true", help="skip Ray's overheads and nav-q1 on Ray"
    )
    parser.add_argument("--skip-carracing", action="store_true", help="skip the Car Racing figures")
    parser.add_argument(
        "--skip-web", action="store_true", help="skip the labelling app's 50-label sessions"
    )
    parser.add_argument(
        "--carracing-prepared",
        type=Path,
        default=Path("runs/carracing"),
        help="the Car Racing world models' directory (its `fast` one is prepared when missing; "
        "with --smoke, default: the `smoke` one, prepared in a temporary directory)",
    )
    parser.add_argument(
        "--skip-carracing-domain",
        action="store_true",
        help="skip ReQueST through the Car Racing world model (queries, MPC, runs, car-q1)",
    )
    args = parser.parse_args(argv)
    if args.smoke:  # smoke sizes unless given
        parser.set_defaults(repeats=1, carracing_prepared=None)
        args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        if args.smoke and args.carracing_prepared is None:
            args.carracing_prepared = Path(tmp) / "carracing"
        measure(args)


def measure(args: argparse.Namespace) -> None:
    """Every benchmark `args` asks for, each row printed as measured, then the table."""
    smoke = args.smoke
    sizes = SMOKE_NAV if smoke else None
    shrink = SMOKE_EXPERIMENT if smoke else ()
    print(
        f"machine: {platform.machine()}, {platform.processor() or 'cpu'}, "
        f"jax {jax.__version__} on {jax.devices()[0].platform}",
        flush=True,
    )
    rows = Rows()
    rows.extend(nav_micro(args.repeats, sizes))
    if not args.skip_run:
        rows.append(nav_run(sizes))
    nav_shrink = (*shrink, *SMOKE_EXPERIMENT_NAV) if smoke else ()
    if not args.skip_experiment:
        rows.append(experiment("nav-q1", "≤ 600 s", smoke=nav_shrink))
    if not args.skip_ray:
        from ray_bench import ray_rows

        rows.extend(ray_rows(1, warm=1) if smoke else ray_rows())
        if not args.skip_experiment:
            ray = ("--backend", "ray")
            rows.append(experiment("nav-q1", "", *ray, shown=" ".join(ray), smoke=nav_shrink))
    if not args.skip_mnist:
        rows.extend(mnist(args.repeats, run=not args.skip_run, smoke=smoke))
        if not args.skip_experiment:
            mnist_shrink = (*shrink, *SMOKE_MNIST) if smoke else ()
            rows.append(experiment("mnist-q1", "≤ 600 s", smoke=mnist_shrink))
    if not args.skip_web:
        from web_bench import rows as web_rows

        rows.extend(web_rows(smoke=smoke))
    if not args.skip_carracing:
        from carracing_bench import EXPERIMENT_FLAGS
        from carracing_bench import rows as carracing_rows

        prepared = None if args.skip_carracing_domain else args.carracing_prepared
        preset = "smoke" if smoke and not (prepared and prepared.exists()) else None
        rows.extend(carracing_rows(args.repeats, prepared, preset, smoke))
        if prepared is not None and not args.skip_experiment:
            flags = ("--prepared", str(prepared), *(() if smoke else EXPERIMENT_FLAGS))
            car_shrink = (*shrink, *SMOKE_EXPERIMENT_CAR) if smoke else ()
            rows.append(experiment("car-q1", "≤ 1800 s", *flags, smoke=car_shrink))
    table(rows)


if __name__ == "__main__":
    main()
