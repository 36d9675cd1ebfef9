"""`rqst`: the command line. Thin: parse a config, call one library function.

rqst run nav [--method.name rqst --method.afs u pos neg n --method.lam 0 ...]
rqst run --resume RUN_DIR [--user terminal] [--no-progress]
rqst experiment nav-q1 --seeds 3 --out DIR [any `rqst run nav` option but --method.*]
rqst plot DIR [DIR ...]
rqst demo [--out DIR]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import re
import shlex
import signal
import sys
import textwrap
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Annotated, Any

import tyro

from rqst import __version__
from rqst.backends import BACKENDS, ExecutionOptions
from rqst.configs import RunConfig
from rqst.errors import RqstError
from rqst.registry import DomainCommand
from rqst.results import INTERVAL_NAMES
from rqst.users.registry import user_kind_names

_LIST_ITEM = re.compile(r"^(?:[-*•]|\d+[.)])\s")


def join_wrapped_lines(text: str) -> str:
    """A docstring as help text: its wrapped lines joined into paragraphs (a blank line
    between them), a list item (`- `, `* `, `1. `) kept on a line of its own.

    tyro's own joining keeps the break before every line that starts with punctuation, so
    a phrase wrapped in the source, `(pip install` / `'rqst[ray]')`, would break in the
    help wherever the terminal's width put it, and leave a gap.
    """
    paragraphs: list[list[str]] = [[]]
    for raw in text.split("\n"):
        line = raw.strip()
        if not line:
            if paragraphs[-1]:
                paragraphs.append([])
        elif _LIST_ITEM.match(line) or not paragraphs[-1]:
            paragraphs[-1].append(line)
        else:
            paragraphs[-1][-1] += " " + line
    return "\n\n".join("\n".join(p) for p in paragraphs if p)


def _empty_default_named(helptext: Any) -> Any:
    """tyro's help of one option with an empty default (`()`, `""`) saying so, instead of
    `(default: )`."""
    segments = getattr(helptext, "_segments", None)
    if isinstance(segments, tuple):
        helptext._segments = tuple(
            seg.replace("(default: )", "(default: empty)")
            if isinstance(seg, str)
            else _empty_default_named(seg)
            for seg in segments
        )
    return helptext


def _readable_help() -> None:
    """Makes every `--help` of tyro's (run, experiment, vae, carracing, ...) readable: see
    :func:`join_wrapped_lines` and :func:`_empty_default_named`. tyro offers no option
    for either, so its two functions are wrapped; with another tyro that lacks them, the
    help is tyro's own."""
    from tyro import _arguments, _strings

    if getattr(_strings, "remove_single_line_breaks", None) is not None:
        _strings.remove_single_line_breaks = join_wrapped_lines  # type: ignore[assignment]
    helptext = getattr(_arguments, "generate_argument_helptext", None)
    if helptext is not None and not getattr(helptext, "rqst_readable", False):

        def readable(*args: Any, **kwargs: Any) -> Any:
            return _empty_default_named(helptext(*args, **kwargs))

        readable.rqst_readable = True  # type: ignore[attr-defined]
        _arguments.generate_argument_helptext = readable  # type: ignore[assignment]


_readable_help()

USAGE = """usage: rqst COMMAND ...

commands:
  run DOMAIN [options]     one run of the loop (ReQueST or a baseline); DOMAIN: {domains}
  run --resume RUN_DIR     continue a killed run from its label store
  experiment NAME [opts]   a paper question: {experiments}
  sweep DOMAIN --grid ...  one run per point of a grid of options (--out DIR)
  plot DIR [DIR ...]       redraw figures from an experiment's results or runs' metrics
  demo                     ReQueST vs the train-env baselines on 2D navigation, in minutes
  labels export RUN_DIR    every query and label of a run (--format csv|jsonl, --out FILE)
{domain_commands}
`rqst COMMAND --help` lists every option; `rqst --version` prints the version.
"""

