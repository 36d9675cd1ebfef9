"""A person labelling queries in a browser: a local web app over the run's label store.

One process. The loop runs as always and asks `WebUser.label` for a query's labels; that
call hands the query to a :class:`LabelDesk` and waits. A small Starlette app, served by
uvicorn on a thread of the same process, shows the desk's current query to the browser
and takes its answer. An answer is acknowledged only after the loop has committed it to
`labels.sqlite` (the loop calls `WebUser.stored`), so a label the page calls saved is on
disk, and a killed run resumes with `rqst run --resume RUN_DIR --user web` asking only for
the rest.

Why Starlette: the app is a handful of routes over an in-process object, with no schemas
to publish, and Starlette is the small, well-kept ASGI toolkit under FastAPI itself; it
and uvicorn are all the app needs. The page is plain HTML/CSS/JS served from the package:
no build step, no CDN.

Safety: the server binds 127.0.0.1 unless told otherwise (with a warning); every request
must carry the run's random token (`?token=` or the `X-Rqst-Token` header) and a `Host`
header naming this machine or the address it listens on, with its port (against DNS
rebinding), or gets 403; a body must be JSON sent as `application/json` (415 otherwise,
400 if malformed) of at most 64 KiB (413); nothing is written but through the loop's label
store.
"""

from __future__ import annotations

import contextlib
import json
import secrets
import shlex
import socket
import sys
import threading
import time
import webbrowser
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from rqst.loop import Undo, User
from rqst.types import ABSTAIN, LabelledSet, Query

MAX_BODY = 64 * 1024
"""Largest request body accepted, in bytes."""
ACK_TIMEOUT_S = 60.0
"""Longest a label's request waits for the loop to commit it before answering 503."""
HISTORY = 5
"""Answers shown on the page, the latest last."""
LOCAL_HOSTS = ("localhost", "127.0.0.1", "[::1]")
"""Names of this machine that a `Host` header may always give."""
WILDCARDS = ("0.0.0.0", "::", "")
"""Hosts that mean "every address of this machine"."""


class DeskClosed(Exception):
    """The web app stopped while the loop was waiting for a label."""


@dataclass
class _Pending:
    id: int
    query: Query
    labels: np.ndarray | None = None
    stored: bool = False


