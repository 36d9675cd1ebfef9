"""The command line as a new user meets it: help, resume options, messages that name
commands that work, the Ctrl-C hint, --version."""

from __future__ import annotations

import builtins
import json
import math
import re
import shlex
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from rqst import __version__
from rqst.cli import main
from rqst.configs import config_to_dict, fingerprint
from rqst.runner import RunDirError, execute
from rqst.store import LabelStore
from tests.conftest import tiny_nav_config


def _write(config) -> None:
    config.run_dir.mkdir(parents=True)
    (config.run_dir / "config.json").write_text(json.dumps(config_to_dict(config)))


def test_help_and_version(capsys):
    assert main(["run", "--help"]) == 0
    out = capsys.readouterr().out
    assert "rqst run --resume RUN_DIR" in out and "nav" in out and "mnist" in out
    with pytest.raises(SystemExit) as err:
        main(["run", "--resume", "--help"])
    assert err.value.code == 0
    assert "--user" in capsys.readouterr().out
    with pytest.raises(SystemExit) as err:
        main(["vae", "show", "--help"])
    assert err.value.code == 0
    assert "--out" in capsys.readouterr().out
    assert main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"rqst {__version__}"
    assert main(["experiment", "--help"]) == 0
    assert "nav-q1" in capsys.readouterr().out


def test_help_and_version_import_nothing_heavy():
    """`rqst --help` and `rqst --version` answer without importing JAX, tyro or a domain."""
    import subprocess
    import sys

    code = (
        "import sys; from rqst.cli import main; main(sys.argv[1:]); "
        "heavy = [m for m in ('jax', 'tyro', 'numpy', 'rqst.domain') if m in sys.modules]; "
        "print('HEAVY', heavy)"
    )
    for flag in ("--help", "--version"):
        out = subprocess.run(
            [sys.executable, "-c", code, flag], capture_output=True, text=True, check=True
        ).stdout
        assert "HEAVY []" in out, out


@pytest.mark.slow  # 19–22 s: second tier, the first being at its time limit
def test_error_messages_name_commands_that_work(tmp_path, capsys):
    config = tiny_nav_config(tmp_path / "run")
    execute(config)
    with pytest.raises(RunDirError) as err:
        execute(config)
    commands = re.findall(r"`(rqst [^`]+)`", str(err.value))
    assert commands == [f"rqst run --resume {config.run_dir}"]
    # The command the message names runs as given.
    assert main(shlex.split(commands[0])[1:]) == 0
    capsys.readouterr()
    assert main(["run", "chess"]) == 2
    assert "rqst run --help" in capsys.readouterr().err


def test_resume_takes_options_outside_the_fingerprint(tmp_path, monkeypatch, capsys):
    """A simulated run killed half-way is finished by hand at the terminal."""
    config = tiny_nav_config(tmp_path / "run")

    def interrupt(prompt: str) -> str:
        raise KeyboardInterrupt

    # The terminal user of the first part is interrupted at its first prompt.
    monkeypatch.setattr(builtins, "input", interrupt)
    _write(config)
    status = main(["run", "--resume", str(config.run_dir), "--user", "terminal"])
    assert status == 130
    err = capsys.readouterr().err
    assert f"`rqst run --resume {config.run_dir}`" in err  # the real directory
    answers = iter(["n"] * 8)
    monkeypatch.setattr(builtins, "input", lambda prompt: next(answers))
    argv = ["run", "--resume", str(config.run_dir), "--user", "terminal", "--no-progress"]
    assert main([*argv, "--no-hints"]) == 0
    out = capsys.readouterr().out
    assert "query 1 of 8" in out and "query 8 of 8" in out
    assert "goal" not in out  # --no-hints
    assert json.loads((config.run_dir / "done.json").read_text())["n_queries"] == 8
    # An option that would change results is refused, not silently taken.
    assert main(["run", "--resume", str(config.run_dir), "--loop.budget", "4"]) == 2
    err = capsys.readouterr().err
    assert "--loop.budget would change the run's results" in err and "--run-dir NEW_DIR" in err
    assert main(["run", "--resume", str(config.run_dir), "--nav.max-steps=9", "--no-hints"]) == 2
    assert "--nav.max-steps would change" in capsys.readouterr().err
    with pytest.raises(SystemExit) as exit_:  # no option of a run: tyro's message
        main(["run", "--resume", str(config.run_dir), "--budgett", "4"])
    assert exit_.value.code == 2
    err = " ".join(capsys.readouterr().err.replace("│", " ").split())
    assert "Unrecognized options: --budgett" in err