RUN_USAGE = """usage: rqst run DOMAIN [options]     (`rqst run DOMAIN --help` lists them)
       rqst run --resume RUN_DIR [--user simulated|terminal|web] [--no-progress] [--no-hints]

domains:
{domains}
"""


@dataclass(frozen=True)
class ExperimentOptions(ExecutionOptions):
    """How an experiment runs; every `rqst run DOMAIN` option below sets the base of all
    its runs (the experiment sets the method and seed of each)."""

    seeds: int = 3
    """Seeds per method: --loop.seed S gives S, S+1, ..., S+seeds-1 (default S = 0)."""
    out: Path | None = None
    """Output directory (default runs/experiments/NAME)."""
    runs: Path | None = None
    """Run directories (default OUT/runs); share one between experiments with the same
    methods (nav-q1, q2, q3) and finished runs are reused, not repeated."""
    methods: tuple[str, ...] = ()
    """Run only these of the experiment's methods, by number (1 = the first in
    `--help`'s list) or legend label; empty: all of them."""


DEMO_EXPERIMENT = "nav-demo"
"""What `rqst demo` runs: ReQueST against the train-env baselines, on the embedded nav."""


@dataclass(frozen=True)
class DemoArgs(ExecutionOptions):
    """ReQueST vs the two train-env baselines on 2D navigation, one seed, a small budget."""

    out: Path = Path("demo-out")
    """Where runs, results.csv, summary.json and the figure go."""
    budget: int = 200
    """Labelled queries per method."""
    eval_every: int = 40
    """Evaluation interval."""
    seeds: int = 1
    """Seeds per method."""


def _domains() -> list[str]:
    from rqst.registry import domain_names

    return domain_names()


def _experiments() -> list[str]:
    from rqst.experiments.registry import experiment_names

    return experiment_names()


def _usage() -> str:
    lines = []
    for name, command in domain_commands().items():
        head = f"  {name} {command.usage}"
        text = textwrap.wrap(command.summary, 62)
        lines.append(f"{head:<26} {text[0]}" if len(head) < 26 else f"{head}\n{'':<26} {text[0]}")
        lines.extend(f"{'':<26} {more}" for more in text[1:])
    return USAGE.format(
        domains=", ".join(_domains()),
        experiments=", ".join(_experiments()),
        domain_commands="".join(line + "\n" for line in lines),
    )


def _domain_lines() -> str:
    from rqst.registry import DomainRegistryError, get_domain

    lines = []
    for name in _domains():
        try:
            summary = get_domain(name).summary
        except DomainRegistryError as err:
            summary = f"(fails to load: {err})"
        lines.append(f"  {name:<10} {summary}")
    return "\n".join(lines)


def _resume_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rqst run --resume",
        description="Continue a run from its config.json and label store: stored labels are "
        "replayed, never asked again. Only options that do not change results may differ.",
    )
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    parser.add_argument(
        "--user",
        choices=user_kind_names(),
        default=None,
        help="who labels the remaining queries (default: as the run was started)",
    )
    parser.add_argument(
        "--progress",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="show the live progress line (default: as the run was started)",
    )
    parser.add_argument(
        "--hints",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="labelling by hand: show the task's hints, e.g. nav's goal and trap "
        "(default: as the run was started)",
    )
    parser.add_argument("--port", type=int, default=None, help="--user web: the app's port")
    parser.add_argument(
        "--host", default=None, help="--user web: the address to listen on (warns if not local)"
    )
    parser.add_argument(
        "--browser",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="--user web: open the page in a browser",
    )
    return parser


class _Interrupted(Exception):
    """Ctrl-C during a command; carries the hint to print."""

    def __init__(self, hint: str) -> None:
        super().__init__(hint)
        self.hint = hint


def _resume_hint(run_dir: Path, stop: BaseException | None = None) -> str:
    from rqst.users.terminal import InputEnded

    what = "input ended at a label prompt" if isinstance(stop, InputEnded) else "interrupted"
    return (
        f"{what}: every label given so far is stored in {run_dir}; continue with "
        f"`rqst run --resume {shlex.quote(str(run_dir))}`."
    )