@dataclass
class LabelDesk:
    """The one query being asked, between the loop's thread and the web app's.

    Args:
        n_classes: labels are class indices in [0, n_classes) or ABSTAIN (-1).
        first: queries of the run already answered (on resume), so ids and progress go on.
        total: queries in the whole run.
        history: the run's answers so far, as (query number, labels), oldest first; the
            desk adds each one stored and drops each one undone.
        run_dir: the run's directory as the person gave it (shown when the run ends).
    """

    n_classes: int
    first: int = 0
    total: int | None = None
    history: list[tuple[int, list[int]]] = field(default_factory=list)
    run_dir: str | None = None
    status: str = "preparing the first query (fitting R̂ on the initial data, synthesising)"
    _cond: threading.Condition = field(default_factory=threading.Condition, repr=False)
    _current: _Pending | None = None
    _asked: int = 0
    _answered: int = 0
    _since_refit: int = 0
    """Answers stored since R̂ was last refitted: the ones an undo may still take back."""
    _undo: str | None = None
    """An undo's course: "wanted" (asked by a page), "raised" (the loop is replaying),
    "done" (the query is asked again), "late" (a refit used the label first)."""
    _closed: bool = False
    _polled: float = float("-inf")
    """When a page last asked for the state (time.monotonic)."""
    _told: bool = False
    """A page has been told that the run finished."""
    results: str | None = None
    """Once the run finished: the file holding its results."""

    # The loop's side.
    def ask(self, query: Query) -> np.ndarray:
        """Shows `query` and waits for its labels (called by the loop's thread)."""
        with self._cond:
            if self._closed:
                raise DeskClosed("the web labelling app has stopped")
            if self._undo == "raised":  # the loop took the last answer back: ask it again
                self._undo = "done"
                self._answered -= 1
                self._since_refit -= 1
                if self.history:
                    self.history.pop()
            if self._undo == "wanted":  # asked while the loop was between queries
                self._undo = "raised"
                raise Undo
            self._asked += 1
            pending = self._current = _Pending(self.first + self._asked, query)
            self.status = "waiting for your labels"
            self._cond.notify_all()
            self._cond.wait_for(
                lambda: self._closed or pending.labels is not None or self._undo == "wanted"
            )
            if pending.labels is None and self._undo == "wanted":
                self._undo = "raised"
                self._current = None
                self.status = "undoing your last label (replaying this round's queries)"
                self._cond.notify_all()
                raise Undo
            if pending.labels is None:
                raise DeskClosed("the web labelling app stopped before the query was labelled")
            return pending.labels

    def stored(self) -> None:
        """The loop committed the last answer: acknowledge it, and say what comes next."""
        with self._cond:
            if self._current is not None and self._current.labels is not None:
                labels = self._current.labels
                self._current.stored = True
                self._current = None
                self._answered += 1
                self._since_refit += 1
                self.history.append((self.first + self._answered, labels.tolist()))
                del self.history[:-HISTORY]
                if self._all_labelled():
                    self.status = (
                        f"every query is labelled ({self.total} of {self.total}), so none can "
                        "be undone any more; refitting R̂ on them and running the final "
                        "evaluation (this may take minutes)"
                    )
                else:
                    self.status = (
                        "preparing the next query (synthesising; refitting R̂ after a round)"
                    )
                self._cond.notify_all()

    def refitted(self) -> None:
        """The loop refitted R̂ on every answer so far: none can be undone any more."""
        with self._cond:
            self._since_refit = 0
            if self._undo == "wanted":
                self._undo = "late"
            if self._all_labelled() and not self._closed:
                self.status = (
                    f"every query is labelled ({self.total} of {self.total}) and evaluated; "
                    "saving the results"
                )
            self._cond.notify_all()

    def _all_labelled(self) -> bool:
        """Whether the run's last query is answered: the loop asks nothing more."""
        return self.total is not None and self.first + self._answered >= self.total

    def close(self, status: str = "the run has finished", results: str | None = None) -> None:
        """Ends the desk; the first reason given is the one the page shows, with the file
        holding the run's results (`results`), when it finished."""
        with self._cond:
            if not self._closed:
                self.status = status
                self.results = results
            self._closed = True
            self._cond.notify_all()

    def wait_until_told(self, timeout_s: float) -> None:
        """After `close`: waits (at most `timeout_s`) until a page that polled in the last
        5 s has been told the run ended."""
        with self._cond:
            if time.monotonic() - self._polled < 5.0:
                self._cond.wait_for(lambda: self._told, timeout_s)

    # The web app's side.
    def current(self) -> _Pending | None:
        with self._cond:
            return self._current if self._current and self._current.labels is None else None

    def progress(self) -> dict[str, Any]:
        with self._cond:
            self._polled = time.monotonic()
            if self._closed and not self._told:
                self._told = True
                self._cond.notify_all()
            return {
                "answered": self.first + self._answered,
                "total": self.total,
                "status": self.status,
                "finished": self._closed,
                "can_undo": self._since_refit > 0 and not self._closed and not self._all_labelled(),
                "history": [{"query": n, "labels": labels} for n, labels in self.history],
                "run_dir": self.run_dir,
                "results": self.results,
            }

    def undo(self) -> tuple[int, dict[str, Any]]:
        """Takes back the last stored answer, so its query is asked again; returns the
        HTTP status and body: 200 once the store has retracted it (the labels stay in its
        `retracted` table) and the query is being asked again; 409 if there is none to
        undo (R̂ was refitted on it, or nothing was answered here yet)."""
        nothing = {"error": "nothing to undo: R̂ has already been refitted on every label given"}
        with self._cond:
            if self._all_labelled() and not self._closed:
                return 409, {
                    "error": "nothing to undo: every query is labelled and the run is "
                    "finishing; it asks nothing more"
                }
            if self._since_refit <= 0 or self._closed or self._undo in ("wanted", "raised"):
                return 409, nothing
            self._undo = "wanted"
            self._cond.notify_all()
            settled = ("done", "late")
            self._cond.wait_for(lambda: self._undo in settled or self._closed, ACK_TIMEOUT_S)
            outcome, self._undo = self._undo, None
            if outcome == "done":
                return 200, {"undone": True, "query": self._current.id if self._current else None}
            if outcome == "late":
                return 409, nothing
            return 503, {"error": "the run did not undo the label; it may have stopped"}

    def answer(self, query_id: Any, labels: Any) -> tuple[int, dict[str, Any]]:
        """Takes the labels of query `query_id`; returns the HTTP status and body.

        200 once the loop has stored them; 409 for a query that is not the one being asked
        (already answered, or unknown); 422 for labels of the wrong number or class.
        Nothing is stored unless the answer is 200.
        """
        with self._cond:
            pending = self._current
            if not isinstance(query_id, int) or isinstance(query_id, bool):
                return 422, {"error": "`query` must be the integer id of the query asked"}
            if pending is None or pending.id != query_id or pending.labels is not None:
                now = pending.id if pending is not None and pending.labels is None else None
                return 409, {
                    "error": f"query {query_id} is not the one being asked (now: {now}); "
                    "it was answered already, or never asked"
                }
            length = pending.query.length
            if (
                not isinstance(labels, list)
                or len(labels) != length
                or not all(isinstance(v, int) and not isinstance(v, bool) for v in labels)
            ):
                return 422, {"error": f"`labels` must be a list of {length} integers"}
            bad = [v for v in labels if v != ABSTAIN and not 0 <= v < self.n_classes]
            if bad:
                return 422, {
                    "error": f"unknown class {bad[0]}: use 0..{self.n_classes - 1}, or "
                    f"{ABSTAIN} to abstain"
                }
            pending.labels = np.asarray(labels, np.int32)
            self._cond.notify_all()
            self._cond.wait_for(lambda: pending.stored or self._closed, ACK_TIMEOUT_S)
            if not pending.stored:
                return 503, {"error": "the run did not store the label; it may have stopped"}
            return 200, {"stored": query_id}


