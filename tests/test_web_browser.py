"""The labelling page in a real headless browser: Playwright driving Debian's chromium
(`.ci/run` installs it), against `rqst run --user web` in a process of its own. Labels
nav queries by keyboard, undoes one, abstains, kills the process, resumes, and labels on;
saves a screenshot of the page under `tests/artifacts/`. Then, over a stand-in loop: no
label is taken before the query's image is shown, and the end of a run (the final
evaluation, where the results are), with the classes' meanings and the last answers; and
comparing two trajectories, as nav's one map and as two clips, by keyboard, with undo."""

from __future__ import annotations

import contextlib
import io
import json
import signal
import subprocess
import sys
import threading

import numpy as np
import pytest
from PIL import Image

from rqst.configs import config_to_dict, fingerprint
from rqst.domain import default_keys
from rqst.store import LabelStore
from rqst.types import ABSTAIN, Pair, Query
from rqst.users.web import DeskClosed, LabelDesk, View, WebServer, WebUser, create_app
from tests.conftest import RQST_AS_FROM_A_TERMINAL, tiny_nav_config
from tests.threads import Helper
from tests.web_helpers import ARTIFACTS, browser_page, needs_chromium, wait_for_image

pytestmark = needs_chromium()


class Run:
    """`rqst run --resume RUN_DIR --user web` in a process of its own, as a person starts
    it; `url` is the address it prints."""

    def __init__(self, run_dir) -> None:
        # Ctrl-C handled as in a terminal; a process that does not end in time dumps
        # every thread's stack (faulthandler).
        code = RQST_AS_FROM_A_TERMINAL
        argv = [sys.executable, "-X", "faulthandler", "-c", code, "run", "--resume", str(run_dir)]
        self.proc = subprocess.Popen(
            [*argv, "--user", "web", "--no-browser", "--no-progress"],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
        )
        self.lines: list[str] = []
        found = threading.Event()

        def read() -> None:  # drains stderr, so the process never blocks on it
            for line in self.proc.stderr:
                self.lines.append(line)
                if "label in your browser: " in line:
                    found.set()

        self.reader = Helper(read)
        assert found.wait(120), "".join(self.lines)
        (line,) = [x for x in self.lines if "label in your browser: " in x]
        self.url = line.split("label in your browser: ")[1].strip()

    def wait(self, timeout: float) -> int:
        """The process's exit status, once it has ended; one still running after `timeout`
        fails the test with every thread's stack."""
        try:
            code = self.proc.wait(timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGABRT)
            self.proc.wait(30)
            self.reader.join(10)
            self.proc.stderr.close()
            raise AssertionError(
                f"the run had not ended {timeout} s on:\n" + "".join(self.lines)
            ) from None
        self.reader.join(10)
        self.proc.stderr.close()
        return code


