"""The labelling page in a real headless browser: Playwright driving Debian's chromium
(`.ci/run` installs it), against `rqst run --user web` in a process of its own. Labels
nav queries by keyboard, undoes one, abstains, kills the process, resumes, and labels on;
saves a screenshot of the page under `tests/artifacts/`."""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import threading

from rqst.configs import config_to_dict, fingerprint
from rqst.store import LabelStore
from rqst.types import ABSTAIN
from tests.conftest import tiny_nav_config
from tests.web_helpers import ARTIFACTS, browser_page, needs_chromium, wait_for_image

pytestmark = needs_chromium()


class Run:
    """`rqst run --resume RUN_DIR --user web` in a process of its own, as a person starts
    it; `url` is the address it prints."""

    def __init__(self, run_dir) -> None:
        argv = [sys.executable, "-m", "rqst.cli", "run", "--resume", str(run_dir)]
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

        self.reader = threading.Thread(target=read, daemon=True)
        self.reader.start()
        assert found.wait(120), "".join(self.lines)
        (line,) = [x for x in self.lines if "label in your browser: " in x]
        self.url = line.split("label in your browser: ")[1].strip()

    def wait(self, timeout: float) -> int:
        """The process's exit status, once it has ended."""
        code = self.proc.wait(timeout)
        self.reader.join(10)
        self.proc.stderr.close()
        return code


def test_label_by_keyboard_undo_abstain_kill_resume_in_a_browser(tmp_path):
    config = tiny_nav_config(tmp_path / "run")
    config.run_dir.mkdir(parents=True)
    (config.run_dir / "config.json").write_text(json.dumps(config_to_dict(config)))
    run = Run(config.run_dir)
    with browser_page() as page:

        def answer(key: str, n_done: int) -> None:
            page.wait_for_selector("#buttons button", timeout=120_000)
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

        store = LabelStore(config.run_dir / "labels.sqlite", fingerprint(config), read_only=True)
        got = [labels.tolist() for it, _, _, labels in store.records() if it >= 0]
        assert got == [[2], [ABSTAIN], [0]]
        assert [(it, slot, lab.tolist()) for it, slot, _, lab, _ in store.retracted()] == [
            (0, 1, [0])
        ]

        run = Run(config.run_dir)
        page.goto(run.url)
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
