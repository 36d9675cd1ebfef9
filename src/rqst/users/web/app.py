"""The page's app (Starlette): the routes over a desk, a view of the domain and of the
model, guarded by the run's token and the Host header.

A comparison is shown as one image of both sides (the domain's `render_pair`, e.g. nav's
two paths on one map) or, where the domain draws none, as the two sides' transitions side
by side (`/api/pair/ID/a/T.png`, `/api/pair/ID/b/T.png`), which the page plays in step."""

from __future__ import annotations

import json
import secrets
import threading
from collections.abc import Awaitable, Callable, Sequence
from dataclasses import dataclass, field
from importlib import resources
from typing import Any

from starlette.applications import Starlette
from starlette.concurrency import run_in_threadpool
from starlette.requests import Request
from starlette.responses import HTMLResponse, JSONResponse, PlainTextResponse, Response
from starlette.routing import Route

from rqst.types import ABSTAIN, COMPARISON_ANSWERS, LabelledSet, Pair, Query
from rqst.users.web.desk import (
    LOCAL_HOSTS,
    MAX_BODY,
    WILDCARDS,
    LabelDesk,
)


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
    render_pair: Callable[[Pair], bytes | None] = lambda pair: None
    """PNG of a comparison's two sides together, or None: the page shows each side's
    transitions (`render`) side by side."""

    @classmethod
    def of(cls, domain: Any, *, hints: bool = True) -> View:
        """A domain's view: its classes, `label_keys()`, `render_transition`,
        `render_model`, `class_meanings` and `render_pair`."""
        return cls(
            tuple(domain.class_names),
            domain.label_keys(),
            lambda query, t: domain.render_transition(query, t, hints=hints),
            lambda ens, data, records: domain.render_model(ens, data, records, hints=hints),
            dict(domain.class_meanings),
            lambda pair: domain.render_pair(pair, hints=hints),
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


class _Routes:
    """The app's routes over one desk: what the page reads (the page, the state, a query's
    image, the model's view) and what it sends (a label, an undo), each behind `guard`."""

    def __init__(
        self, desk: LabelDesk, view: View, token: str, model: ModelView | None, hosts: Sequence[str]
    ) -> None:
        self.desk, self.view, self.token, self.model = desk, view, token, model
        self.page = resources.files("rqst.users").joinpath("web_page.html").read_text()
        self.drawing = threading.Lock()  # pyplot's state is global: one figure at a time
        self.named = {*LOCAL_HOSTS, *(_host_name(h) for h in hosts if h not in WILDCARDS)}
        self._pair_png: tuple[int, bytes | None] | None = None
        """The current comparison's one image (its query id, and the PNG or None)."""

    def authorised(self, request: Request) -> bool:
        given = request.query_params.get("token") or request.headers.get("x-rqst-token", "")
        return secrets.compare_digest(given.encode(), self.token.encode())

    def known_host(self, request: Request) -> bool:
        reached = request.scope.get("server") or ("", None)
        name, port = _split_host(request.headers.get("host", ""))
        if name not in self.named and name != _host_name(str(reached[0])):
            return False
        return port == str(reached[1]) or (port is None and reached[1] == 80)

    def guard(self, handler: Callable[[Request], Awaitable[Response]]) -> Any:
        async def wrapped(request: Request) -> Response:
            if not self.known_host(request):
                return PlainTextResponse(
                    "forbidden: the Host header names no address of this app; open the URL "
                    "the run printed",
                    status_code=403,
                )
            if not self.authorised(request):
                return PlainTextResponse("forbidden", status_code=403)
            return await handler(request)

        return wrapped

    def render(self, query: Query, t: int) -> bytes:
        with self.drawing:
            return self.view.render(query, t)

    def pair_png(self, pending: Any) -> bytes | None:
        """The comparison's one image, drawn once (None: the domain draws none); the page
        is told which images it must fetch before it may answer."""
        with self.drawing:
            if self._pair_png is None or self._pair_png[0] != pending.id:
                self._pair_png = (pending.id, self.view.render_pair(pending.query))
            png = self._pair_png[1]
        steps = pending.query.steps
        images = {"pair"} if png is not None else {(s, t) for s in "ab" for t in range(steps)}
        self.desk.expect(pending.id, images)
        return png

    def drawn(self, view_of_model: ModelView) -> bytes | None:
        with self.drawing:
            return view_of_model.png()

    async def index(self, request: Request) -> Response:
        return HTMLResponse(self.page, headers={"Cache-Control": "no-store"})

    async def state(self, request: Request) -> Response:
        desk, view, model = self.desk, self.view, self.model
        pending = desk.current()
        query: dict[str, Any] | None = None
        if pending is not None:
            query = {
                "id": pending.id,
                "source": pending.query.source,
                "length": pending.query.length,
            }
            if isinstance(pending.query, Pair):  # drawn when its image is asked for
                query["pair"] = {"steps": pending.query.steps}
        body = {
            **desk.progress(),
            "model": model.version if model is not None and model.version else None,
            "query": query,
            "classes": list(view.class_names),
            "meanings": {name: view.meanings.get(name, "") for name in view.class_names},
            "keys": view.keys,
            "abstain": ABSTAIN,
            "answers": {str(code): word for code, word in COMPARISON_ANSWERS.items()},
        }
        return JSONResponse(body, headers={"Cache-Control": "no-store"})

    async def image(self, request: Request) -> Response:
        pending = self.desk.current()
        qid, t = request.path_params["qid"], request.path_params["t"]
        if pending is None or pending.id != qid or isinstance(pending.query, Pair):
            return JSONResponse({"error": f"query {qid} is not the one being asked"}, 404)
        if not 0 <= t < pending.query.length:
            return JSONResponse({"error": f"transition {t} is out of range"}, 404)
        png = await run_in_threadpool(self.render, pending.query, t)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def pair_image(self, request: Request) -> Response:
        """A comparison's one image of both sides; 404 with `sides` where the domain draws
        none (the page then fetches each side's transitions)."""
        pending = self.desk.current()
        qid = request.path_params["qid"]
        if pending is None or pending.id != qid or not isinstance(pending.query, Pair):
            return JSONResponse({"error": f"comparison {qid} is not the one being asked"}, 404)
        png = await run_in_threadpool(self.pair_png, pending)
        if png is None:
            return JSONResponse(
                {"error": "this domain shows a comparison's sides apart", "sides": True}, 404
            )
        self.desk.shown(qid, "pair")
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def side_image(self, request: Request) -> Response:
        """Transition t of side `a` or `b` of a comparison."""
        pending = self.desk.current()
        qid, side, t = (request.path_params[k] for k in ("qid", "side", "t"))
        if pending is None or pending.id != qid or not isinstance(pending.query, Pair):
            return JSONResponse({"error": f"comparison {qid} is not the one being asked"}, 404)
        if side not in ("a", "b") or not 0 <= t < pending.query.steps:
            return JSONResponse({"error": f"comparison {qid} has no image {side}/{t}"}, 404)
        await run_in_threadpool(self.pair_png, pending)  # which images the page must fetch
        query = pending.query.a if side == "a" else pending.query.b
        png = await run_in_threadpool(self.render, query, t)
        self.desk.shown(qid, (side, t))
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def model_png(self, request: Request) -> Response:
        png = None if self.model is None else await run_in_threadpool(self.drawn, self.model)
        if png is None:
            return JSONResponse({"error": "no view of the model yet"}, 404)
        return Response(png, media_type="image/png", headers={"Cache-Control": "no-store"})

    async def label(self, request: Request) -> Response:
        body, error = await read_json(request)
        if error is not None:
            return error
        if not isinstance(body, dict) or set(body) != {"query", "labels"}:
            return JSONResponse({"error": 'the body must be {"query": id, "labels": [...]}'}, 400)
        code, out = await run_in_threadpool(self.desk.answer, body["query"], body["labels"])
        return JSONResponse(out, code)

    async def compare(self, request: Request) -> Response:
        body, error = await read_json(request)
        if error is not None:
            return error
        if not isinstance(body, dict) or set(body) != {"query", "answer"}:
            return JSONResponse({"error": 'the body must be {"query": id, "answer": code}'}, 400)
        code, out = await run_in_threadpool(self.desk.compare, body["query"], body["answer"])
        return JSONResponse(out, code)

    async def undo(self, request: Request) -> Response:
        body, error = await read_json(request)
        if error is not None:
            return error
        if body != {}:
            return JSONResponse({"error": "the body must be {}"}, 400)
        code, out = await run_in_threadpool(self.desk.undo)
        return JSONResponse(out, code)


async def read_json(request: Request) -> tuple[Any, Response | None]:
    """A request's JSON body, or the response refusing it: not sent as JSON (415), larger
    than MAX_BODY (413), malformed or nested too deeply (400)."""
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
    r = _Routes(desk, view, token, model, hosts)
    routes = [
        Route("/", r.guard(r.index)),
        Route("/api/state", r.guard(r.state)),
        Route("/api/query/{qid:int}/{t:int}.png", r.guard(r.image)),
        Route("/api/pair/{qid:int}.png", r.guard(r.pair_image)),
        Route("/api/pair/{qid:int}/{side:str}/{t:int}.png", r.guard(r.side_image)),
        Route("/api/label", r.guard(r.label), methods=["POST"]),
        Route("/api/compare", r.guard(r.compare), methods=["POST"]),
        Route("/api/undo", r.guard(r.undo), methods=["POST"]),
        Route("/api/model.png", r.guard(r.model_png)),
    ]
    return Starlette(routes=routes)