def cmd_run(args: list[str]) -> int:
    from rqst.configs import run_config_class
    from rqst.runner import execute, resume

    if not args or args[0] in ("-h", "--help"):
        print(RUN_USAGE.format(domains=_domain_lines()))
        return 0 if args else 2
    if args[0] == "--resume":
        ns = _resume_parser().parse_args(args[1:])
        given = {"user": ns.user, "hints": ns.hints, "port": ns.port, "host": ns.host}
        options = {k: v for k, v in {**given, "browser": ns.browser}.items() if v is not None}
        try:
            result = resume(ns.run_dir, progress=ns.progress, options=options)
        except KeyboardInterrupt as stop:
            raise _Interrupted(_resume_hint(ns.run_dir, stop)) from None
    else:
        domains = _domains()
        if args[0] not in domains:
            print(
                f"rqst run: expected a domain ({', '.join(domains)}) or --resume RUN_DIR, "
                f"got {args[0]!r}. `rqst run --help` shows both.",
                file=sys.stderr,
            )
            return 2
        cls = run_config_class(args[0])
        config: RunConfig = tyro.cli(cls, args=args[1:], prog=f"rqst run {args[0]}")
        try:
            result = execute(config)
        except KeyboardInterrupt as stop:
            raise _Interrupted(_resume_hint(Path(config.run_dir), stop)) from None
    print(json.dumps(result.records[-1], indent=2))
    return 0


def experiment_cli_class(run_config: type) -> type:
    """The options of `rqst experiment NAME` for a domain: ExperimentOptions, then every
    field of the domain's run config except those each run sets (method, run_dir) or that
    mean nothing without a person (user, hints)."""
    suppressed = {
        "run_dir": (Path, Path("runs/experiment")),
        "method": (run_config.method_class, None),  # type: ignore[attr-defined]
        "user": (str, "simulated"),
        "hints": (bool, True),
        "port": (int, 0),
        "host": (str, "127.0.0.1"),
        "browser": (bool, True),
    }
    fields_ = []
    for name, (tp, default) in suppressed.items():
        dflt = field(default_factory=tp) if default is None else field(default=default)
        fields_.append((name, Annotated[tp, tyro.conf.Suppress], dflt))
    # The options as given: what the run config makes of them (e.g. a default read from a
    # directory) is made when the experiment builds its base config from them.
    base = make_dataclass(
        f"{run_config.__name__}Base",
        fields_,
        bases=(run_config,),
        frozen=True,
        namespace={"__post_init__": lambda self: None},
    )
    return make_dataclass(
        "ExperimentCli",
        [
            (
                "base",
                Annotated[base, tyro.conf.arg(name="")],
                field(default_factory=base),
            )
        ],
        bases=(ExperimentOptions,),
        frozen=True,
    )


SWEEP_USAGE = """usage: rqst sweep DOMAIN --grid KEY=V1,V2 [KEY=A..B ...] --out DIR [--workers N]
                  [--backend local|ray] [--ray-address auto|HOST:PORT|ray://HOST:PORT]
                  [any `rqst run DOMAIN` option: the base of every run]

Every point of the grid is one run (a finished one is reused, an unfinished one resumed),
in OUT/runs/<point>/; OUT/results.csv has a row per point, evaluation and metric, and
OUT/sweep.log a line per run. KEY is a dotted `rqst run` option (method.lam, loop.seed,
loop.budget, ...); a tuple option's items are joined by / (method.afs=u/n,u/pos/neg/n).
--backend ray runs each run as a Ray task (pip install 'rqst[ray]'): on a local Ray of
--workers CPUs, or on the cluster at --ray-address, whose workers must see --out (a shared
filesystem). --workers N runs N at once (default 0: one per core). A run whose worker
dies is retried and resumes from its label store.

example: rqst sweep nav --grid method.lam=0,1,inf loop.seed=0..2 --out runs/lam-sweep
"""