@dataclass(frozen=True)
class View:
    """What the page needs from a domain: class names, keys, what each class means, and
    how to draw a query."""

    class_names: tuple[str, ...]
    keys: dict[str, int]
    """Keyboard key → class index (ABSTAIN for "can't tell")."""
    render: Callable[[Query, int], bytes]
    """PNG of transition t of a query."""
    model: Callable[[Any, LabelledSet, list[dict[str, Any]]], bytes | None] = (
        lambda ens, data, records: None
    )
    """PNG of the model's current view from (R̂, every label, the evaluations), or None."""
    meanings: dict[str, str] = field(default_factory=dict)
    """Class name → what it means in the domain, one line each (may be empty)."""

    @classmethod
    def of(cls, domain: Any, *, hints: bool = True) -> View:
        """A domain's view: its classes, `label_keys()`, `render_transition`,
        `render_model` and `class_meanings`."""
        return cls(
            tuple(domain.class_names),
            domain.label_keys(),
            lambda query, t: domain.render_transition(query, t, hints=hints),
            lambda ens, data, records: domain.render_model(ens, data, records, hints=hints),
            dict(domain.class_meanings),
        )


class ModelView:
    """The latest refitted R̂ (with the labels and evaluations it came with), drawn by the
    domain's view when a page asks, once per refit."""

    def __init__(self, view: View) -> None:
        self.view = view
        self.version = 0
        self._latest: tuple[Any, LabelledSet, list[dict[str, Any]]] | None = None
        self._drawn: tuple[int, bytes | None] = (0, None)
        self._lock = threading.Lock()

    def update(self, ens: Any, data: LabelledSet, records: list[dict[str, Any]]) -> None:
        with self._lock:
            self._latest = (ens, data, records)
            self.version += 1

    def png(self) -> bytes | None:
        """The current view (drawn at most once per refit), or None before the first fit."""
        with self._lock:
            version, latest = self.version, self._latest
            if latest is None:
                return None
            if self._drawn[0] != version:
                self._drawn = (version, self.view.model(*latest))
            return self._drawn[1]