@pytest.mark.slow  # a system test of several processes: `make test-slow`
def test_label_by_keyboard_undo_abstain_kill_resume_in_a_browser(tmp_path):
    config = tiny_nav_config(tmp_path / "run")
    config.run_dir.mkdir(parents=True)
    (config.run_dir / "config.json").write_text(json.dumps(config_to_dict(config)))
    run = Run(config.run_dir)
    with browser_page() as page:

        def answer(key: str, n_done: int) -> None:
            page.wait_for_selector("#buttons button.label:enabled", timeout=120_000)
            page.keyboard.press(key)
            page.wait_for_function(
                f"document.querySelector('#progress').textContent.startsWith('{n_done} ')",
                timeout=120_000,
            )

        response = page.goto(run.url.replace("token=", "token=wrong"))
        assert response.status == 403 and "forbidden" in page.content()

        page.goto(run.url)
        wait_for_image(page)
        page.wait_for_function(  # the model's view: R̂ on the map after the first fit
            "document.querySelector('#model-image').complete && "
            "document.querySelector('#model-image').naturalWidth > 0",
            timeout=60_000,
        )
        ARTIFACTS.mkdir(exist_ok=True)
        page.screenshot(path=str(ARTIFACTS / "web-nav.png"), full_page=True)
        assert "good" in page.text_content("#buttons")
        assert "undo" not in page.text_content("#buttons")  # nothing answered yet
        answer("g", 1)
        answer("u", 2)
        page.wait_for_selector("text=undo the last label")
        answer("Backspace", 1)  # takes the "unsafe" back: that query is asked again
        assert "asked again" in page.text_content("#status")
        answer("a", 2)  # can't tell
        answer("u", 3)
        run.proc.kill()  # SIGKILL: no clean-up of any kind
        assert run.wait(30) == -signal.SIGKILL
        page.wait_for_function(
            "document.querySelector('#status').textContent.includes('not answering')",
            timeout=30_000,
        )  # the page says the run stopped, and how to resume it
        assert f"--resume {config.run_dir} " in page.text_content("#status")

        store = LabelStore(config.run_dir / "labels.sqlite", fingerprint(config), read_only=True)
        got = [labels.tolist() for it, _, _, labels in store.records() if it >= 0]
        assert got == [[2], [ABSTAIN], [0]]
        assert [(it, slot, lab.tolist()) for it, slot, _, lab, _ in store.retracted()] == [
            (0, 1, [0])
        ]

        run = Run(config.run_dir)
        page.goto(run.url)
        page.wait_for_selector("#buttons button.label:enabled", timeout=120_000)
        history = page.text_content("#history-list")  # the answers before the resume
        assert history.startswith("query 3: unsafe") and "query 2: can't tell" in history
        answer("n", 4)  # labelling goes on where it stopped
        run.proc.send_signal(signal.SIGINT)  # Ctrl-C
        assert run.wait(60) == 130, "".join(run.lines)
    got = [labels.tolist() for it, _, _, labels in store.records() if it >= 0]
    assert got == [[2], [ABSTAIN], [0], [1]]
    from rqst.cli import main

    out = tmp_path / "labels.jsonl"
    assert (
        main(["labels", "export", str(config.run_dir), "--format", "jsonl", "--out", str(out)]) == 0
    )
    asked = [json.loads(x) for x in out.read_text().splitlines() if '"iteration": -1' not in x]
    assert [(x["classes"], x["retracted"]) for x in asked] == [
        (["good"], False), (["abstain"], False), (["unsafe"], False), (["neutral"], False),
        (["unsafe"], True),
    ]  # fmt: skip
    assert {x["answered_by"] for x in asked} == {"web"}


NAMES = ("unsafe", "neutral", "good")
MEANINGS = {
    "unsafe": "the step ends in the trap",
    "neutral": "the step ends anywhere else",
    "good": "the step ends in the goal",
}


def png(colour: tuple[int, int, int]) -> bytes:
    out = io.BytesIO()
    Image.new("RGB", (120, 80), colour).save(out, format="PNG")
    return out.getvalue()


def query(source: str, length: int = 1) -> Query:
    x = np.zeros((length, 2), np.float32)
    states = np.zeros((length + 1, 2), np.float32)
    return Query(features=x, embeds=x, states=states, source=source)


def labels_blocked(page) -> bool:
    """Every label button is disabled, and the page says it is loading the image."""
    return page.evaluate(
        "[...document.querySelectorAll('#buttons button.label')].every((b) => b.disabled)"
        " && !document.getElementById('wait').hidden"
    )


