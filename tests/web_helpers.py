"""Shared by the browser tests: Debian's chromium under Playwright, and a page over one
query of a domain (no loop: a thread stands in for it)."""

from __future__ import annotations

import contextlib
import shutil
from collections.abc import Iterator
from pathlib import Path

import pytest

from rqst.types import Query
from rqst.users.web import DeskClosed, LabelDesk, ModelView, View, WebServer, create_app
from tests.threads import Helper, wait_until

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
ARTIFACTS = Path(__file__).parent / "artifacts"
"""Screenshots of the page, one per domain (ignored by git)."""
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def needs_chromium() -> pytest.MarkDecorator:
    """Marks a browser test: it runs in the second tier (`make test-slow`), and without
    chromium it is skipped, except in CI (where `.ci/run` installs it): there, it fails
    (tests/conftest.py)."""
    return pytest.mark.browser


@contextlib.contextmanager
def browser_page(width: int = 960, height: int = 640) -> Iterator[object]:
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, headless=True, args=FLAGS)
        try:
            yield browser.new_page(viewport={"width": width, "height": height})
        finally:
            browser.close()


def view_of(domain) -> View:
    return View.of(domain)


class AskedQuery:
    """A desk asking `query` (on a thread, as the loop would) behind a real server."""

    def __init__(self, domain, query: Query, model: tuple | None = None) -> None:
        """`model`: (R̂, labels, evaluation records) for the page's view of the model."""
        self.desk = LabelDesk(len(domain.class_names), total=5)
        view = ModelView(view_of(domain))
        if model is not None:
            view.update(*model)
        self.server = WebServer(create_app(self.desk, view_of(domain), "tok", view))
        self.server.start()
        self.url = f"http://127.0.0.1:{self.server.port}/?token=tok"
        self.got = None
        self.thread = Helper(self._ask, query)
        wait_until(
            lambda: self.desk.current() is not None, "the query to be asked", check=self.thread
        )

    def _ask(self, query: Query) -> None:
        with contextlib.suppress(DeskClosed):
            self.got = self.desk.ask(query)
            self.desk.stored()

    def close(self) -> None:
        self.desk.close()
        self.server.stop()


def wait_for_image(page, element: str = "image") -> None:
    """Waits until the page shows a query and its image `element` (or the model's,
    `model-image`) has loaded."""
    page.wait_for_selector("#buttons button", timeout=120_000)
    page.wait_for_function(
        f"document.getElementById('{element}').complete"
        f" && document.getElementById('{element}').naturalWidth > 0",
        timeout=120_000,
    )
    if element == "image":  # the page takes labels once the image has loaded
        page.wait_for_selector("#buttons button.label:enabled", timeout=120_000)
