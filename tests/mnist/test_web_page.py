"""MNIST's labelling page in a headless browser: the digit, large; keys 0–9; the test-digit
accuracy curve so far beside it."""

from __future__ import annotations

import jax
from tests.web_helpers import ARTIFACTS, AskedQuery, browser_page, needs_chromium, wait_for_image

pytestmark = needs_chromium()


def test_a_digit_is_labelled_with_its_key(domain):
    query = domain.baseline_queries("random-rollout", None, 1, 0, key=jax.random.key(0))[0]
    records = [  # the accuracy curve so far, as the loop's evaluations give it
        {"n_queries": n, "eval/test_accuracy": acc} for n, acc in ((0, 0.31), (20, 0.52))
    ]
    asked = AskedQuery(domain, query, model=(None, None, records))
    try:
        with browser_page() as page:
            page.goto(asked.url)
            wait_for_image(page)
            size = page.evaluate("document.getElementById('image').naturalWidth")
            assert size == 280  # 28 × 28, ten times
            wait_for_image(page, "model-image")
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "web-mnist.png"), full_page=True)
            page.keyboard.press("7")
            page.wait_for_function(
                "document.querySelector('#progress').textContent.startsWith('1 ')"
            )
        asked.thread.join(10)
        assert asked.got.tolist() == [7]
    finally:
        asked.close()