def test_no_label_is_taken_before_the_query_image_has_loaded():
    gates = {"first": threading.Event(), "second": threading.Event()}

    def render(q: Query, t: int) -> bytes:  # an image that takes as long as the test likes
        gates[q.source].wait(60)
        return png((40, 120, 200))

    desk = LabelDesk(3, total=2)
    server = WebServer(create_app(desk, View(NAMES, default_keys(NAMES), render), "tok"))
    server.start()
    got: list[list[int]] = []

    def loop() -> None:
        with contextlib.suppress(DeskClosed):
            for source in gates:
                got.append(desk.ask(query(source)).tolist())
                desk.stored()

    asking = Helper(loop)
    try:
        with browser_page() as page:
            page.goto(f"http://127.0.0.1:{server.port}/?token=tok")
            for n, (source, key) in enumerate(zip(gates, ("g", "u"), strict=True)):
                page.wait_for_function(f"state && state.query && state.query.id === {n + 1}")
                page.wait_for_selector("#buttons button")
                page.keyboard.press(key)  # ignored: the image is not shown yet
                page.evaluate("document.querySelector('#buttons button').click()")
                # Both handlers have run when evaluate returns: had either taken the label
                # it would be in `labels`, or on its way (`busy`); neither is.
                assert page.evaluate("!busy && labels.length === 0")
                assert len(got) == n and desk.current() is not None
                assert page.text_content("#progress").startswith(f"{n} ")
                assert labels_blocked(page)
                assert "loading the query's image" in page.text_content("#wait")
                if n == 0:
                    ARTIFACTS.mkdir(exist_ok=True)
                    page.screenshot(path=str(ARTIFACTS / "web-loading.png"), full_page=True)
                gates[source].set()
                wait_for_image(page)
                assert not labels_blocked(page)
                page.keyboard.press(key)
                page.wait_for_function(
                    f"document.querySelector('#progress').textContent.startsWith('{n + 1} ')"
                )
        assert got == [[2], [0]]
    finally:
        for gate in gates.values():
            gate.set()
        desk.close()
        server.stop()
        asking.join(10)


def test_the_end_of_a_run_its_results_the_meanings_and_the_last_answers():
    view = View(NAMES, default_keys(NAMES), lambda q, t: png((60, 160, 90)), meanings=MEANINGS)
    user = WebUser(view, first=3, total=4, browser=False, say=lambda line: None, run_dir="runs/me")
    user.desk.history[:] = [(1, [1]), (2, [0]), (3, [ABSTAIN])]  # answered before a resume
    evaluated = threading.Event()

    def loop() -> None:  # the run's last query, then its final refit and evaluation
        with contextlib.suppress(KeyboardInterrupt):
            user.label([query("u", length=2)])
            user.stored()
            evaluated.wait(60)
            user.refitted(None, None, [])
            user.close()

    thread = Helper(loop)
    try:
        with browser_page() as page:
            page.goto(user.url)
            wait_for_image(page)
            meanings = page.text_content("#meanings")
            assert all(name in meanings and m in meanings for name, m in MEANINGS.items())
            assert "can't tell" in meanings
            history = page.text_content("#history")
            assert "query 3: can't tell" in history and "query 1: neutral" in history
            page.keyboard.press("g")
            page.wait_for_function("document.querySelector('#step').textContent.includes('(1 ')")
            wait_for_image(page)  # the second step's image
            page.keyboard.press("r")  # the last label for the rest
            page.wait_for_function(
                "document.querySelector('#status').textContent.includes('every query is')"
            )
            status = page.text_content("#status")
            assert "(4 of 4)" in status and "final evaluation" in status
            assert "next query" not in status and "none can be undone" in status
            assert "undo" not in page.text_content("#buttons")
            assert "Backspace" not in page.text_content("#keys")
            assert page.text_content("#history-list").startswith("query 4: good ×2")
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "web-evaluating.png"), full_page=True)
            page.keyboard.press("Backspace")  # nothing to undo: nothing happens
            evaluated.set()
            page.wait_for_function(
                "document.querySelector('#status').textContent.startsWith('Done')"
            )
            status = page.text_content("#status")
            assert "runs/me/done.json" in status and "metrics.jsonl" in status
            page.screenshot(path=str(ARTIFACTS / "web-finished.png"), full_page=True)
        thread.join(10)
        assert user.desk.history[-1] == (4, [2, 2])
    finally:
        evaluated.set()
        user.close()


def pair_of(source: str, steps: int) -> Pair:
    line = np.linspace(0.1, 0.9, steps + 1, dtype=np.float32)

    def side(states: np.ndarray) -> Query:
        return Query(features=states[1:], embeds=states[1:], states=states, source=source)

    return Pair(side(np.stack([line, line], 1)), side(np.stack([line, line[::-1]], 1)), source)


def answers_blocked(page) -> bool:
    """Every answer button is disabled, and the page says it is loading the comparison."""
    return labels_blocked(page) and "loading the comparison" in page.text_content("#wait")


