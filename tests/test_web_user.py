"""The browser labelling app (`--user web`): its HTTP API, its safety, and a whole run
through it equal to the simulated user's."""

from __future__ import annotations

import contextlib
import csv
import json
import logging
import time
from dataclasses import replace

import httpx
import numpy as np
import pytest

from rqst.configs import fingerprint
from rqst.domain import default_keys
from rqst.loop import Undo
from rqst.runner import build_domain, execute, resume
from rqst.store import LabelStore
from rqst.types import ABSTAIN, EQUAL, PREFER_A, PREFER_B, Pair, Query
from rqst.users.web import (
    MAX_BODY,
    DeskClosed,
    LabelDesk,
    ModelView,
    View,
    WebServer,
    WebUser,
    create_app,
)
from tests.conftest import tiny_nav_config
from tests.threads import Helper, wait_until

PNG = b"\x89PNG\r\n\x1a\n"
JSON = {"Content-Type": "application/json"}


def query(length: int = 2) -> Query:
    x = np.zeros((length, 2), np.float32)
    return Query(features=x, embeds=x, states=np.zeros((length + 1, 2), np.float32), source="u")


def view() -> View:
    names = ("unsafe", "neutral", "good")
    return View(names, default_keys(names), lambda q, t: PNG + bytes([t]))


class Loop:
    """Stands in for the loop's thread: asks one query (or comparison), stores what comes
    back."""

    def __init__(self, desk: LabelDesk, q: Query | Pair) -> None:
        self.desk, self.got = desk, None
        self.thread = Helper(self.run, q)
        wait_until(lambda: desk.current() is not None, "the query to be asked", check=self.thread)

    def run(self, q: Query | Pair) -> None:
        try:
            self.got = self.desk.ask_pair(q) if isinstance(q, Pair) else self.desk.ask(q)
        except DeskClosed:
            return  # the test ended without answering
        self.desk.stored()


@pytest.fixture
def app():
    """A desk and a client of the real server over it (uvicorn on a thread)."""
    desk = LabelDesk(3, first=4, total=10)
    server = WebServer(create_app(desk, view(), "s3cret"))
    server.start()
    with httpx.Client(base_url=f"http://127.0.0.1:{server.port}", timeout=10) as client:
        yield desk, client
    desk.close()
    server.stop()


def test_every_request_needs_the_token(app):
    desk, client = app
    Loop(desk, query())
    for path in ("/", "/api/state", "/api/query/5/0.png"):
        assert client.get(path).status_code == 403
        assert client.get(path + "?token=wrong").status_code == 403
        assert client.get(path, headers={"X-Rqst-Token": "s3cret"}).status_code == 200
    r = client.post("/api/label?token=nope", json={"query": 5, "labels": [1, 1]})
    assert r.status_code == 403 and r.text == "forbidden" and desk.current() is not None


def test_state_image_and_an_acknowledged_label(app):
    desk, client = app
    loop = Loop(desk, query())
    s = client.get("/api/state?token=s3cret").json()
    assert s["query"] == {"id": 5, "source": "u", "length": 2}  # ids go on after resume
    assert s["answered"] == 4 and s["total"] == 10 and s["classes"][2] == "good"
    assert s["keys"]["g"] == 2 and s["keys"]["a"] == ABSTAIN
    r = client.get("/api/query/5/1.png?token=s3cret")
    assert r.status_code == 200 and r.content == PNG + b"\x01"
    assert r.headers["content-type"] == "image/png"
    assert client.get("/api/query/5/2.png?token=s3cret").status_code == 404
    assert client.get("/api/query/6/0.png?token=s3cret").status_code == 404
    r = client.post("/api/label?token=s3cret", json={"query": 5, "labels": [2, ABSTAIN]})
    assert r.status_code == 200 and r.json() == {"stored": 5}
    loop.thread.join(5)
    assert loop.got.tolist() == [2, ABSTAIN]
    assert client.get("/api/state?token=s3cret").json()["answered"] == 5


