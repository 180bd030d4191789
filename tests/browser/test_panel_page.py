"""The control panel in a real browser: Debian's Chromium driven by Playwright (system executable, no browser
download) loads the page, starts a twin task, sees its state and the critic chart change, and stops it.
The screenshot goes to ``artifacts/panel.png``."""

from __future__ import annotations

from pathlib import Path

import pytest

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]
ARTIFACTS = Path(__file__).resolve().parents[2] / "artifacts"


@pytest.fixture(scope="module")
def browser():
    if not Path(CHROMIUM).exists():
        pytest.skip(f"{CHROMIUM} missing: install Debian's chromium package (scripts/setup.sh does)")
    playwright_api = pytest.importorskip("playwright.sync_api", reason="the playwright package is not installed")
    with playwright_api.sync_playwright() as p:
        b = p.chromium.launch(executable_path=CHROMIUM, args=CHROMIUM_ARGS)
        try:
            yield b
        finally:
            b.close()


def test_start_watch_and_stop_a_twin_task(browser, panel):
    page = browser.new_page(viewport={"width": 1280, "height": 1100})
    problems: list[str] = []
    page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
    page.goto(panel.url + "/")

    page.fill("#token", panel.token)
    page.click("#token-form button")
    assert "token set" in page.inner_text("#token-state")
    page.wait_for_function("id => [...document.querySelector('#robot').options].some(o => o.value === id)",
                           arg=panel.robot, timeout=15_000)
    page.select_option("#robot", panel.robot)
    page.select_option("#mode", "tri")
    page.select_option("#scenario", "ordered")
    page.fill("#seed", "2")
    assert page.input_value("#instruction"), "the default instruction comes from the vocabulary"

    page.click("#start")
    # Generous waits: on a loaded 2-core machine five processes and a browser share the CPU; a passing run is fast.
    page.wait_for_function("document.querySelector('#s-state').dataset.state === 'running'", timeout=90_000)
    task_id = page.inner_text("#s-id")
    # The chart grows: critic verdicts stream in, the start Brain call and first subtask are marked.
    page.wait_for_function("Number(document.querySelector('#chart').dataset.values) >= 3", timeout=90_000)
    first = int(page.get_attribute("#chart", "data-values"))
    page.wait_for_function(f"Number(document.querySelector('#chart').dataset.values) > {first + 10}",
                           timeout=90_000)
    assert int(page.get_attribute("#chart", "data-subtasks")) >= 1
    # A second Brain call (a completed subtask, or a preemption) shows the chart's markers in the screenshot.
    page.wait_for_function("Number(document.querySelector('#chart').dataset.brainCalls) >= 2", timeout=90_000)
    assert page.inner_text("#s-subtask") not in ("", "–")
    assert page.inner_text("#s-value") not in ("", "–")
    page.wait_for_function("document.querySelector('#frame').naturalWidth > 0", timeout=15_000)
    assert page.locator("#log li").count() >= 1

    ARTIFACTS.mkdir(exist_ok=True)
    shot = ARTIFACTS / "panel.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 10_000

    page.click("#stop")
    page.wait_for_function("document.querySelector('#s-state').dataset.state === 'stopped'", timeout=30_000)
    assert page.is_disabled("#stop") and page.is_enabled("#start")
    assert page.inner_text("#s-id") == task_id
    assert not problems, problems
    page.close()


def test_start_without_token_shows_the_refusal(browser, panel):
    page = browser.new_page()
    page.goto(panel.url + "/")
    page.evaluate("sessionStorage.clear()")
    page.wait_for_function("id => [...document.querySelector('#robot').options].some(o => o.value === id)",
                           arg=panel.robot, timeout=15_000)
    page.click("#start")
    page.wait_for_function("document.querySelector('#error').textContent.includes('401')", timeout=10_000)
    assert "bearer token" in page.inner_text("#error")
    page.close()

