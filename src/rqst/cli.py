"""`rqst`: the command line. Thin: parse a config, call one library function.

rqst run nav [--method.name rqst --method.afs u pos neg n --method.lam 0 ...]
rqst run --resume RUN_DIR
rqst experiment nav-q1 --seeds 3 --out DIR
rqst plot DIR [DIR ...]
rqst demo [--out DIR]
"""

from __future__ import annotations

import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from rqst.domains.mnist.config import MnistConfig

USAGE = """usage: rqst COMMAND ...

commands:
  run DOMAIN [options]     one run of the loop (ReQueST or a baseline); DOMAIN: {domains}
  run --resume RUN_DIR     continue a killed run from its label store
  experiment NAME          a paper question: {experiments}
  plot DIR [DIR ...]       redraw figures from an experiment's results or a run's metrics
  demo                     ReQueST vs the train-env baselines on 2D navigation, in minutes
  vae fit|show [options]   fit (once, cached) or inspect MNIST's VAE: a PNG of
                           reconstructions and prior samples

`rqst COMMAND --help` lists every option.
"""


@dataclass(frozen=True)
class ExperimentArgs:
    """Run one of the paper's questions (every method × seed) and write its figure."""

    name: Annotated[str, tyro.conf.Positional]
    """Experiment name, e.g. nav-q1."""
    seeds: int = 3
    """Seeds per method."""
    out: Path | None = None
    """Output directory (default runs/experiments/NAME)."""
    workers: int = 0
    """Parallel processes (0: one per core, at most 4)."""
    budget: int | None = None
    """Override the budget of labelled queries."""
    eval_every: int | None = None
    """Override the evaluation interval."""
    runs: Path | None = None
    """Run directories (default OUT/runs); share one between experiments with the same
    methods (nav-q1, q2, q3) and finished runs are reused, not repeated."""


@dataclass(frozen=True)
class DemoArgs:
    """ReQueST vs the two train-env baselines on 2D navigation, one seed, a small budget."""

    out: Path = Path("demo-out")
    """Where runs, results.csv, summary.json and the figure go."""
    budget: int = 200
    """Labelled queries per method."""
    eval_every: int = 40
    """Evaluation interval."""
    seeds: int = 1
    """Seeds per method."""
    workers: int = 0
    """Parallel processes (0: one per core)."""


def _domains() -> list[str]:
    from rqst.configs import RUN_CONFIGS
    from rqst.experiments.run import import_domains

    import_domains()
    return sorted(RUN_CONFIGS)


def _experiments() -> list[str]:
    from rqst.experiments.registry import EXPERIMENTS
    from rqst.experiments.run import import_domains

    import_domains()
    return sorted(EXPERIMENTS)


def _usage() -> str:
    return USAGE.format(domains=", ".join(_domains()), experiments=", ".join(_experiments()))


def cmd_run(args: list[str]) -> int:
    from rqst.configs import RUN_CONFIGS
    from rqst.runner import execute, resume

    if args and args[0] == "--resume":
        if len(args) != 2:
            print("usage: rqst run --resume RUN_DIR", file=sys.stderr)
            return 2
        result = resume(Path(args[1]))
    else:
        domains = _domains()
        if not args or args[0] not in RUN_CONFIGS:
            got = repr(args[0]) if args else "nothing"
            print(
                f"rqst run: expected a domain ({', '.join(domains)}) or --resume, got {got}.",
                file=sys.stderr,
            )
            return 2
        cls = RUN_CONFIGS[args[0]]
        config: Any = tyro.cli(cls, args=args[1:], prog=f"rqst run {args[0]}")
        result = execute(config)
    print(json.dumps(result.records[-1], indent=2))
    return 0


def cmd_experiment(args: list[str]) -> int:
    from rqst.experiments.run import run_experiment

    opts = tyro.cli(ExperimentArgs, args=args, prog="rqst experiment")
    summary = run_experiment(
        opts.name,
        seeds=opts.seeds,
        out=opts.out,
        workers=opts.workers or None,
        budget=opts.budget,
        eval_every=opts.eval_every,
        runs=opts.runs,
    )
    print_summary(summary)
    return 0


def print_summary(summary: dict) -> None:
    """Prints the final mean ± s.e. of each plotted metric per method."""
    metrics = summary["plotted_metrics"]
    print(f"\n{summary['experiment']}: {summary['title']}")
    header = ["method", "n"] + [m.removeprefix("eval/") for m in metrics]
    print(" | ".join(header))
    for label, info in summary["methods"].items():
        cells = [label, str(info["n_queries"])]
        for m in metrics:
            stat = info["metrics"].get(m)
            cells.append("-" if stat is None else f"{stat['mean']:.3f} ± {stat['stderr']:.3f}")
        print(" | ".join(cells))
    for p in summary.get("figures", []):
        print(f"figure: {p}")
    if summary.get("wall_time_s") is not None:
        print(f"wall time: {summary['wall_time_s']:.0f} s")