def cmd_sweep(args: list[str]) -> int:
    from rqst.sweep import run_sweep

    if not args or args[0] in ("-h", "--help") or args[0].startswith("-"):
        print(SWEEP_USAGE + "\ndomains:\n" + _domain_lines())
        return 0 if args and args[0] in ("-h", "--help") else 2
    domain, rest = args[0], args[1:]
    if domain not in _domains():
        print(
            f"rqst sweep: unknown domain {domain!r}; choose one of {_domains()}.", file=sys.stderr
        )
        return 2
    parser = argparse.ArgumentParser(prog=f"rqst sweep {domain}", add_help=False)
    parser.add_argument("--grid", nargs="+", default=[])
    parser.add_argument("--out", type=Path, required=True)
    defaults = ExecutionOptions()  # the options' one meaning, as every command's
    parser.add_argument("--workers", type=int, default=defaults.workers)
    parser.add_argument("--backend", choices=BACKENDS, default=defaults.backend)
    parser.add_argument("--ray-address", default=defaults.ray_address)
    ns, base_args = parser.parse_known_args(rest)
    try:
        rows = run_sweep(
            domain, ns.grid, ns.out, base_args=base_args, workers=ns.workers,
            backend=ns.backend, ray_address=ns.ray_address,
        )  # fmt: skip
    except KeyboardInterrupt:
        raise _Interrupted(
            "interrupted: every finished run and every stored label is kept; run the same "
            "`rqst sweep` command again to reuse finished runs and resume the others."
        ) from None
    print(
        f"{len({r['run'] for r in rows})} runs → {ns.out / 'results.csv'} "
        f"(`rqst plot {shlex.quote(str(ns.out))}` draws them)"
    )
    return 0


def cmd_experiment(args: list[str]) -> int:
    from rqst.configs import run_config_class
    from rqst.experiments.registry import get_experiment
    from rqst.experiments.run import run_experiment

    if not args or args[0].startswith("-"):
        print(
            "usage: rqst experiment NAME [options]   (`rqst experiment NAME --help` lists "
            f"them)\n\nexperiments: {', '.join(_experiments())}"
        )
        return 0 if args and args[0] in ("-h", "--help") else 2
    name = args[0]
    exp = get_experiment(name)
    cls = run_config_class(exp.domain)
    opts: Any = tyro.cli(
        experiment_cli_class(cls),
        args=args[1:],
        prog=f"rqst experiment {name}",
        description=f"{exp.name}: {exp.title}. "
        + join_wrapped_lines(ExperimentOptions.__doc__ or "")
        + " Methods: "
        + "; ".join(f"{i} {label}" for i, (label, _) in enumerate(exp.methods, 1))
        + ".",
    )
    base = cls(**{f.name: getattr(opts.base, f.name) for f in dataclasses.fields(cls)})
    try:
        summary = run_experiment(
            name,
            seeds=opts.seeds,
            out=opts.out,
            workers=opts.workers,
            base=base,
            runs=opts.runs,
            backend=opts.backend,
            ray_address=opts.ray_address,
            methods=opts.methods,
        )
    except KeyboardInterrupt:
        raise _Interrupted(
            "interrupted: every finished run and every stored label is kept; run the same "
            "`rqst experiment` command again to reuse finished runs and resume the others."
        ) from None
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
    if summary.get("interval") in INTERVAL_NAMES:
        print_curves(summary)
    for p in summary.get("figures", []):
        print(f"figure: {p}")
    if summary.get("wall_time_s") is not None:
        print(f"wall time: {summary['wall_time_s']:.0f} s")


