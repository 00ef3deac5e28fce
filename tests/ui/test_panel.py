"""The clinician panel in a real browser (Debian's chromium, driven by Playwright)."""

from __future__ import annotations

import os
import shutil
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio
from playwright.async_api import Page, async_playwright

from needled.daemon import Daemon

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"

pytestmark = pytest.mark.skipif(
    not Path(CHROMIUM).exists(), reason="Debian's chromium is not installed (make debian-deps)"
)

ARGS = [
    "--headless=new",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


@pytest_asyncio.fixture
async def page(daemon: Daemon) -> AsyncIterator[Page]:
    async with async_playwright() as pw:
        browser = await pw.chromium.launch(executable_path=CHROMIUM, args=ARGS)
        context = await browser.new_context(viewport={"width": 1280, "height": 900})
        page = await context.new_page()
        errors: list[str] = []
        page.on("pageerror", lambda e: errors.append(str(e)))
        await page.goto(f"http://127.0.0.1:{daemon.api.port}/")
        yield page
        shot = os.environ.get("NEEDLED_UI_SCREENSHOT")
        if shot:
            await page.screenshot(path=shot)
        await browser.close()
        assert errors == [], errors


async def _sign_in(page: Page, token: str) -> None:
    await page.fill("#token", token)
    await page.click("#login-form button")


@pytest.mark.asyncio
async def test_panel_signs_in_stops_and_resets(page: Page, daemon: Daemon) -> None:
    p = page
    assert await p.is_visible("#login")
    await _sign_in(p, "clinician-dev")
    await p.wait_for_selector("#state[data-state=UNCALIBRATED]")
    assert await p.is_enabled("[data-action=calibrate]")
    assert not await p.is_enabled("[data-action=approve]")
    assert await p.text_content("#role") == "clinician"
    await p.click("#stop")
    await p.wait_for_selector("#state[data-state=ESTOP]")
    assert daemon.state == "ESTOP"
    assert "clinician panel" in (await p.text_content("#latched") or "")
    assert not await p.is_enabled("[data-action=calibrate]")
    await p.click("[data-action=reset]")
    await p.wait_for_selector("#state[data-state=UNCALIBRATED]")
    assert daemon.state == "UNCALIBRATED"
    await p.wait_for_selector("#log li")


@pytest.mark.asyncio
async def test_planner_cannot_calibrate_but_can_stop(page: Page, daemon: Daemon) -> None:
    p = page
    await _sign_in(p, "planner-dev")
    await p.wait_for_selector("#state[data-state=UNCALIBRATED]")
    assert not await p.is_enabled("[data-action=calibrate]")
    assert not await p.is_enabled("[data-action=reset]")
    await p.click("#stop")
    await p.wait_for_selector("#state[data-state=ESTOP]")
    assert not await p.is_enabled("[data-action=reset]")


@pytest.mark.asyncio
async def test_wrong_token_shows_login_again(page: Page) -> None:
    p = page
    await _sign_in(p, "not-a-token")
    await p.wait_for_selector("#login", state="visible")
    assert await p.text_content("#state") == "—"
