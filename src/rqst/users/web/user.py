"""`WebUser`: the loop's User that asks a person in a browser, through the desk, the app
and the server."""

from __future__ import annotations

import contextlib
import secrets
import shlex
import socket
import sys
import webbrowser
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rqst.loop import User
from rqst.types import LabelledSet, Pair, Query
from rqst.users.web.app import ModelView, View, _host_name, create_app
from rqst.users.web.desk import (
    HISTORY,
    WILDCARDS,
    Answer,
    DeskClosed,
    LabelDesk,
)
from rqst.users.web.server import WebServer


class WebUser(User):
    """Labels queries through the browser (see the module's docstring).

    Args:
        view: the domain's classes, keys and renderer.
        first / total: queries already answered (on resume) and in the whole run.
        host / port: where to listen (port 0: a free one).
        browser: open the page in a browser when one can be found.
        say: prints a line (default: to stderr).
        run_dir: the run's directory as the person named it, shown when the run ends.
        history: the run's answers before this process, as (query number, labels), a
            comparison's as its word (`A`, `B`, `equal`, `can't tell`).
    """

    name = "web"
    work_ahead = True
    """Asks the loop to compile and synthesise what it can on a thread while the person
    answers."""

    def __init__(
        self,
        view: View,
        *,
        first: int = 0,
        total: int | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        browser: bool = True,
        say: Callable[[str], None] | None = None,
        run_dir: str | Path | None = None,
        history: Sequence[tuple[int, Answer]] = (),
    ) -> None:
        self.say = say or (lambda line: print(line, file=sys.stderr, flush=True))
        self.token = secrets.token_urlsafe(18)
        self.run_dir = None if run_dir is None else str(run_dir)
        self.desk = LabelDesk(
            len(view.class_names),
            first=first,
            total=total,
            history=list(history)[-HISTORY:],
            run_dir=self.run_dir,
        )
        self.model = ModelView(view)
        # Reached through a wildcard address, the app may be named by this machine's name.
        names = (host, socket.gethostname()) if host in WILDCARDS else (host,)
        app = create_app(self.desk, view, self.token, self.model, hosts=names)
        self.server = WebServer(app, host, port)
        if host not in ("127.0.0.1", "localhost", "::1"):
            self.say(
                f"warning: the labelling app listens on {host}, not only this machine: anyone "
                "who can reach it and has the token can label this run."
            )
        self.server.start()
        shown = "127.0.0.1" if host in WILDCARDS else _host_name(host)
        self.url = f"http://{shown}:{self.server.port}/?token={self.token}"
        self.say(f"label in your browser: {self.url}")
        if browser:
            with contextlib.suppress(webbrowser.Error):
                webbrowser.open(self.url)

    def label(self, queries: Sequence[Query]) -> list[np.ndarray]:
        try:
            return [self.desk.ask(q) for q in queries]
        except DeskClosed as err:
            raise KeyboardInterrupt(str(err)) from None

    def compare(self, pairs: Sequence[Pair]) -> list[int]:
        """Each pair's answer from the page: A, B, equal or can't tell."""
        try:
            return [self.desk.ask_pair(p) for p in pairs]
        except DeskClosed as err:
            raise KeyboardInterrupt(str(err)) from None

    def stored(self) -> None:
        """Called by the loop once a label is committed."""
        self.desk.stored()

    def refitted(self, ens: Any, data: LabelledSet, records: list[dict[str, Any]]) -> None:
        """Called by the loop after each refit: the page's view of the model moves on, and
        the answers before it can no longer be undone."""
        self.model.update(ens, data, records)
        self.desk.refitted()

    def close(self, finished: bool = True) -> None:
        """Stops the app; a page that was polling is first told why: the run finished, or
        it stopped (and how to go on)."""
        where = shlex.quote(self.run_dir) if self.run_dir is not None else "RUN_DIR"
        if finished and self.run_dir is not None:
            results = str(Path(self.run_dir) / "done.json")
            self.desk.close(
                f"the run has finished; its results are in {results} (the final "
                "evaluation), with metrics.jsonl (every evaluation) and labels.sqlite (every "
                "label) beside it",
                results,
            )
        elif finished:
            self.desk.close("the run has finished")
        else:
            self.desk.close(
                "the run stopped: every label saved is kept; `rqst run --resume "
                f"{where} --user web` goes on"
            )
        self.desk.wait_until_told(1.0)
        self.server.stop()