@pytest.mark.parametrize(
    ("body", "status", "message"),
    [
        ({"query": 9, "labels": [1, 1]}, 409, "not the one being asked"),
        ({"query": 5, "labels": [1]}, 422, "list of 2 integers"),
        ({"query": 5, "labels": [1, 3]}, 422, "unknown class 3"),
        ({"query": 5, "labels": [1, -2]}, 422, "unknown class -2"),
        ({"query": 5, "labels": [1, True]}, 422, "list of 2 integers"),
        ({"query": "5", "labels": [1, 1]}, 422, "integer id"),
        ({"query": 5}, 400, "the body must be"),
        ({"query": 5, "labels": [1, 1], "extra": 0}, 400, "the body must be"),
    ],
)
def test_a_bad_label_is_refused_and_nothing_is_stored(app, body, status, message):
    desk, client = app
    loop = Loop(desk, query())
    r = client.post("/api/label?token=s3cret", json=body)
    assert r.status_code == status and message in r.json()["error"]
    assert loop.got is None and desk.current().id == 5  # still asked, nothing taken


def test_malformed_and_oversized_bodies_are_refused(app):
    desk, client = app
    loop = Loop(desk, query())
    r = client.post("/api/label?token=s3cret", content=b"{not json", headers=JSON)
    assert r.status_code == 400
    r = client.post(
        "/api/label?token=s3cret", content=b"[" + b"1," * MAX_BODY + b"1]", headers=JSON
    )
    assert r.status_code == 413
    assert loop.got is None and desk.current().id == 5


def test_two_tabs_the_first_answer_wins(app):
    desk, client = app
    loop = Loop(desk, query())
    first = client.post("/api/label?token=s3cret", json={"query": 5, "labels": [0, 0]})
    second = client.post("/api/label?token=s3cret", json={"query": 5, "labels": [2, 2]})
    assert first.status_code == 200 and second.status_code == 409
    loop.thread.join(5)
    assert loop.got.tolist() == [0, 0]


def person(
    user: WebUser,
    domain,
    stop_after: int | None = None,
    *,
    undo_at: int | None = None,
    refused_undo_at: tuple[int, ...] = (),
) -> Helper:
    """A "person" answering through the HTTP API with the domain's true labels; with
    `undo_at`, that query is first answered wrongly and the answer undone; before the
    queries in `refused_undo_at` an undo is asked for and must be refused (409)."""

    def answer() -> None:
        base = user.url.split("/?")[0]  # an undo may wait for a round's replay: no 5 s limit
        with httpx.Client(base_url=base, params={"token": user.token}, timeout=90) as c:
            answered = 0
            undone = set()
            deadline = time.monotonic() + 300  # the whole run's answers, never forever
            while True:
                assert time.monotonic() < deadline, f"the run never finished: {answered} answers"
                try:
                    s = c.get("/api/state").json()
                except httpx.TransportError:
                    return  # the run ended and the server stopped
                if s["finished"]:
                    return
                pending = user.desk.current()
                if s["query"] is None or pending is None or pending.id != s["query"]["id"]:
                    time.sleep(0.005)
                    continue
                assert c.get(f"/api/query/{pending.id}/0.png").content.startswith(PNG)
                labels = domain.true_labels(pending.query).tolist()
                if answered in refused_undo_at and answered not in undone:
                    undone.add(answered)
                    assert not s["can_undo"]
                    r = c.post("/api/undo", json={})
                    assert r.status_code == 409 and "nothing to undo" in r.text, r.text
                if answered == undo_at and answered not in undone:
                    undone.add(answered)
                    wrong = [(v + 1) % domain.n_classes for v in labels]
                    r = c.post("/api/label", json={"query": pending.id, "labels": wrong})
                    assert r.status_code == 200, r.text
                    assert c.get("/api/state").json()["can_undo"]
                    r = c.post("/api/undo", json={})
                    assert r.status_code == 200, r.text
                    continue  # the same query is asked again, under a new id
                r = c.post("/api/label", json={"query": pending.id, "labels": labels})
                assert r.status_code == 200, r.text
                answered += 1
                if stop_after is not None and answered == stop_after:
                    user.desk.close("stopped")  # as if the process were killed here
                    return

    # A failed assertion closes the desk, so the run the test waits on ends at once; the
    # test's `join()` then raises it.
    return Helper(answer, on_fail=lambda: user.desk.close("the test's person failed"))