def print_curves(summary: dict) -> None:
    """Each plotted metric's mean [95% CI] per method at every evaluated label count, and
    each method's median wall time per run."""
    if summary.get("labeller"):
        print(f"labeller: {summary['labeller']}")
    for metric in summary["plotted_metrics"]:
        counts = sorted(
            {p["n"] for info in summary["methods"].values() for p in info["curves"].get(metric, [])}
        )
        name = INTERVAL_NAMES[summary["interval"]]
        print(f"\n{metric.removeprefix('eval/')}: mean [{name} over seeds]")
        print(" | ".join(["method", *(str(n) for n in counts)]))
        for label, info in summary["methods"].items():
            at = {p["n"]: p for p in info["curves"].get(metric, [])}
            cells = [
                f"{at[n]['mean']:.3f} [{at[n]['lo']:.3f}, {at[n]['hi']:.3f}]" if n in at else "-"
                for n in counts
            ]
            print(" | ".join([label, *cells]))
    print("\nwall time per run (median): method | total s | without evaluations s")
    for label, info in summary["methods"].items():
        if "wall_s" in info:
            print(f"{label} | {info['wall_s']:.0f} | {info['wall_s_without_eval']:.0f}")


def _plot_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="rqst plot",
        description="Redraw figures from results files (never re-runs anything): an "
        "experiment's figure from its results.csv and summary.json, a sweep's sweep.png from "
        "its results.csv (a line per grid value, mean ± s.e. over seeds), a run's "
        "metrics.png and its domain's query figure; several runs are also overlaid in one "
        "figure.",
    )
    parser.add_argument("dirs", nargs="+", type=Path, metavar="DIR")
    parser.add_argument(
        "--out",
        type=Path,
        default=None,
        help="the overlay PNG when several runs are given (default: runs-overlay.png "
        "in their common parent directory)",
    )
    return parser


def cmd_plot(args: list[str]) -> int:
    from rqst.configs import load_config_file
    from rqst.plotting import draw_experiment, draw_run, draw_runs, draw_sweep
    from rqst.registry import get_domain
    from rqst.results import is_sweep_results

    if not args:
        _plot_parser().print_usage(sys.stderr)
        return 2
    ns = _plot_parser().parse_args(args)
    status = 0
    run_dirs = []
    for path in ns.dirs:
        if (path / "results.csv").exists() and (path / "summary.json").exists():
            for fig in draw_experiment(path):
                print(fig)
        elif is_sweep_results(path / "results.csv"):
            print(draw_sweep(path))
        elif (path / "metrics.jsonl").exists():
            run_dirs.append(path)
            print(draw_run(path))
            spec = get_domain(load_config_file(path / "config.json").domain_name)
            for fig in spec.run_figures(path) if spec.run_figures else []:
                print(fig)
        else:
            print(
                f"rqst plot: {path} has neither results.csv + summary.json (an experiment), "
                "a sweep's results.csv (`rqst sweep --out DIR`) nor metrics.jsonl (a run).",
                file=sys.stderr,
            )
            status = 2
    if len(run_dirs) > 1:
        print(draw_runs(run_dirs, ns.out))
        sweeps = {d.parent.parent for d in run_dirs if d.parent.name == "runs"}
        for sweep in sorted(s for s in sweeps if is_sweep_results(s / "results.csv")):
            print(
                f"these are runs of the sweep {sweep}: `rqst plot {shlex.quote(str(sweep))}` "
                "draws a line per grid value, mean ± s.e. over seeds",
                file=sys.stderr,
            )
    return status


def cmd_demo(args: list[str]) -> int:
    from rqst.experiments.run import run_experiment
    from rqst.results import read_results

    opts = tyro.cli(DemoArgs, args=args, prog="rqst demo")
    try:
        summary = run_experiment(
            DEMO_EXPERIMENT,
            seeds=opts.seeds,
            out=opts.out,
            workers=opts.workers,
            budget=opts.budget,
            eval_every=opts.eval_every,
            backend=opts.backend,
            ray_address=opts.ray_address,
        )
    except KeyboardInterrupt:
        raise _Interrupted(
            "interrupted: finished runs are kept; run `rqst demo` with the same options "
            "again to reuse them and resume the rest."
        ) from None
    rows = read_results(opts.out / "results.csv")
    print_demo_table(rows, summary, opts.out)
    return 0


