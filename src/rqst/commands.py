"""rqst's own commands (`rqst run`, `experiment`, `sweep`, `plot`, `demo`, `labels`): each
parses its options with tyro from a dataclass and calls one library function.
`rqst.cli` dispatches to them; each imports what it needs when it runs."""

from __future__ import annotations

import dataclasses
import inspect
import json
import shlex
import sys
import time
import typing
from dataclasses import dataclass, field, make_dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import tyro

from rqst.backends import ExecutionOptions


class Interrupted(Exception):
    """Ctrl-C during a command; carries the hint to print."""

    def __init__(self, hint: str) -> None:
        super().__init__(hint)
        self.hint = hint


RERUN_HINT = (
    "interrupted: every finished run and every stored label is kept; run the same "
    "`rqst {command}` command again to reuse finished runs and resume the others."
)


def _domains() -> list[str]:
    from rqst.registry import domain_names

    return domain_names()


def domain_lines() -> str:
    """One line per domain: its name and summary (or why it fails to load)."""
    from rqst.registry import DomainRegistryError, get_domain

    lines = []
    for name in _domains():
        try:
            summary = get_domain(name).summary
        except DomainRegistryError as err:
            summary = f"(fails to load: {err})"
        lines.append(f"  {name:<10} {summary}")
    return "\n".join(lines)


def only_fields(cls: type, keep: tuple[str, ...] | None = None, drop: tuple[str, ...] = ()):
    """A subclass of run-config class `cls` whose command line offers only the fields in
    `keep` (all when None) less those in `drop`; the others keep the instance's values.
    It does not check or resolve anything (no `__post_init__`): it only parses options."""
    types = typing.get_type_hints(cls)
    hidden = [
        f
        for f in dataclasses.fields(cls)
        if f.name in drop or (keep is not None and f.name not in keep)
    ]
    fields_ = []
    for f in hidden:
        default = (
            field(default_factory=f.default_factory)
            if f.default_factory is not dataclasses.MISSING
            else field(default=f.default)
        )
        fields_.append((f.name, Annotated[types[f.name], tyro.conf.Suppress], default))
    return make_dataclass(
        f"{cls.__name__}Options",
        fields_,
        bases=(cls,),
        frozen=True,
        namespace={"__post_init__": lambda self: None},
    )


# --- rqst run ---------------------------------------------------------------------------

RUN_USAGE = """usage: rqst run DOMAIN [options]     (`rqst run DOMAIN --help` lists them)
       rqst run --resume RUN_DIR [options]   (`rqst run --resume --help` lists them)

domains:
{domains}
"""


def _resume_hint(run_dir: Path, stop: BaseException | None = None) -> str:
    from rqst.users.terminal import InputEnded

    what = "input ended at a label prompt" if isinstance(stop, InputEnded) else "interrupted"
    return (
        f"{what}: every label given so far is stored in {run_dir}; continue with "
        f"`rqst run --resume {shlex.quote(str(run_dir))}`."
    )


def run(args: list[str]) -> int:
    """`rqst run DOMAIN [options]` or `rqst run --resume RUN_DIR [options]`."""
    from rqst.configs import run_config_class
    from rqst.runner import execute

    if not args or args[0] in ("-h", "--help"):
        print(RUN_USAGE.format(domains=domain_lines()))
        return 0 if args else 2
    if args[0] == "--resume":
        return resume(args[1:])
    if args[0] not in _domains():
        print(
            f"rqst run: expected a domain ({', '.join(_domains())}) or --resume RUN_DIR, "
            f"got {args[0]!r}. `rqst run --help` shows both.",
            file=sys.stderr,
        )
        return 2
    config = tyro.cli(run_config_class(args[0]), args=args[1:], prog=f"rqst run {args[0]}")
    try:
        result = execute(config)
    except KeyboardInterrupt as stop:
        raise Interrupted(_resume_hint(Path(config.run_dir), stop)) from None
    print(json.dumps(result.records[-1], indent=2))
    return 0