def test_a_run_labelled_in_the_browser_equals_the_simulated_one_and_resumes(tmp_path):
    simulated = execute(tiny_nav_config(tmp_path / "sim"))
    config = replace(tiny_nav_config(tmp_path / "web"), user="web", browser=False)
    domain = build_domain(config)
    lines: list[str] = []
    user = WebUser(_view(domain), total=8, browser=False, say=lines.append)
    assert user.url.startswith("http://127.0.0.1:") and any(user.token in x for x in lines)
    helper = person(user, domain, stop_after=3, undo_at=1)
    try:
        with pytest.raises(KeyboardInterrupt):
            execute(config, domain=domain, user=user)
    finally:
        helper.join(10)
    store = LabelStore(tmp_path / "web" / "labels.sqlite", fingerprint(config), read_only=True)
    assert store.count() == 3 * config.loop.synthesis.length  # every acknowledged label kept
    ((it, slot, _, undone, who),) = store.retracted()  # the undone answer is kept apart
    (kept,) = [lab for i, k, _, lab in store.records() if (i, k) == (it, slot)]
    assert (it, slot, who) == (0, 1, "web") and undone.tolist() != kept.tolist()
    # Resumed: nothing of this process to undo; after the 4th query's refit, nothing either.
    user = WebUser(_view(domain), first=3, total=8, browser=False, say=lines.append)
    helper = person(user, domain, refused_undo_at=(0, 1))
    try:
        resumed = resume(tmp_path / "web", user=user)
    finally:
        helper.join(10)
    strip = lambda rs: [{k: v for k, v in r.items() if not k.startswith("time/")} for r in rs]
    assert strip(resumed.records) == strip(simulated.records)
    a = json.loads((tmp_path / "web" / "done.json").read_text())
    b = json.loads((tmp_path / "sim" / "done.json").read_text())
    assert {k: v for k, v in a.items() if not k.startswith("time/")} == {
        k: v for k, v in b.items() if not k.startswith("time/")
    }
    with pytest.raises(httpx.TransportError):  # the server stopped with the run
        httpx.get(user.url, timeout=1)

    # `rqst labels export`: every query and label, and who answered it.
    from rqst.cli import main

    out = tmp_path / "labels.csv"
    assert main(["labels", "export", str(tmp_path / "web"), "--out", str(out)]) == 0
    with out.open() as f:
        rows = list(csv.DictReader(f))
    assert {r["answered_by"] for r in rows if r["iteration"] == "-1"} == {"simulated"}
    asked = [r for r in rows if r["iteration"] != "-1" and r["retracted"] == "False"]
    assert len(asked) == 8 * config.loop.synthesis.length
    assert [(r["iteration"], r["slot"]) for r in rows if r["retracted"] == "True"] == [("0", "1")]
    assert {r["answered_by"] for r in asked} == {"web"}
    assert {r["class"] for r in rows} <= {"unsafe", "neutral", "good"}
    out = tmp_path / "labels.jsonl"
    assert (
        main(["labels", "export", str(tmp_path / "web"), "--format", "jsonl", "--out", str(out)])
        == 0
    )
    lines = [json.loads(x) for x in out.read_text().splitlines()]
    assert len(lines) == len({(r["iteration"], r["slot"], r["retracted"]) for r in rows})
    assert all(len(x["labels"]) == len(x["classes"]) for x in lines)
    assert main(["labels", "export", str(tmp_path)]) == 1  # not a run directory


def test_a_port_in_use_is_a_clear_error(app):
    desk, client = app
    port = int(str(client.base_url).rsplit(":", 1)[1].strip("/"))
    with pytest.raises(RuntimeError, match=r"cannot listen on 127\.0\.0\.1:\d+ .*another --port"):
        WebServer(create_app(desk, view(), "t"), port=port)