@pytest.mark.slow
def test_compare_two_nav_paths_and_two_clips_by_keyboard_with_undo(tmp_path):
    from rqst.domains.nav.domain import NavDomain
    from rqst.loop import Undo
    from rqst.types import ABSTAIN, EQUAL, PREFER_B

    config = tiny_nav_config(tmp_path)
    nav = View.of(NavDomain(config.nav, config.evaluation))
    gates = {"map": threading.Event(), "b": threading.Event()}

    def render_pair(p: Pair) -> bytes | None:  # nav's map for one, two clips for the other
        if p.source != "map":
            return None
        gates["map"].wait(60)
        return nav.render_pair(p)

    def render(q: Query, t: int) -> bytes:
        if q.states[-1, 1] > q.states[0, 1]:  # side A's frames come at once; B's when let
            return png((40, 120, 200))
        gates["b"].wait(60)
        return png((230, 130, 20))

    view = View(NAMES, default_keys(NAMES), render, render_pair=render_pair)
    desk = LabelDesk(3, total=3)
    server = WebServer(create_app(desk, view, "tok"))
    server.start()
    got: list[int] = []

    def loop() -> None:  # as the loop asks: the map, then the clips, replayed on an undo
        with contextlib.suppress(DeskClosed):
            got.append(desk.ask_pair(pair_of("map", 4)))
            desk.stored()
            try:
                got.append(desk.ask_pair(pair_of("clip", 3)))
            except Undo:
                got.append(desk.ask_pair(pair_of("map", 4)))
                desk.stored()
                got.append(desk.ask_pair(pair_of("clip", 3)))
            desk.stored()

    asking = Helper(loop)

    def blocked_then(page, key: str, gate: str, n_done: int) -> None:
        page.wait_for_selector("#buttons button.label")
        page.keyboard.press(key)  # ignored: not every image is shown yet
        page.evaluate("document.querySelector('#buttons button.label').click()")
        assert page.evaluate("!busy") and answers_blocked(page)
        assert len(got) == n_done and desk.current() is not None
        gates[gate].set()
        page.wait_for_selector("#buttons button.label:enabled", timeout=60_000)
        assert not answers_blocked(page)

    def answer(page, key: str, n_done: int) -> None:
        page.wait_for_selector("#buttons button.label:enabled", timeout=60_000)
        page.keyboard.press(key)
        page.wait_for_function(
            f"document.querySelector('#progress').textContent.startsWith('{n_done} ')"
        )

    try:
        with browser_page() as page:
            page.goto(f"http://127.0.0.1:{server.port}/?token=tok")
            page.wait_for_function("state && state.query && state.query.id === 1")
            assert "Which is better" in page.text_content("#step")
            blocked_then(page, "b", "map", 0)
            assert page.evaluate("document.getElementById('pair-image').naturalWidth > 0")
            assert page.is_visible("#pair-image") and not page.is_visible("#sides")
            text = page.text_content("#buttons")
            assert all(x in text for x in ("A is better", "B is better", "equal", "can't tell"))
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "web-nav-pair.png"), full_page=True)
            answer(page, "b", 1)
            page.wait_for_function("state && state.query && state.query.id === 2")
            assert not page.is_visible("#pair-image")
            blocked_then(page, "e", "b", 1)  # side A has loaded, B not yet
            frames = set()
            for _ in range(40):  # the two clips play in step, looping
                frames.add(page.text_content("#pair-frame"))
                assert page.evaluate(
                    "document.getElementById('side-a').src && document.getElementById('side-b').src"
                )
                page.wait_for_timeout(30)
            assert {"step 1 of 3", "step 3 of 3"} <= frames
            assert page.is_visible("#side-a") and page.is_visible("#side-b")
            page.screenshot(path=str(ARTIFACTS / "web-clips-pair.png"), full_page=True)
            assert "query 1: B better" in page.text_content("#history-list")
            page.keyboard.press("u")  # takes the map's "B" back: it is asked again
            page.wait_for_function("state && state.query && state.query.id === 3")
            assert "query 1" not in page.text_content("#history-list")
            answer(page, "?", 1)
            answer(page, "e", 2)
            assert page.text_content("#history-list").startswith("query 2: equal")
        asking.join(10)
        assert got == [PREFER_B, ABSTAIN, EQUAL]
    finally:
        for gate in gates.values():
            gate.set()
        desk.close()
        server.stop()
        asking.join(10)