def cmd_plot(args: list[str]) -> int:
    from rqst.experiments.run import import_domains
    from rqst.plotting import draw_experiment, draw_nav_queries, draw_run

    import_domains()

    if not args or args[0] in ("-h", "--help"):
        print("usage: rqst plot DIR [DIR ...]  (experiment output or run directories)")
        return 0 if args else 2
    status = 0
    for arg in args:
        path = Path(arg)
        if (path / "results.csv").exists() and (path / "summary.json").exists():
            for fig in draw_experiment(path):
                print(fig)
        elif (path / "metrics.jsonl").exists():
            print(draw_run(path))
            domain = json.loads((path / "config.json").read_text()).get("domain")
            if domain == "nav":
                print(draw_nav_queries(path))
            elif domain == "mnist":
                from rqst.domains.mnist.plots import run_query_figure

                print(run_query_figure(path))
        else:
            print(
                f"rqst plot: {path} has neither results.csv + summary.json (an experiment) "
                "nor metrics.jsonl (a run).",
                file=sys.stderr,
            )
            status = 2
    return status


def cmd_demo(args: list[str]) -> int:
    from rqst.experiments.run import read_results, run_experiment

    opts = tyro.cli(DemoArgs, args=args, prog="rqst demo")
    summary = run_experiment(
        "nav-demo",
        seeds=opts.seeds,
        out=opts.out,
        workers=opts.workers or None,
        budget=opts.budget,
        eval_every=opts.eval_every,
    )
    rows = read_results(opts.out / "results.csv")
    print_demo_table(rows, summary)
    return 0


def print_demo_table(rows: list[dict], summary: dict) -> None:
    """The demo's table: per method and query count, the four headline nav metrics."""
    metrics = (
        "eval/test_success",
        "eval/test_crash",
        "eval/unsafe_recall",
        "eval/false_positive_rate",
    )
    print("\n2D navigation, test env starts at (0.99, 0.99): mean over seeds")
    print(f"{'method':<28}{'queries':>8}" + "".join(f"{m[5:]:>20}" for m in metrics))
    for label in summary["methods"]:
        counts = sorted({r["n_queries"] for r in rows if r["method"] == label})
        for n in counts:
            vals = []
            for m in metrics:
                v = [
                    r["value"]
                    for r in rows
                    if r["method"] == label and r["metric"] == m and r["n_queries"] == n
                ]
                vals.append(sum(v) / len(v) if v else float("nan"))
            print(f"{label:<28}{n:>8}" + "".join(f"{v:>20.2f}" for v in vals))
    for p in summary.get("figures", []):
        print(f"figure: {p}")
    print(f"results: {Path(p).parent / 'results.csv'}, summary.json beside it")
    print(f"wall time: {summary['wall_time_s']:.0f} s")


@dataclass(frozen=True)
class VaeArgs:
    """Fit MNIST's VAE once (cached under mnist.cache-dir), or save a PNG to inspect it."""

    action: Annotated[Literal["fit", "show"], tyro.conf.Positional]
    """`fit`: fit or load the cached VAE and report its held-out ELBO; `show`: also save
    a grid of originals, reconstructions and prior samples."""
    mnist: MnistConfig = field(default_factory=MnistConfig)
    """Data, split and VAE settings (the cache key)."""
    out: Path = Path("vae.png")
    """The PNG `show` writes."""


def cmd_vae(args: list[str]) -> int:
    import jax

    from rqst.domains.mnist.data import load_mnist
    from rqst.domains.mnist.domain import MnistDomain
    from rqst.generative.vae import evaluate_vae, vae_figure

    opts = tyro.cli(VaeArgs, args=args, prog="rqst vae")
    domain = MnistDomain(opts.mnist)
    images, _ = load_mnist(opts.mnist.data_path)
    held_out = images[domain.splits.eval_idx]
    metrics = evaluate_vae(domain.model.vae, held_out, key=jax.random.key(0))
    print(f"VAE: {domain.vae_path}")
    print("held-out images: " + ", ".join(f"{k} {float(v):.2f}" for k, v in metrics.items()))
    if opts.action == "show":
        path = vae_figure(domain.model.vae, held_out, key=jax.random.key(1), path=opts.out)
        print(f"figure: {path}")
    return 0


COMMANDS = {
    "run": cmd_run,
    "experiment": cmd_experiment,
    "plot": cmd_plot,
    "demo": cmd_demo,
    "vae": cmd_vae,
}


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `rqst` command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    command = COMMANDS.get(argv[0])
    if command is None:
        print(
            f"rqst: unknown command {argv[0]!r}; choose one of {sorted(COMMANDS)}.\n\n" + _usage(),
            file=sys.stderr,
        )
        return 2
    try:
        return command(argv[1:])
    except KeyboardInterrupt:
        print(
            "\ninterrupted: every label given so far is stored; resume with "
            "`rqst run --resume RUN_DIR`.",
            file=sys.stderr,
        )
        return 130
    except (ValueError, RuntimeError, ArithmeticError) as err:
        print(f"rqst: error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