def test_resume_counts_queries_from_where_the_run_stopped(tmp_path, monkeypatch, capsys):
    config = tiny_nav_config(tmp_path / "run")
    asked = []

    def answer(prompt: str) -> str:
        asked.append(prompt)
        if len(asked) > 3:
            raise KeyboardInterrupt
        return "neutral"

    monkeypatch.setattr(builtins, "input", answer)
    _write(config)
    assert main(["run", "--resume", str(config.run_dir), "--user", "terminal"]) == 130
    first = capsys.readouterr().out
    assert "query 3 of 8" in first and "query 5" not in first
    assert "goal (good): centre (0.30, 0.30)" in first and "@" in first  # hints by default
    answers = iter(["g"] * 5)
    monkeypatch.setattr(builtins, "input", lambda prompt: next(answers))
    argv = ["run", "--resume", str(config.run_dir), "--user", "terminal", "--progress"]
    assert main(argv) == 0
    second = capsys.readouterr()
    assert "query 4 of 8" in second.out and "query 1 of" not in second.out
    # The progress line counts the 3 labels already stored from its first line on.
    lines = [line for line in second.err.splitlines() if " queries" in line]
    assert "] 3/8 queries" in lines[0] and "0/8 queries" not in second.err
    assert "] 8/8 queries" in lines[-1]


@pytest.mark.slow  # end to end (a whole experiment through the command line): `make test-slow`
def test_experiment_takes_every_run_option_as_its_base(tmp_path, capsys):
    out = tmp_path / "q5"
    argv = ["experiment", "nav-q5", "--seeds", "1", "--workers", "1", "--out", str(out)]
    tiny = [
        *("--loop.budget", "4", "--loop.eval-every", "4", "--nav.max-steps", "120"),
        *("--evaluation.n-episodes", "1", "--evaluation.no-train-env"),
        *("--evaluation.mpc.horizon", "60", "--evaluation.mpc.first.max-steps", "20"),
        *("--evaluation.mpc.replan.max-steps", "5", "--no-progress", "--loop.seed", "2"),
    ]
    assert main([*argv, *tiny]) == 0
    summary = json.loads((out / "summary.json").read_text())
    base = summary["base_config"]
    assert base["nav"]["max_steps"] == 120 and base["loop"]["budget"] == 4
    assert base["evaluation"]["mpc"]["horizon"] == 60
    # --loop.seed is where the experiment's seeds start.
    run = json.loads((out / "runs" / "rqst-u-pos-neg-n-lam0" / "seed2" / "config.json").read_text())
    assert run["nav"]["max_steps"] == 120 and run["loop"]["seed"] == 2
    capsys.readouterr()
    # The experiment sets the method: asking for one is an error, not silently ignored.
    with pytest.raises(SystemExit):
        main([*argv, *tiny, "--method.afs", "u"])
    assert "--method.afs" in capsys.readouterr().err
    # Another budget in the same --out says what to do, and runs nothing.
    tiny[1] = "8"
    assert main([*argv, *tiny]) == 1
    assert "pass a new --out" in capsys.readouterr().err


def test_progress_line_never_shows_eta_nan(capsys):
    from rqst.progress import Bar

    bar = Bar("nav rqst seed 0", 8, "queries", every_s=math.inf)
    bar.update(0, {"test_success": "0.00"}, force=True)
    bar.update(4, {"test_success": "0.50"}, force=True)
    bar.update(6)  # off a terminal, no line between evaluations
    bar.update(8, {"test_success": "1.00"}, force=True)
    lines = capsys.readouterr().err.splitlines()
    assert "nan" not in " ".join(lines).lower() and len(lines) == 3
    assert [line.count("ETA") for line in lines] == [0, 1, 0]  # only once some are done
    assert lines[1].startswith("[nav rqst seed 0] 4/8 queries | test_success 0.50 | ")


@pytest.mark.slow  # end to end (experiments run twice): `make test-slow`
def test_reference_lines_are_keyed_by_the_base_config(tmp_path):
    from dataclasses import replace

    from rqst.sweep import reference_key, reference_lines

    base = tiny_nav_config(tmp_path / "unused")
    first = reference_lines(base, tmp_path)
    assert json.loads((tmp_path / "reference.json").read_text())["config"] == reference_key(base)
    # The method does not change the bounds; the task does, and they are recomputed.
    from rqst.loop import MethodConfig

    assert reference_key(replace(base, method=MethodConfig(name="random-rollout"))) == (
        reference_key(base)
    )
    moved = replace(base, nav=replace(base.nav, test_start=(0.5, 0.99)))
    assert reference_key(moved) != reference_key(base)
    reference_lines(moved, tmp_path)
    assert json.loads((tmp_path / "reference.json").read_text())["config"] == reference_key(moved)
    assert reference_lines(base, tmp_path) == first  # recomputed for base again, identically