def test_listening_beyond_this_machine_warns():
    lines: list[str] = []
    user = WebUser(view(), host="0.0.0.0", browser=False, say=lines.append)
    try:
        assert "warning" in lines[0] and "0.0.0.0" in lines[0]
        assert httpx.get(user.url.replace("?token=", "?token=x"), timeout=5).status_code == 403
    finally:
        user.close()


def _view(domain) -> View:
    return View.of(domain)


def test_the_model_view_is_drawn_once_per_refit():
    drawn: list[int] = []

    def model(ens, data, records):
        drawn.append(len(records))
        return PNG + bytes([len(records)])

    names = ("unsafe", "neutral", "good")
    view_of_model = ModelView(View(names, default_keys(names), lambda q, t: PNG, model))
    desk = LabelDesk(3)
    server = WebServer(create_app(desk, view_of_model.view, "tok", view_of_model))
    server.start()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{server.port}", params={"token": "tok"}) as c:
            assert c.get("/api/state").json()["model"] is None
            assert c.get("/api/model.png").status_code == 404  # before the first fit
            view_of_model.update(None, None, [{}])
            assert c.get("/api/state").json()["model"] == 1
            assert c.get("/api/model.png").content == PNG + b"\x01"
            assert c.get("/api/model.png").content == PNG + b"\x01"
            view_of_model.update(None, None, [{}, {}])
            assert c.get("/api/state").json()["model"] == 2
            assert c.get("/api/model.png").content == PNG + b"\x02"
        wrong = httpx.get(f"http://127.0.0.1:{server.port}/api/model.png?token=x", timeout=5)
        assert wrong.status_code == 403
        assert drawn == [1, 2]
    finally:
        desk.close()
        server.stop()


def test_undo_with_nothing_to_undo_is_refused(app):
    _, client = app
    r = client.post("/api/undo?token=s3cret", json={})
    assert r.status_code == 409 and "nothing to undo" in r.json()["error"]
    assert client.post("/api/undo?token=s3cret", content=b"[1]", headers=JSON).status_code == 400
    assert client.post("/api/undo", json={}).status_code == 403


class Errors(logging.Handler):
    """Collects the server's error log (where a traceback would go)."""

    def __init__(self) -> None:
        super().__init__(logging.ERROR)
        self.records: list[logging.LogRecord] = []

    def emit(self, record: logging.LogRecord) -> None:
        self.records.append(record)


def test_a_deeply_nested_body_is_a_400_and_no_traceback(app):
    desk, client = app
    loop = Loop(desk, query())
    errors = Errors()
    logger = logging.getLogger("uvicorn.error")
    logger.addHandler(errors)
    try:
        for body in (b"[" * 60_000, b"[" * 30_000 + b"]" * 30_000):
            for path in ("/api/label", "/api/undo"):
                r = client.post(path + "?token=s3cret", content=body, headers=JSON)
                assert r.status_code == 400 and "nested too deeply" in r.json()["error"]
    finally:
        logger.removeHandler(errors)
    assert errors.records == []
    assert loop.got is None and desk.current().id == 5


@pytest.mark.parametrize("kind", ["text/plain", "application/x-www-form-urlencoded", None])
def test_a_body_not_sent_as_json_is_refused(app, kind):
    desk, client = app
    loop = Loop(desk, query())
    headers = {"Content-Type": kind} if kind else {}
    body = json.dumps({"query": 5, "labels": [1, 1]}).encode()
    r = client.post("/api/label?token=s3cret", content=body, headers=headers)
    assert r.status_code == 415 and "application/json" in r.json()["error"]
    assert loop.got is None and desk.current().id == 5
    typed = {"Content-Type": "application/json; charset=utf-8"}  # a parameter is fine
    r = client.post("/api/label?token=s3cret", content=body, headers=typed)
    assert r.status_code == 200  # the same body as JSON is taken
    loop.thread.join(5)
    assert loop.got.tolist() == [1, 1]