def print_demo_table(rows: list[dict], summary: dict, out: Path) -> None:
    """The demo's table: per method and query count, the experiment's plotted metrics;
    then its figures (if it drew any) and where its results are (`out`)."""
    metrics = summary["plotted_metrics"]
    print(f"\n{summary['experiment']}: {summary['title']}: mean over seeds")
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
    for figure in summary.get("figures", []):
        print(f"figure: {figure}")
    print(f"results: {Path(out) / 'results.csv'}, summary.json beside it")
    print(f"wall time: {summary['wall_time_s']:.0f} s")


def cmd_labels(args: list[str]) -> int:
    from rqst.export import export_labels
    from rqst.progress import plural

    parser = argparse.ArgumentParser(
        prog="rqst labels export",
        description="Write every query and label of a run (abstentions and who answered "
        "included) as CSV (a row per label) or JSON lines (an object per query, with its "
        "states). Reads the run; changes nothing.",
    )
    parser.add_argument("action", choices=["export"])
    parser.add_argument("run_dir", type=Path, metavar="RUN_DIR")
    parser.add_argument("--format", choices=["csv", "jsonl"], default="csv")
    parser.add_argument("--out", type=Path, default=None, help="a file (default: stdout)")
    ns = parser.parse_args(args)
    if ns.out is None:
        n = export_labels(ns.run_dir, ns.format, sys.stdout)
    else:
        tmp = ns.out.with_name(ns.out.name + ".tmp")
        with tmp.open("w", newline="") as f:
            n = export_labels(ns.run_dir, ns.format, f)
        tmp.replace(ns.out)
    print(
        f"exported {plural(n.answers, 'answer')} of {ns.run_dir} ({n.describe()})",
        file=sys.stderr,
    )
    return 0


COMMANDS = {
    "labels": cmd_labels,
    "run": cmd_run,
    "experiment": cmd_experiment,
    "sweep": cmd_sweep,
    "plot": cmd_plot,
    "demo": cmd_demo,
}
"""rqst's own commands; a domain adds its own through `DomainSpec.commands`."""


def domain_commands() -> dict[str, DomainCommand]:
    """Every loadable domain's own commands by name (`rqst.registry.all_commands`)."""
    from rqst.registry import all_commands

    return all_commands()


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `rqst` command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-V", "--version"):
        print(f"rqst {__version__}")
        return 0
    if not argv or argv[0] in ("-h", "--help"):
        print(_usage())
        return 0 if argv else 2
    command: Callable[[list[str]], int] | None = COMMANDS.get(argv[0])
    if command is None:
        extra = domain_commands()
        if argv[0] not in extra:
            known = sorted([*COMMANDS, *extra])
            print(
                f"rqst: unknown command {argv[0]!r}; choose one of {known}.\n\n" + _usage(),
                file=sys.stderr,
            )
            return 2
        command = extra[argv[0]].run
    previous = _stop_on_sigterm()
    try:
        return command(argv[1:])
    except _Interrupted as stop:
        print("\n" + stop.hint, file=sys.stderr)
        return 130
    except KeyboardInterrupt as stop:
        what = "terminated" if isinstance(stop, _Terminated) else "interrupted"
        print(f"\n{what}: nothing is lost that was stored.", file=sys.stderr)
        return 143 if isinstance(stop, _Terminated) else 130
    except RqstError as err:  # anything else is a defect: its traceback is kept
        print(f"rqst: error: {err}", file=sys.stderr)
        return 1
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, stopped as Ctrl-C stops a command: its workers too, what was stored kept."""


def _raise_terminated(signum: int, frame: Any) -> None:
    raise _Terminated()


def _stop_on_sigterm() -> Any:
    """Makes SIGTERM stop the command as Ctrl-C does (so its worker processes are stopped
    with it rather than left running); returns the handler it replaced (None off the main
    thread, where signals cannot be handled)."""
    if threading.current_thread() is not threading.main_thread():
        return None
    return signal.signal(signal.SIGTERM, _raise_terminated)


if __name__ == "__main__":
    sys.exit(main())