def test_the_reference_key_of_a_base_of_comparisons_takes_a_budget_labels_could_not():
    """A run of comparisons takes any budget; the key's stand-in method asks for the same
    feedback, so keying it is no check of the budget against the query length (it was:
    `rqst experiment car-pairs --loop.budget 20` failed after its runs)."""
    from dataclasses import replace

    from rqst.loop import MethodConfig
    from rqst.sweep import reference_key

    base = tiny_nav_config(Path("unused"))
    synthesis = replace(base.loop.synthesis, length=10)
    loop = replace(base.loop, budget=25, synthesis=synthesis)
    base = replace(base, loop=loop, method=MethodConfig(feedback="comparisons"))
    other = replace(base, method=MethodConfig(name="random-rollout", feedback="comparisons"))
    assert reference_key(base) == reference_key(other)


def test_input_that_ends_at_a_prompt_stops_the_run_as_ctrl_c_does(tmp_path, monkeypatch, capsys):
    config = tiny_nav_config(tmp_path / "run")
    answers = iter(["neutral"] * 2)

    def answer(prompt: str) -> str:
        return next(answers)  # then EOFError, as `input()` at the end of piped input

    def ended(prompt: str) -> str:
        try:
            return answer(prompt)
        except StopIteration:
            raise EOFError from None

    monkeypatch.setattr(builtins, "input", ended)
    _write(config)
    assert main(["run", "--resume", str(config.run_dir), "--user", "terminal"]) == 130
    err = capsys.readouterr().err
    assert "input ended at a label prompt" in err and "Traceback" not in err
    assert f"`rqst run --resume {config.run_dir}`" in err
    stored = LabelStore(config.run_dir / "labels.sqlite", fingerprint(config), read_only=True)
    assert stored.count() == 2  # the two answers given are kept


def test_a_command_started_ignoring_sigint_is_stopped_by_it(monkeypatch, capsys):
    """A script's background job (`rqst run ... &`) starts with SIGINT ignored; rqst
    stops on it all the same, as at a terminal, and leaves the process as it found it."""
    from rqst import cli

    handlers = []

    def interrupted(argv):
        handlers.append(signal.getsignal(signal.SIGINT))
        signal.raise_signal(signal.SIGINT)
        return 0

    monkeypatch.setitem(cli.COMMANDS, "wait", interrupted)
    before = signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        assert cli.main(["wait"]) == 130
        assert signal.getsignal(signal.SIGINT) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGINT, before)
    assert handlers == [signal.default_int_handler]
    assert "interrupted: nothing is lost that was stored." in capsys.readouterr().err


@pytest.mark.slow  # a run in its own process: `make test-slow`
def test_a_run_in_the_background_of_a_script_stops_on_sigint(tmp_path):
    run_dir = tmp_path / "run"
    flags = [
        *("--loop.budget", "400", "--loop.eval-every", "400", "--nav.max-steps", "150"),
        *("--evaluation.n-episodes", "1", "--evaluation.no-train-env", "--no-progress"),
    ]
    code = "import sys; from rqst.cli import main; sys.exit(main(sys.argv[1:]))"
    # As `&` in a script starts it: SIGINT ignored, which exec keeps (not a preexec_fn,
    # whose fork of this process, JAX's threads running, would warn).
    ignoring = (
        "import os, signal, sys; signal.signal(signal.SIGINT, signal.SIG_IGN); "
        "os.execv(sys.executable, [sys.executable, *sys.argv[1:]])"
    )
    argv = ["-c", code, "run", "nav", "--run-dir", str(run_dir), *flags]
    proc = subprocess.Popen(
        [sys.executable, "-c", ignoring, *argv],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )

    def queries() -> int:
        try:
            with sqlite3.connect(run_dir / "labels.sqlite") as db:
                return db.execute("SELECT COUNT(*) FROM queries WHERE iteration >= 0").fetchone()[0]
        except sqlite3.Error:
            return 0

    try:
        deadline = time.monotonic() + 180
        while queries() == 0 and proc.poll() is None and time.monotonic() < deadline:
            time.sleep(0.2)
        assert queries() > 0, "the run labelled nothing"
        proc.send_signal(signal.SIGINT)
        sent = time.monotonic()
        _, err = proc.communicate(timeout=60)
        waited = time.monotonic() - sent
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err
    assert f"every label given so far is stored in {run_dir}; continue with" in err, err
    assert "Traceback" not in err
    assert waited < 10, waited