def _host_name(host: str) -> str:
    """`host` as a `Host` header names it: lower case, an IPv6 address in brackets."""
    host = host.lower()
    return f"[{host}]" if ":" in host and not host.startswith("[") else host


def _split_host(header: str) -> tuple[str, str | None]:
    """A `Host` header's name and port (None when it gives none)."""
    header = header.strip().lower()
    name, sep, port = header.rpartition(":")
    if not sep or "]" in port or not name:
        return header, None
    return name, port


def create_app(
    desk: LabelDesk,
    view: View,
    token: str,
    model: ModelView | None = None,
    *,
    hosts: Sequence[str] = (),
) -> Any:
    """The Starlette app over `desk` (and the model's current view, when given).

    A request's `Host` header must name this machine (`localhost`, `127.0.0.1`, `[::1]`),
    the address the request reached, or one of `hosts`, with the port it reached; any
    other gets 403 (a page of another site cannot reach the app by rebinding its DNS name).
    """
    from starlette.applications import Starlette
    from starlette.concurrency import run_in_threadpool
    from starlette.requests import Request
    from starlette.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
    from starlette.routing import Route

    page = resources.files("rqst.users").joinpath("web_page.html").read_text()
    drawing = threading.Lock()  # pyplot's state is global: one figure at a time

    def render(query: Query, t: int) -> bytes:
        with drawing:
            return view.render(query, t)

    def authorised(request: Request) -> bool:
        given = request.query_params.get("token") or request.headers.get("x-rqst-token", "")
        return secrets.compare_digest(given.encode(), token.encode())

    named = {*LOCAL_HOSTS, *(_host_name(h) for h in hosts if h not in WILDCARDS)}

    def known_host(request: Request) -> bool:
        reached = request.scope.get("server") or ("", None)
        name, port = _split_host(request.headers.get("host", ""))
        if name not in named and name != _host_name(str(reached[0])):
            return False
        return port == str(reached[1]) or (port is None and reached[1] == 80)

    def guard(handler):
        async def wrapped(request: Request) -> Response:
            if not known_host(request):
                return PlainTextResponse(
                    "forbidden: the Host header names no address of this app; open the URL "
                    "the run printed",
                    status_code=403,
                )
            if not authorised(request):
                return PlainTextResponse("forbidden", status_code=403)
            return await handler(request)

        return wrapped

    async def index(request: Request) -> Response:
        return HTMLResponse(page, headers={"Cache-Control": "no-store"})

    async def state(request: Request) -> Response:
        pending = desk.current()
        query = None
        if pending is not None:
            query = {
                "id": pending.id,
                "source": pending.query.source,
                "length": pending.query.length,
            }
        body = {
            **desk.progress(),
            "model": model.version if model is not None and model.version else None,
            "query": query,
            "classes": list(view.class_names),
            "meanings": {name: view.meanings.get(name, "") for name in view.class_names},
            "keys": view.keys,
            "abstain": ABSTAIN,
        }
        return JSONResponse(body, headers={"Cache-Control": "no-store"})

    async def image(request: Request) -> Response:
        pending = desk.current()
        qid, t = request.path_params["qid"], request.path_params["t"]
        if pending is None or pending.id != qid:
            return JSONResponse({"error": f"query {qid} is not the one being asked"}, 404)
        if not 0 <= t < pending.query.length:
            return JSONResponse({"error": f"transition {t} is out of range"}, 404)
        png = await run_in_threadpool(render, pending.query, t)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def model_png(request: Request) -> Response:
        png = None if model is None else await run_in_threadpool(drawn, model)
        if png is None:
            return JSONResponse({"error": "no view of the model yet"}, 404)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    def drawn(view_of_model: ModelView) -> bytes | None:
        with drawing:
            return view_of_model.png()

    async def read_json(request: Request) -> tuple[Any, Response | None]:
        kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if kind != "application/json":
            return None, JSONResponse(
                {
                    "error": f"the body must be JSON sent as Content-Type: application/json, "
                    f"not {kind or 'no type'}"
                },
                415,
            )
        size = request.headers.get("content-length")
        if size is not None and (not size.isdigit() or int(size) > MAX_BODY):
            return None, JSONResponse({"error": f"body larger than {MAX_BODY} bytes"}, 413)
        raw = await request.body()
        if len(raw) > MAX_BODY:
            return None, JSONResponse({"error": f"body larger than {MAX_BODY} bytes"}, 413)
        try:
            return json.loads(raw), None
        except RecursionError:
            return None, JSONResponse(
                {"error": 'the body is nested too deeply: send {"query": id, "labels": [...]}'},
                400,
            )
        except ValueError as err:  # not JSON, or not UTF-8
            return None, JSONResponse({"error": f"the body must be JSON ({err})"}, 400)

    async def label(request: Request) -> Response:
        body, error = await read_json(request)
        if error is not None:
            return error
        if not isinstance(body, dict) or set(body) != {"query", "labels"}:
            return JSONResponse({"error": 'the body must be {"query": id, "labels": [...]}'}, 400)
        code, out = await run_in_threadpool(desk.answer, body["query"], body["labels"])
        return JSONResponse(out, code)

    async def undo(request: Request) -> Response:
        body, error = await read_json(request)
        if error is not None:
            return error
        if body != {}:
            return JSONResponse({"error": "the body must be {}"}, 400)
        code, out = await run_in_threadpool(desk.undo)
        return JSONResponse(out, code)

    routes = [
        Route("/", guard(index)),
        Route("/api/state", guard(state)),
        Route("/api/query/{qid:int}/{t:int}.png", guard(image)),
        Route("/api/label", guard(label), methods=["POST"]),
        Route("/api/undo", guard(undo), methods=["POST"]),
        Route("/api/model.png", guard(model_png)),
    ]
    return Starlette(routes=routes)