def test_a_foreign_host_header_is_refused(app):
    desk, client = app
    Loop(desk, query())
    port = int(str(client.base_url).rsplit(":", 1)[1].strip("/"))
    for host in ("evil.example", f"evil.example:{port}", "127.0.0.1:1", "localhost", "[::1"):
        for path in ("/?token=s3cret", "/api/state?token=s3cret"):
            r = client.get(path, headers={"Host": host})
            assert r.status_code == 403 and "Host header" in r.text, host
        r = client.post(
            "/api/label?token=s3cret", json={"query": 5, "labels": [1, 1]}, headers={"Host": host}
        )
        assert r.status_code == 403 and desk.current() is not None
    for host in (f"127.0.0.1:{port}", f"localhost:{port}", f"LocalHost:{port}", f"[::1]:{port}"):
        assert client.get("/api/state?token=s3cret", headers={"Host": host}).status_code == 200


def test_a_named_host_is_accepted_with_its_port():
    desk = LabelDesk(3)
    server = WebServer(create_app(desk, view(), "tok", hosts=("labeller.lan",)))
    server.start()
    try:
        url = f"http://127.0.0.1:{server.port}/api/state?token=tok"
        ok = httpx.get(url, headers={"Host": f"labeller.lan:{server.port}"}, timeout=5)
        assert ok.status_code == 200
        other = httpx.get(url, headers={"Host": f"other.lan:{server.port}"}, timeout=5)
        assert other.status_code == 403
    finally:
        desk.close()
        server.stop()


def test_the_page_gets_class_meanings_and_the_last_answers():
    names = ("unsafe", "neutral", "good")
    meanings = {"unsafe": "in the trap", "good": "in the goal"}
    shown = View(names, default_keys(names), lambda q, t: PNG, meanings=meanings)
    desk = LabelDesk(3, first=6, total=20, history=[(n, [1]) for n in range(1, 7)][-5:])
    server = WebServer(create_app(desk, shown, "tok"))
    server.start()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{server.port}", params={"token": "tok"}) as c:
            s = c.get("/api/state").json()
            assert s["meanings"] == {"unsafe": "in the trap", "neutral": "", "good": "in the goal"}
            assert [h["query"] for h in s["history"]] == [2, 3, 4, 5, 6]
            for labels in ([2, 2], [0, ABSTAIN]):
                loop = Loop(desk, query())
                pending = desk.current().id
                r = c.post("/api/label", json={"query": pending, "labels": labels})
                assert r.status_code == 200
                loop.thread.join(5)
            s = c.get("/api/state").json()
            assert s["history"][-2:] == [
                {"query": 7, "labels": [2, 2]},
                {"query": 8, "labels": [0, ABSTAIN]},
            ]
            assert len(s["history"]) == 5
            # An undone answer leaves the list: its query is asked again, as the same number.

            def ask_again() -> None:
                with contextlib.suppress(DeskClosed):
                    desk.ask(query())

            asked = Helper(ask_again, start=False)
            undone: list[int] = []
            undoing = Helper(lambda: undone.append(c.post("/api/undo", json={}).status_code))
            with pytest.raises(Undo):  # the loop's side: replays, then asks again
                desk.ask(query())
            asked.start()
            undoing.join(5)
            assert undone == [200]
            s = c.get("/api/state").json()
            assert s["history"][-1] == {"query": 7, "labels": [2, 2]}
            assert s["answered"] == 7
    finally:
        desk.close()
        server.stop()


@pytest.mark.parametrize(
    "domain",
    [
        "rqst.domains.nav.domain:NavDomain",
        "rqst.domains.mnist.domain:MnistDomain",
        "rqst.domains.carracing.domain:CarRacingDomain",
    ],
)
def test_every_domain_says_what_its_classes_mean(domain):
    import importlib

    module, name = domain.split(":")
    cls = getattr(importlib.import_module(module), name)
    assert set(cls.class_meanings) == set(cls.class_names)
    assert all(m and "\n" not in m for m in cls.class_meanings.values())


