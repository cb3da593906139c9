"""The map page in a real browser: Debian's headless Chromium driven by Playwright for Python.

Playwright never downloads a browser here: it launches ``/usr/bin/chromium`` (installed by
``scripts/setup`` when missing and running as root). The screenshot is saved under
``$ROADPRED_ARTIFACTS`` (default ``target/test-artifacts``) as ``map_page.png``.
"""

# ruff: noqa: F811  (the fixtures imported from _serving)

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest

from _serving import predictor, running, sample  # noqa: F401
from roadpred.serve.app import ServeConfig, create_app
from roadpred.serve.predictor import Predictor

CHROMIUM = os.environ.get("ROADPRED_CHROMIUM", "/usr/bin/chromium")
ARTIFACTS = Path(
    os.environ.get(
        "ROADPRED_ARTIFACTS", Path(__file__).resolve().parents[1] / "target" / "test-artifacts"
    )
)


def _browser_or_skip() -> str:
    if not (Path(CHROMIUM).is_file() or shutil.which(CHROMIUM)):
        why = f"{CHROMIUM} not installed (scripts/setup installs it when run as root)"
        if os.environ.get("ROADPRED_REQUIRE_BROWSER"):
            pytest.fail(why + "; CI (ROADPRED_REQUIRE_BROWSER) must run this test")
        pytest.skip(why)
    pytest.importorskip("playwright.sync_api", reason="playwright (dev dependency) not installed")
    return CHROMIUM


def test_map_page_replays_a_trip_and_draws_the_prediction(predictor: Predictor) -> None:
    exe = _browser_or_skip()
    from playwright.sync_api import sync_playwright

    ARTIFACTS.mkdir(parents=True, exist_ok=True)
    shot = ARTIFACTS / "map_page.png"
    with running(create_app(predictor, ServeConfig())) as url, sync_playwright() as pw:
        browser = pw.chromium.launch(
            executable_path=exe, headless=True, args=["--no-sandbox", "--disable-gpu"]
        )
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            # a failed request (the browser's own /favicon.ico was a 404: audit8) is an error too
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.goto(url + "/")
            assert page.title().startswith("roadpred")
            assert page.locator("#map").get_attribute("data-state") == "idle"
            page.click("#replay")
            page.wait_for_selector("#map[data-state=done]", timeout=60_000)
            assert not errors, errors
            assert page.locator("#network path").count() > 50
            assert page.locator("#truth path").count() > 0
            assert page.locator("#history path").count() > 0
            top1 = page.locator("#prediction path.top1")
            assert top1.count() == predictor.l_out
            assert page.locator("#fixes circle").count() >= 20
            assert "top-1" in page.locator("#continuations").inner_text()
            # drawn in the colours the paper's figure uses
            colour = top1.first.evaluate("e => getComputedStyle(e).stroke")
            assert colour == "rgb(224, 39, 27)"
            page.screenshot(path=str(shot))
        finally:
            browser.close()
    assert shot.stat().st_size > 10_000