class WebServer:
    """uvicorn serving an app on a thread of this process."""

    def __init__(self, app: Any, host: str = "127.0.0.1", port: int = 0) -> None:
        import uvicorn

        try:
            self.sock = socket.create_server((host, port))
        except OSError as err:
            raise RuntimeError(
                f"the labelling app cannot listen on {host}:{port} ({err.strerror or err}); "
                "choose another --port (0: a free one) or --host"
            ) from None
        self.host, self.port = host, self.sock.getsockname()[1]
        config = uvicorn.Config(app, log_level="warning", lifespan="off", access_log=False)
        self.server = uvicorn.Server(config)
        self.thread = threading.Thread(
            target=self.server.run, kwargs={"sockets": [self.sock]}, daemon=True
        )

    def start(self) -> None:
        self.thread.start()
        while not self.server.started and self.thread.is_alive():
            threading.Event().wait(0.01)
        if not self.server.started:
            self.sock.close()
            raise RuntimeError(f"the labelling app on {self.host}:{self.port} failed to start")

    def stop(self) -> None:
        self.server.should_exit = True
        if self.thread.is_alive():
            self.thread.join(timeout=5)
        self.sock.close()


class WebUser(User):
    """Labels queries through the browser (see the module's docstring).

    Args:
        view: the domain's classes, keys and renderer.
        first / total: queries already answered (on resume) and in the whole run.
        host / port: where to listen (port 0: a free one).
        browser: open the page in a browser when one can be found.
        say: prints a line (default: to stderr).
        run_dir: the run's directory as the person named it, shown when the run ends.
        history: the run's answers before this process, as (query number, labels).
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
        history: Sequence[tuple[int, list[int]]] = (),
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