def resume(args: list[str]) -> int:
    """`rqst run --resume RUN_DIR [options]`: the options that do not change a run's
    results (who labels, progress, the web page's address), defaulting to the run's own."""
    from rqst.configs import RunConfig, load_config_file, not_fingerprinted
    from rqst.runner import check_finished, has_reward_model, is_complete
    from rqst.runner import resume as resume_run

    prog = "rqst run --resume RUN_DIR"
    description = (
        "Continue a run from its config.json and label store: stored labels are replayed, "
        "never asked again. Only options that do not change results may differ; each "
        "defaults to the run's own."
    )
    if args and args[0] in ("-h", "--help"):
        # No run to read the defaults from: the options, at every run config's defaults.
        options = only_fields(RunConfig, keep=not_fingerprinted(RunConfig), drop=("run_dir",))
        tyro.cli(options, args=["--help"], prog=prog, description=description)
    if not args or args[0].startswith("-"):
        got = f"; got {args[0]!r}" if args else ""
        print(
            f"rqst run --resume: name the run directory first, then its options "
            f"(`{prog} [options]`, `rqst run --resume --help` lists them){got}.",
            file=sys.stderr,
        )
        return 2
    run_dir = Path(args[0])
    stored = load_config_file(run_dir / "config.json")
    allowed = tuple(n for n in not_fingerprinted(type(stored)) if n != "run_dir")
    refused = _refused_options(args[1:], type(stored), allowed)
    if refused:
        print(
            f"rqst run --resume: {', '.join(refused)} would change the run's results (part of "
            f"its fingerprint), so {run_dir} cannot continue under it; only "
            f"{', '.join('--' + n.replace('_', '-') for n in allowed)} may change on resume. "
            f"For another budget or setting start a new run directory: `rqst run "
            f"{stored.domain_name} ... --run-dir NEW_DIR` (its config is in "
            f"{run_dir / 'config.json'}).",
            file=sys.stderr,
        )
        return 2
    options = only_fields(type(stored), keep=allowed)
    values = {f.name: getattr(stored, f.name) for f in dataclasses.fields(stored)}
    given = tyro.cli(
        options, args=args[1:], default=options(**values), prog=prog, description=description
    )
    changes = {k: getattr(given, k) for k in allowed if getattr(given, k) != values[k]}
    if is_complete(run_dir) and has_reward_model(run_dir):  # nothing to run or write
        final = check_finished(dataclasses.replace(stored, run_dir=run_dir))
        print(_finished(run_dir, final, type(stored).domain_class))
        return 0
    try:
        result = resume_run(run_dir, options=changes)
    except KeyboardInterrupt as stop:
        raise Interrupted(_resume_hint(run_dir, stop)) from None
    print(json.dumps(result.records[-1], indent=2))
    return 0


def _refused_options(args: list[str], cls: type, allowed: tuple[str, ...]) -> list[str]:
    """The options in `args` that set a field of run-config class `cls` outside `allowed`
    (an option of no field is left to tyro, which names it unrecognised)."""
    options = [a.split("=", 1)[0] for a in args if a.startswith("--")]
    return [o for o in options if _field_of(cls, o[2:]) not in (None, "run_dir", *allowed)]


def _field_of(cls: type, option: str) -> str | None:
    """The top-level field of dataclass `cls` that `option` (`loop.budget`,
    `nav.max-steps`, `no-progress`) sets at some depth, or None if it names none."""
    parts = option.replace("-", "_").split(".")
    top = None
    for i, part in enumerate(parts):
        fields = {f.name for f in dataclasses.fields(cls)} if dataclasses.is_dataclass(cls) else ()
        name = part.removeprefix("no_") if i == len(parts) - 1 and part not in fields else part
        if name not in fields:
            return None
        top = top or name
        cls = typing.get_type_hints(cls).get(name, object)
    return top


def _finished(run_dir: Path, final: dict[str, Any], domain_class: Any) -> str:
    """What `rqst run --resume` says of a finished run: that it is, the headline metrics
    of its final record, and that record whole (as `rqst run` prints it)."""
    shown = (domain_class.headline_metric, *domain_class.progress_metrics)
    figures = ", ".join(
        f"{domain_class.metric_names.get(m, m.removeprefix('eval/'))} {final[m]:.3f}"
        for m in shown
        if m in final
    )
    return (
        f"{run_dir} is finished ({final['n_queries']} queries labelled); nothing was run "
        f"or changed. Its final evaluation: {figures}.\n{json.dumps(final, indent=2)}"
    )


# --- rqst experiment and rqst demo -------------------------------------------------------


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
    """Run only these of the experiment's methods, by number (1 is the first in the
    list of `--help`) or legend label; empty: all of them."""
    feedback: Literal["labels", "comparisons", "both"] | None = None
    """Ask every method of the experiment for this feedback (`--method.feedback`):
    `comparisons` runs the whole experiment on comparisons; none: as each method says."""


EXPERIMENT_SETS = ("run_dir", "method", "user", "hints", "port", "host", "browser")
"""Run-config fields an experiment sets itself, or that mean nothing without a person."""


def experiment_cli_class(run_config: type) -> type:
    """The options of `rqst experiment NAME` for a domain: ExperimentOptions, then every
    field of the domain's run config but those in :data:`EXPERIMENT_SETS`, as given (what
    the run config makes of them is made when the experiment builds its base config)."""
    base = only_fields(run_config, drop=EXPERIMENT_SETS)
    return make_dataclass(
        "ExperimentCli",
        [("base", Annotated[base, tyro.conf.arg(name="")], field(default_factory=base))],
        bases=(ExperimentOptions,),
        frozen=True,
    )