def test_after_the_last_label_nothing_can_be_undone_and_the_page_says_why():
    desk = LabelDesk(3, first=4, total=5)
    server = WebServer(create_app(desk, view(), "tok"))
    server.start()
    try:
        with httpx.Client(base_url=f"http://127.0.0.1:{server.port}", params={"token": "tok"}) as c:
            loop = Loop(desk, query())  # the run's last query
            r = c.post("/api/label", json={"query": 5, "labels": [2, 2]})
            assert r.status_code == 200
            loop.thread.join(5)
            s = c.get("/api/state").json()  # refitting and evaluating for the last time
            assert s["answered"] == 5 and not s["finished"] and s["query"] is None
            assert "every query is labelled (5 of 5)" in s["status"]
            assert "final evaluation" in s["status"] and "next query" not in s["status"]
            assert not s["can_undo"]  # the loop asks nothing more: nothing can be undone
            r = c.post("/api/undo", json={}, timeout=5)
            assert r.status_code == 409 and "every query is labelled" in r.json()["error"]
            desk.refitted()
            assert "saving the results" in c.get("/api/state").json()["status"]
    finally:
        desk.close()
        server.stop()


def test_a_finished_run_tells_the_page_where_its_results_are():
    user = WebUser(view(), total=0, browser=False, say=lambda line: None, run_dir="runs/by-hand")
    with httpx.Client(base_url=user.url.split("/?")[0], params={"token": user.token}) as c:
        assert c.get("/api/state").json()["run_dir"] == "runs/by-hand"
        closing = Helper(user.close)  # the run's results written
        s = wait_until(
            lambda: (state := c.get("/api/state").json())["finished"] and state,
            "the page to be told the run finished",
        )
        closing.join(5)
    assert s["results"] == "runs/by-hand/done.json" and not s["can_undo"]
    assert "finished" in s["status"] and "runs/by-hand/done.json" in s["status"]


def pair(steps: int = 2) -> Pair:
    return Pair(query(steps), query(steps), source="pu")


def fetch_sides(client, qid: int, steps: int = 2) -> None:
    """Fetches every frame of both sides, as the page does before it answers."""
    for side in "ab":
        for t in range(steps):
            r = client.get(f"/api/pair/{qid}/{side}/{t}.png?token=s3cret")
            assert r.status_code == 200 and r.content == PNG + bytes([t])


def test_a_comparison_is_answered_only_once_both_sides_have_been_shown(app):
    desk, client = app
    loop = Loop(desk, pair())
    s = client.get("/api/state?token=s3cret").json()
    assert s["query"] == {"id": 5, "source": "pu", "length": 1, "pair": {"steps": 2}}
    assert s["status"] == "waiting for your comparison" and s["answers"]["-1"] == "can't tell"
    r = client.get("/api/pair/5.png?token=s3cret")  # no one image: the page shows the sides
    assert r.status_code == 404 and r.json()["sides"] is True
    for missing in ("/api/pair/6.png", "/api/pair/5/c/0.png", "/api/pair/5/a/2.png"):
        assert client.get(missing + "?token=s3cret").status_code == 404
    assert client.get("/api/query/5/0.png?token=s3cret").status_code == 404  # not a label query
    client.get("/api/pair/5/a/0.png?token=s3cret")
    client.get("/api/pair/5/a/1.png?token=s3cret")
    client.get("/api/pair/5/b/0.png?token=s3cret")
    r = client.post("/api/compare?token=s3cret", json={"query": 5, "answer": PREFER_B})
    assert r.status_code == 409 and "not shown yet" in r.json()["error"]  # B's last frame
    assert loop.got is None and desk.current().id == 5
    fetch_sides(client, 5)
    r = client.post("/api/compare?token=s3cret", json={"query": 5, "answer": PREFER_B})
    assert r.status_code == 200 and r.json() == {"stored": 5}
    loop.thread.join(5)
    assert loop.got == PREFER_B
    s = client.get("/api/state?token=s3cret").json()
    assert s["answered"] == 5 and s["history"][-1] == {"query": 5, "compared": "B"}
    again = client.post("/api/compare?token=s3cret", json={"query": 5, "answer": PREFER_A})
    assert again.status_code == 409 and "not the one being asked" in again.json()["error"]


