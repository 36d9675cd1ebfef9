"""`rqst`: the command line, a dispatcher. `rqst NAME ...` runs the command NAME of one
table (rqst's own below, the domains' in `rqst.registry`), importing it only then, so
`rqst --help` and `rqst --version` import nothing heavy.

rqst run nav [--method.name rqst --method.afs u pos neg n --method.lam 0 ...]
rqst run --resume RUN_DIR [--user terminal] [--no-progress]
rqst experiment nav-q1 --seeds 3 --out DIR [any `rqst run nav` option but --method.*]
rqst plot DIR [DIR ...]
rqst demo [--out DIR]
"""

from __future__ import annotations

import signal
import sys
import textwrap
import threading
from collections.abc import Sequence
from typing import Any

from rqst.errors import RqstError
from rqst.registry import Command, domain_commands, domain_names

COMMANDS: dict[str, Command] = {
    "run": Command(
        "DOMAIN [options]",
        "one run of the loop (ReQueST or a baseline); `run --resume RUN_DIR` continues a "
        "killed one from its label store",
        "rqst.commands:run",
    ),
    "experiment": Command(
        "NAME [options]",
        "a paper question (`rqst experiment --help` lists them)",
        "rqst.commands:experiment",
    ),
    "sweep": Command(
        "DOMAIN --grid ...",
        "one run per point of a grid of options (--out DIR)",
        "rqst.commands:sweep",
    ),
    "plot": Command(
        "DIR [DIR ...]",
        "redraw figures from an experiment's results or runs' metrics",
        "rqst.commands:plot",
    ),
    "demo": Command(
        "[options]",
        "ReQueST vs the train-env baselines on 2D navigation, in minutes",
        "rqst.commands:demo",
    ),
    "labels": Command(
        "export RUN_DIR",
        "every query and label of a run (--format csv|jsonl, --out FILE)",
        "rqst.commands:labels",
    ),
}
"""rqst's own commands; a domain adds its own through the registry's command table."""


def usage(commands: dict[str, Command]) -> str:
    """`rqst --help`: every command with its summary, and the domains by name."""
    lines = ["usage: rqst COMMAND ...", "", "commands:"]
    for name, command in commands.items():
        head = f"  {name} {command.usage}"
        text = textwrap.wrap(command.summary, 60)
        first = text[0] if text else ""
        lines.append(f"{head:<26} {first}" if len(head) < 26 else f"{head}\n{'':<26} {first}")
        lines.extend(f"{'':<26} {more}" for more in text[1:])
    lines += [
        "",
        f"domains: {', '.join(domain_names())}",
        "`rqst COMMAND --help` lists every option; `rqst --version` prints the version.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the `rqst` command."""
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv and argv[0] in ("-V", "--version"):
        from rqst import __version__

        print(f"rqst {__version__}")
        return 0
    commands = {**COMMANDS, **domain_commands()}
    if not argv or argv[0] in ("-h", "--help"):
        print(usage(commands))
        return 0 if argv else 2
    command = commands.get(argv[0])
    if command is None:
        print(
            f"rqst: unknown command {argv[0]!r}; choose one of {sorted(commands)}.\n\n"
            + usage(commands),
            file=sys.stderr,
        )
        return 2
    from rqst.commands import Interrupted

    previous = _stop_on_sigterm()
    ignored = _stop_on_sigint()
    try:
        return command(argv[1:])
    except Interrupted as stop:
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
        if ignored:
            signal.signal(signal.SIGINT, signal.SIG_IGN)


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


def _stop_on_sigint() -> bool:
    """Makes SIGINT stop the command as Ctrl-C at a terminal does, also where it was
    started ignoring SIGINT (a shell starts a script's background job, `rqst run ... &`,
    so, and Python keeps that); returns whether it was ignored."""
    if threading.current_thread() is not threading.main_thread():
        return False
    if signal.getsignal(signal.SIGINT) is not signal.SIG_IGN:
        return False
    signal.signal(signal.SIGINT, signal.default_int_handler)
    return True


if __name__ == "__main__":
    sys.exit(main())