def experiment(args: list[str]) -> int:
    """`rqst experiment NAME [options]`."""
    started = time.perf_counter()  # the wall time printed counts from here
    from rqst.configs import run_config_class
    from rqst.experiments.registry import get_experiment
    from rqst.experiments.run import run_experiment
    from rqst.experiments.tables import print_summary

    if not args or args[0].startswith("-"):
        from rqst.experiments.registry import experiment_names

        print(
            "usage: rqst experiment NAME [options]   (`rqst experiment NAME --help` lists "
            f"them)\n\nexperiments: {', '.join(experiment_names())}"
        )
        return 0 if args and args[0] in ("-h", "--help") else 2
    exp = get_experiment(args[0])
    cls = run_config_class(exp.domain)
    methods = "; ".join(f"{i} {label}" for i, (label, _) in enumerate(exp.methods, 1))
    opts: Any = tyro.cli(
        experiment_cli_class(cls),
        args=args[1:],
        prog=f"rqst experiment {exp.name}",
        description=f"{exp.name}: {exp.title}. Methods: {methods}.",
    )
    given = {f.name: getattr(opts.base, f.name) for f in dataclasses.fields(cls)}
    if opts.feedback is not None:  # the base is checked as the methods will run
        given["method"] = dataclasses.replace(given["method"], feedback=opts.feedback)
    base = cls(**given)
    try:
        summary = run_experiment(
            exp.name,
            seeds=opts.seeds,
            out=opts.out,
            workers=opts.workers,
            base=base,
            runs=opts.runs,
            backend=opts.backend,
            ray_address=opts.ray_address,
            methods=opts.methods,
            feedback=opts.feedback,
            started=started,
        )
    except KeyboardInterrupt:
        raise Interrupted(RERUN_HINT.format(command="experiment")) from None
    print_summary(summary)
    return 0


DEMO_EXPERIMENT = "nav-demo"
"""What `rqst demo` runs: ReQueST against the train-env baselines, on the embedded nav."""


@dataclass(frozen=True)
class DemoOptions(ExecutionOptions):
    """ReQueST vs the two train-env baselines on 2D navigation, one seed, a small budget."""

    out: Path = Path("demo-out")
    """Where runs, results.csv, summary.json and the figure go."""
    budget: int = 200
    """Labelled queries per method."""
    eval_every: int = 40
    """Evaluation interval."""
    seeds: int = 1
    """Seeds per method."""


def demo(args: list[str]) -> int:
    """`rqst demo [options]`."""
    started = time.perf_counter()  # the wall time printed counts from here
    from rqst.experiments.run import run_experiment
    from rqst.experiments.tables import print_demo_table
    from rqst.results import read_results

    opts = tyro.cli(DemoOptions, args=args, prog="rqst demo")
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
            started=started,
        )
    except KeyboardInterrupt:
        raise Interrupted(
            "interrupted: finished runs are kept; run `rqst demo` with the same options "
            "again to reuse them and resume the rest."
        ) from None
    print_demo_table(read_results(opts.out / "results.csv"), summary, opts.out)
    return 0


# --- rqst sweep -------------------------------------------------------------------------


@dataclass(frozen=True, kw_only=True)
class SweepOptions(ExecutionOptions):
    """One run per point of a grid of options; every other option is a `rqst run DOMAIN`
    option, the base of every run.

    Every point of the grid is one run (a finished one is reused, an unfinished one
    resumed), in OUT/runs/<point>/; OUT/results.csv has a row per point, evaluation and
    metric, and OUT/sweep.log a line per run. A run whose worker dies is retried and
    resumes from its label store. Example: rqst sweep nav --grid method.lam=0,1,inf
    loop.seed=0..2 --out runs/lam-sweep
    """

    grid: tuple[str, ...] = ()
    """KEY=V1,V2 or KEY=A..B per option varied: KEY is a dotted `rqst run` option (method.lam,
    loop.seed, loop.budget, ...); a tuple option's items are joined
    by / (method.afs=u/n,u/pos/neg/n)."""
    out: Path
    """Where the runs, results.csv and sweep.log go."""
    reference: bool = False
    """Also compute the domain's reference lines (upper and lower bounds) of the base
    config, as an experiment does, into OUT/reference.json; the figure draws them. Only
    for a grid of method.* options and seeds (one set of lines fits every point)."""