BAD_ANSWERS = [
    ({"query": 9, "answer": 0}, 409, "not the one being asked"),
    ({"query": 5, "answer": 3}, 422, "`answer` must be one of 0 (A), 1 (B), 2 (equal)"),
    ({"query": 5, "answer": -2}, 422, "-1 (can't tell); got -2"),
    ({"query": 5, "answer": True}, 422, "got True"),
    ({"query": 5, "answer": 1.0}, 422, "got 1.0"),
    ({"query": 5, "answer": "A"}, 422, "got 'A'"),
    ({"query": 5, "answer": [0]}, 422, "got [0]"),
    ({"query": "5", "answer": 0}, 422, "integer id"),
    ({"query": 5}, 400, "the body must be"),
    ({"query": 5, "labels": [0]}, 400, "the body must be"),
    ({"query": 5, "answer": 0, "extra": 0}, 400, "the body must be"),
]


def test_a_bad_comparison_answer_is_refused_and_nothing_is_stored(app):
    desk, client = app
    loop = Loop(desk, pair())
    client.get("/api/state?token=s3cret")
    fetch_sides(client, 5)
    for body, status, message in BAD_ANSWERS:
        r = client.post("/api/compare?token=s3cret", json=body)
        assert r.status_code == status and message in r.json()["error"], (body, r.text)
        assert loop.got is None and desk.current().id == 5  # still asked, nothing taken


def test_a_comparison_and_a_label_query_take_only_their_own_answers(app):
    desk, client = app
    loop = Loop(desk, pair())
    client.get("/api/state?token=s3cret")
    fetch_sides(client, 5)
    r = client.post("/api/label?token=s3cret", json={"query": 5, "labels": [0]})
    assert r.status_code == 409 and "is a comparison" in r.json()["error"]
    r = client.post("/api/compare?token=s3cret", content=b"{not json", headers=JSON)
    assert r.status_code == 400
    r = client.post("/api/compare?token=s3cret", content=b'{"query": 5, "answer": 0}')
    assert r.status_code == 415
    for token in ("", "?token=wrong"):
        r = client.post("/api/compare" + token, json={"query": 5, "answer": 0})
        assert r.status_code == 403
    assert client.get("/api/pair/5/a/0.png").status_code == 403
    assert loop.got is None and desk.current().id == 5
    r = client.post("/api/compare?token=s3cret", json={"query": 5, "answer": ABSTAIN})
    assert r.status_code == 200
    loop.thread.join(5)
    assert loop.got == ABSTAIN
    Loop(desk, query())  # a label query: no comparison's answer is taken for it
    r = client.post("/api/compare?token=s3cret", json={"query": 6, "answer": 0})
    assert r.status_code == 409 and "asks for labels" in r.json()["error"]
    assert desk.current().id == 6


def test_a_comparison_drawn_as_one_image_is_answered_in_the_browser_and_undone():
    names = ("unsafe", "neutral", "good")
    drawn: list[str] = []

    def both(p: Pair) -> bytes:
        drawn.append(p.source)
        return PNG + b"AB"

    shown = View(names, default_keys(names), lambda q, t: PNG, render_pair=both)
    user = WebUser(shown, first=2, total=6, browser=False, say=lambda line: None)
    got: list[list[int]] = []
    answers = iter([EQUAL, PREFER_A])

    def loop() -> None:
        with contextlib.suppress(KeyboardInterrupt):
            got.append(user.compare([pair()]))
            user.stored()
            try:
                got.append(user.compare([pair()]))
            except Undo:  # the loop retracts the last comparison and asks it again
                got.append(user.compare([pair()]))
            user.stored()

    thread = Helper(loop, on_fail=lambda: user.desk.close("failed"))
    try:
        with httpx.Client(base_url=user.url.split("/?")[0], params={"token": user.token}) as c:
            for n in (3, 4):
                s = wait_until(
                    lambda n=n: (
                        (st := c.get("/api/state").json())["query"]
                        and st["query"]["id"] == n
                        and st
                    ),
                    f"comparison {n} to be asked",
                )
                assert s["query"]["pair"] == {"steps": 2}
                r = c.post("/api/compare", json={"query": n, "answer": 0})
                assert r.status_code == 409 and "not shown yet" in r.text
                assert c.get(f"/api/pair/{n}.png").content == PNG + b"AB"
                if n == 4:
                    r = c.post("/api/undo", json={})  # takes back comparison 3's "equal"
                    assert r.status_code == 200 and r.json() == {"undone": True, "query": 5}
                    s = c.get("/api/state").json()
                    assert s["history"] == [] and s["answered"] == 2 and s["query"]["id"] == 5
                    n = 5  # asked again, under a new id
                    assert c.post("/api/compare", json={"query": n, "answer": 0}).status_code == 409
                    assert c.get(f"/api/pair/{n}.png").status_code == 200
                r = c.post("/api/compare", json={"query": n, "answer": next(answers)})
                assert r.status_code == 200, r.text
            thread.join(10)
            s = c.get("/api/state").json()
            assert s["history"] == [{"query": 3, "compared": "A"}] and s["answered"] == 3
    finally:
        user.close()
    assert got == [[EQUAL], [PREFER_A]]
    assert len(drawn) == 3  # each comparison drawn once, however often the page asks


