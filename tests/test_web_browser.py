"""The labelling page in a real headless browser: Playwright driving Debian's chromium
(`.ci/run` installs it). Labels nav queries by keyboard, undoes one, abstains, stops the
run, resumes, and labels on; saves a screenshot of the page under `tests/artifacts/`."""

from __future__ import annotations

import json
import threading
from dataclasses import replace

from rqst.configs import fingerprint
from rqst.runner import build_domain, execute, resume
from rqst.store import LabelStore
from rqst.types import ABSTAIN
from rqst.users.web import WebUser
from tests.conftest import tiny_nav_config
from tests.web_helpers import ARTIFACTS, browser_page, needs_chromium, view_of, wait_for_image

pytestmark = needs_chromium()


class Run:
    """A run labelled through a WebUser, its loop on a thread."""

    def __init__(self, config, domain, *, first: int = 0, resume_it: bool = False) -> None:
        self.user = WebUser(view_of(domain), first=first, total=8, browser=False, say=print)
        self.error: BaseException | None = None

        def go() -> None:
            try:
                if resume_it:
                    resume(config.run_dir, user=self.user)
                else:
                    execute(config, domain=domain, user=self.user)
            except BaseException as err:
                self.error = err

        self.thread = threading.Thread(target=go, daemon=True)
        self.thread.start()


def test_label_by_keyboard_abstain_stop_resume_in_a_browser(tmp_path):
    config = replace(tiny_nav_config(tmp_path / "run"), user="web", browser=False)
    domain = build_domain(config)
    run = Run(config, domain)
    with browser_page() as page:

        def answer(key: str, n_done: int) -> None:
            page.wait_for_selector("#buttons button", timeout=120_000)
            page.keyboard.press(key)
            page.wait_for_function(
                f"document.querySelector('#progress').textContent.startsWith('{n_done} ')",
                timeout=120_000,
            )

        response = page.goto(run.user.url.replace("token=", "token=wrong"))
        assert response.status == 403 and "forbidden" in page.content()

        page.goto(run.user.url)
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
        run.user.desk.close("stopped")  # the process is killed: the page says it stopped
        run.thread.join(30)
        assert isinstance(run.error, KeyboardInterrupt)

        store = LabelStore(config.run_dir / "labels.sqlite", fingerprint(config), read_only=True)
        got = [labels.tolist() for it, _, _, labels in store.records() if it >= 0]
        assert got == [[2], [ABSTAIN], [0]]
        assert [(it, slot, lab.tolist()) for it, slot, _, lab, _ in store.retracted()] == [
            (0, 1, [0])
        ]

        run = Run(config, domain, first=3, resume_it=True)
        page.goto(run.user.url)
        answer("n", 4)  # labelling goes on where it stopped
        run.user.desk.close("stopped")
        run.thread.join(30)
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