def sweep(args: list[str]) -> int:
    """`rqst sweep DOMAIN --grid KEY=V1,V2 ... --out DIR [rqst run options]`."""
    from rqst.sweep import run_sweep

    prog = "rqst sweep DOMAIN"
    description = f"{inspect.cleandoc(SweepOptions.__doc__ or '')}\n\ndomains:\n{domain_lines()}"
    if not args or args[0].startswith("-"):
        tyro.cli(SweepOptions, args=["--help"], prog=prog, description=description)
    domain = args[0]
    if domain not in _domains():
        print(
            f"rqst sweep: unknown domain {domain!r}; choose one of {_domains()}.", file=sys.stderr
        )
        return 2
    opts, base_args = tyro.cli(
        SweepOptions, args=args[1:], prog=f"rqst sweep {domain}", return_unknown_args=True
    )
    try:
        rows = run_sweep(
            domain, list(opts.grid), opts.out, base_args=base_args, workers=opts.workers,
            backend=opts.backend, ray_address=opts.ray_address, reference=opts.reference,
        )  # fmt: skip
    except KeyboardInterrupt:
        raise Interrupted(RERUN_HINT.format(command="sweep")) from None
    print(
        f"{len({r['run'] for r in rows})} runs → {opts.out / 'results.csv'} "
        f"(`rqst plot {shlex.quote(str(opts.out))}` draws them)"
    )
    return 0


# --- rqst plot and rqst labels ----------------------------------------------------------


@dataclass(frozen=True)
class PlotOptions:
    """Redraw figures from results files (never re-runs anything): an experiment's figure
    from its results.csv and summary.json, a sweep's sweep.png from its results.csv (a
    line per grid value, mean ± s.e. over seeds), a run's metrics.png and its domain's
    query figure; several runs are also overlaid in one figure."""

    dirs: Annotated[tuple[Path, ...], tyro.conf.Positional, tyro.conf.arg(metavar="DIR")]
    """Experiment, sweep or run directories."""
    out: Path | None = None
    """The overlay PNG when several runs are given (default: runs-overlay.png in their
    common parent directory)."""
    all_metrics: bool = False
    """A sweep's figure: every metric, after the domain's headline ones (default: the
    headline metric and those its progress line shows)."""


def plot(args: list[str]) -> int:
    """`rqst plot DIR [DIR ...]`."""
    from rqst.configs import load_config_file
    from rqst.plotting import draw_experiment, draw_run, draw_runs, draw_sweep
    from rqst.registry import get_domain
    from rqst.results import is_sweep_results

    opts = tyro.cli(PlotOptions, args=args, prog="rqst plot")
    if not opts.dirs:
        print("rqst plot: name at least one DIR (`rqst plot --help`).", file=sys.stderr)
        return 2
    status = 0
    run_dirs = []
    for path in opts.dirs:
        if (path / "results.csv").exists() and (path / "summary.json").exists():
            for fig in draw_experiment(path):
                print(fig)
        elif is_sweep_results(path / "results.csv"):
            print(draw_sweep(path, all_metrics=opts.all_metrics))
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
        print(draw_runs(run_dirs, opts.out))
        sweeps = {d.parent.parent for d in run_dirs if d.parent.name == "runs"}
        for sweep_dir in sorted(s for s in sweeps if is_sweep_results(s / "results.csv")):
            print(
                f"these are runs of the sweep {sweep_dir}: `rqst plot "
                f"{shlex.quote(str(sweep_dir))}` draws a line per grid value, mean ± s.e. "
                "over seeds",
                file=sys.stderr,
            )
    return status


@dataclass(frozen=True)
class LabelsOptions:
    """Write every query and label of a run (abstentions and who answered included) as CSV
    (a row per label) or JSON lines (an object per query, with its states). Reads the
    run; changes nothing."""

    action: Annotated[Literal["export"], tyro.conf.Positional]
    """What to do with the labels."""
    run_dir: Annotated[Path, tyro.conf.Positional, tyro.conf.arg(metavar="RUN_DIR")]
    """The run."""
    format: Literal["csv", "jsonl"] = "csv"
    """CSV, a row per label; or JSON lines, an object per query."""
    out: Path | None = None
    """A file (default: stdout)."""


def labels(args: list[str]) -> int:
    """`rqst labels export RUN_DIR [--format csv|jsonl] [--out FILE]`."""
    from rqst.export import export_labels
    from rqst.progress import plural

    opts = tyro.cli(LabelsOptions, args=args, prog="rqst labels")
    if opts.out is None:
        n = export_labels(opts.run_dir, opts.format, sys.stdout)
    else:
        tmp = opts.out.with_name(opts.out.name + ".tmp")
        try:
            with tmp.open("w", newline="") as f:
                n = export_labels(opts.run_dir, opts.format, f)
        except BaseException:
            tmp.unlink(missing_ok=True)  # nothing half-written is left beside --out
            raise
        tmp.replace(opts.out)
    print(
        f"exported {plural(n.answers, 'answer')} of {opts.run_dir} ({n.describe()})",
        file=sys.stderr,
    )
    return 0