def test_nav_draws_a_comparison_as_two_paths_on_one_map(tmp_path):
    import io

    from PIL import Image

    from rqst.domains.nav.domain import NavDomain
    from rqst.domains.nav.plots import PAIR_COLORS

    config = tiny_nav_config(tmp_path)
    domain = NavDomain(config.nav, config.evaluation)
    line = np.linspace(0.1, 0.9, 6, dtype=np.float32)
    a, b = np.stack([line, line], 1), np.stack([line, line[::-1]], 1)

    def side(states: np.ndarray) -> Query:
        return Query(features=states[1:], embeds=states[1:], states=states, source="u")

    def colours(png: bytes) -> set[tuple[int, int, int]]:
        pixels = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).reshape(-1, 3)
        return set(map(tuple, pixels.tolist()))

    def has(found: set, colour: str) -> bool:
        from matplotlib.colors import to_rgb

        want = np.round(np.asarray(to_rgb(colour)) * 255)
        return any(np.abs(np.asarray(c) - want).max() <= 2 for c in found)

    hinted = colours(domain.render_pair(Pair(side(a), side(b), "u")))
    plain = colours(domain.render_pair(Pair(side(a), side(b), "u"), hints=False))
    for found in (hinted, plain):
        assert has(found, PAIR_COLORS["A"]) and has(found, PAIR_COLORS["B"])
    assert has(hinted, "tab:green") and not has(plain, "tab:green")  # the goal: a hint


@pytest.mark.parametrize(
    ("domain", "compares"),
    [
        ("rqst.domains.nav.domain:NavDomain", True),
        ("rqst.domains.mnist.domain:MnistDomain", False),
        ("rqst.domains.carracing.domain:CarRacingDomain", True),
    ],
)
def test_a_domain_says_why_it_cannot_be_compared(domain, compares):
    import importlib

    module, name = domain.split(":")
    reason = getattr(importlib.import_module(module), name).no_comparisons
    assert (reason == "") == compares
    assert compares or "--method.feedback labels" in reason


def test_a_resumed_web_user_counts_comparisons_and_shows_the_last_ones(tmp_path):
    from rqst.runner import build_user

    config = tiny_nav_config(tmp_path)
    config = replace(
        config, user="web", browser=False, method=replace(config.method, feedback="comparisons")
    )
    domain = build_domain(config)
    store = LabelStore(tmp_path / "labels.sqlite", fingerprint(config))
    store.add(-1, 0, query(1), np.array([2]), answered_by="simulated")  # D: not counted
    store.add_comparison(0, 0, pair(), PREFER_A, answered_by="web")
    store.add_comparison(0, 1, pair(), ABSTAIN, answered_by="web")
    user = build_user(config, domain, store)
    try:
        assert (user.desk.first, user.desk.total) == (2, config.loop.budget)
        assert user.desk.history == [(1, "A"), (2, "can't tell")]
    finally:
        user.close()
