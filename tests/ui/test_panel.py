"""The clinician panel in a real browser (Debian's chromium, driven by Playwright)."""

from __future__ import annotations

import os
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio
from playwright.async_api import Page, async_playwright
from playwright.async_api import TimeoutError as PlaywrightTimeout

from needled import config
from needled.bench import simrun
from needled.daemon import Daemon

from .browser import ARGS, nice_playwright_driver, niced_chromium, pytestmark  # noqa: F401


@pytest_asyncio.fixture
async def page(daemon: Daemon, tmp_path: Path) -> AsyncIterator[Page]:
    async with async_playwright() as pw:
        # Niced, as in test_view_live.py: as root chromium lifts itself to nice -8, and its
        # start starved the daemon's heartbeat past the MCU's 500 ms watchdog (a FAULT at
        # sign-in, 2 of 2 full suites on 2026-12-18).
        nice_playwright_driver()
        browser = await pw.chromium.launch(executable_path=niced_chromium(tmp_path), args=ARGS)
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


async def _until_uncalibrated(page: Page, d: Daemon) -> None:
    """The panel shows UNCALIBRATED; if it never does, the daemon's own cause (a FAULT while
    the browser started, say), not only the page's timeout."""
    try:
        await page.wait_for_selector("#state[data-state=UNCALIBRATED]")
    except PlaywrightTimeout:
        raise AssertionError(
            f"panel never showed UNCALIBRATED: daemon {await simrun.why(d)}"
        ) from None


async def _fixed(page: Page, value: float, digits: int) -> str:
    """``value`` as the panel writes it (JavaScript's toFixed): it rounds a tie such as
    135.25 up where Python's format rounds it to even (135.2), so the browser formats the
    expected text too."""
    return str(await page.evaluate("([v, n]) => v.toFixed(n)", [value, digits]))


async def _sign_in(page: Page, token: str) -> None:
    await page.fill("#token", token)
    await page.click("#login-form button")


@pytest.mark.asyncio
async def test_panel_signs_in_stops_and_resets(page: Page, daemon: Daemon) -> None:
    p = page
    assert await p.is_visible("#login")
    await _sign_in(p, "clinician-dev")
    await _until_uncalibrated(p, daemon)
    assert "Calibrate" in (await p.text_content("#next") or "")
    assert await p.is_enabled("[data-action=calibrate]")
    assert not await p.is_enabled("[data-action=approve]")
    assert await p.text_content("#role") == "clinician"
    await p.click("#stop")
    await p.wait_for_selector("#state[data-state=ESTOP]")
    assert daemon.state == "ESTOP"
    assert "clinician panel" in (await p.text_content("#latched") or "")
    # Coloured as a latch, and the next action in words.
    assert await p.get_attribute("#state-area", "data-tone") == "bad"
    assert "resets" in (await p.text_content("#next") or "")
    assert not await p.is_enabled("[data-action=calibrate]")
    await p.click("[data-action=reset]")
    await _until_uncalibrated(p, daemon)
    assert daemon.state == "UNCALIBRATED"
    await p.wait_for_selector("#log li")


@pytest.mark.asyncio
async def test_stop_works_before_sign_in(page: Page, daemon: Daemon) -> None:
    """Whoever stands at the cart can stop the robot: no sign-in first."""
    p = page
    assert await p.is_visible("#login")
    await p.click("#stop")
    await p.wait_for_selector("#state[data-state=ESTOP]")
    assert daemon.state == "ESTOP"
    record = (await daemon.journal.query(kind="stop.request"))[-1].payload
    assert record["role"] is None and record["reason"] == "STOP pressed on the clinician panel"


@pytest.mark.asyncio
@pytest.mark.parametrize(
    "viewport", [(1280, 720), (1280, 900), (768, 1024), (1024, 768)], ids=lambda v: f"{v[0]}x{v[1]}"
)
async def test_stop_stays_on_screen_at_any_size_and_scroll(
    page: Page, daemon: Daemon, viewport: tuple[int, int]
) -> None:
    """A laptop, the cart's screen and a tablet either way up: scrolled to the end of the
    page, STOP is whole in the window, uncovered, and works (before sign-in)."""
    p = page
    width, height = viewport
    await p.set_viewport_size({"width": width, "height": height})
    await p.evaluate("window.scrollTo(0, document.body.scrollHeight)")
    assert await p.evaluate("window.scrollY") > 0  # the page is longer than the window
    box = await p.locator("#stop").bounding_box()
    assert box is not None
    assert box["x"] >= 0 and box["y"] >= 0
    assert box["x"] + box["width"] <= width and box["y"] + box["height"] <= height
    centre = (box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    on_top = await p.evaluate("([x, y]) => document.elementFromPoint(x, y).id", list(centre))
    assert on_top == "stop"
    await p.mouse.click(*centre)
    await p.wait_for_selector("#state[data-state=ESTOP]")
    assert daemon.state == "ESTOP"


@pytest.mark.asyncio
async def test_planner_cannot_calibrate_but_can_stop(page: Page, daemon: Daemon) -> None:
    p = page
    await _sign_in(p, "planner-dev")
    await _until_uncalibrated(p, daemon)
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


@pytest_asyncio.fixture
async def sim_page(
    full_config: config.Config, tmp_path: Path
) -> AsyncIterator[tuple[Page, Daemon]]:
    d = Daemon(full_config)
    await d.start()
    try:
        async with async_playwright() as pw:
            nice_playwright_driver()
            browser = await pw.chromium.launch(executable_path=niced_chromium(tmp_path), args=ARGS)
            page = await (
                await browser.new_context(viewport={"width": 1280, "height": 1400})
            ).new_page()
            errors: list[str] = []
            page.on("pageerror", lambda e: errors.append(str(e)))
            await page.goto(f"http://127.0.0.1:{d.api.port}/")
            yield page, d
            shot = os.environ.get("NEEDLED_UI_SCREENSHOT")
            if shot:
                await page.screenshot(path=shot, full_page=True)
            await browser.close()
            assert errors == [], errors
    finally:
        await d.stop()


@pytest.mark.slow
@pytest.mark.timeout(150)
@pytest.mark.asyncio
async def test_clinician_calibrates_plans_approves_and_sees_guidance(
    sim_page: tuple[Page, Daemon],
) -> None:
    p, d = sim_page
    await _sign_in(p, "clinician-dev")
    await _until_uncalibrated(p, d)
    # The camera needs a moment for its first frames; calibrate is refused until then.
    for _ in range(60):
        await p.click("[data-action=calibrate]")
        try:
            await p.wait_for_selector("#state[data-state=CALIBRATING]", timeout=700)
            break
        except Exception:
            continue
    # While it calibrates: the stage in words, and the move under way counted down.
    # (The coupled pairs are squared in their end stops first.)
    await p.wait_for_selector("#progress:not([hidden])")
    await p.wait_for_function(
        "document.querySelector('#progress-stage').textContent.endsWith('(group 1 of 1)')"
        " && document.querySelector('#progress-left').textContent.includes('s left')",
        timeout=30_000,
    )
    await p.wait_for_selector("#state[data-state=READY]", timeout=60_000)
    await p.wait_for_selector("#progress", state="hidden")
    await p.fill("input[name=tx]", "8")
    await p.fill("input[name=ty]", "-4")
    await p.fill("input[name=tz]", "-35")
    await p.click("#target-form button[type=submit]")
    await p.wait_for_selector("#state[data-state=PLANNED]")
    await p.wait_for_selector("#plan details")  # drawn when the plan request returns
    assert "predicted tip error" in (await p.text_content("#plan") or "")
    # The plan as a picture: top view with the workspace at this depth, side view with the
    # skin; the needle's tilt, the depth and the move's time in words, as the API says.
    await p.wait_for_selector("#plan-top polygon.ws")
    await p.wait_for_selector("#plan-side line.skin", state="attached")  # a flat line
    assert d.service.plan is not None
    pic = await d.service.plan_picture(d.service.plan.plan_id)
    assert len(pic["workspace_at_depth_mm"]) >= 3
    assert (
        await p.text_content("#plan-tilt")
        == f"{await _fixed(p, pic['tilt_from_vertical_deg'], 1)}°"
    )
    assert await p.text_content("#plan-depth") == f"{await _fixed(p, pic['depth_mm'], 1)} mm"
    assert (await p.text_content("#plan-time") or "").startswith("about ")
    # The target lies inside the workspace drawn at its depth.
    inside = await p.evaluate(
        """() => {
          const poly = document.querySelector('#plan-top polygon.ws');
          const t = document.querySelector('#plan-top circle.target');
          const pt = poly.ownerSVGElement.createSVGPoint();
          pt.x = +t.getAttribute('cx'); pt.y = +t.getAttribute('cy');
          return poly.isPointInFill(pt);
        }"""
    )
    assert inside
    await p.click("[data-action=approve]")
    await p.wait_for_function(
        "document.querySelector('#progress-stage').textContent === 'moving to the plan'"
    )
    await p.wait_for_selector("#state[data-state=POSITIONED]", timeout=60_000)
    await p.wait_for_selector("#progress", state="hidden")
    await p.wait_for_selector("#guidance:not([hidden])")
    await p.wait_for_function("document.querySelector('#push').textContent.endsWith('mm')")
    assert d.service.plan is not None
    guidance = d.service.guidance()
    push = await _fixed(p, guidance["push_from_top_guide_mm"], 1)
    assert await p.text_content("#push") == f"{push} mm"
    tip_error = guidance["predicted_tip_error_mm"]
    assert await p.text_content("#tip-error") == f"{await _fixed(p, tip_error, 2)} mm"
    bound = guidance["tip_error_bound_95_mm"]
    assert bound > tip_error  # the play in the guides and the hand are in it
    shown = await p.text_content("#tip-bound") or ""
    assert shown.startswith(f"within {await _fixed(p, bound, 1)} mm") and "guide play" in shown
    # This simulated robot was never identified: the bound says so, and counts its URDF's
    # larger error.
    assert "not identified" in shown
    # No needle in the guides yet: no depth, and the reason in its place.
    assert await p.text_content("#measured-depth") == "needle-hub marker not seen"
    # The annotated camera stream is live in the panel.
    await p.wait_for_function("document.querySelector('#camera').naturalWidth > 0")
    # Insertion confirmed: the panel shows its result as journaled, the simulator's truth
    # labelled as such.
    await p.click("[data-action=insert]")
    await p.wait_for_selector("#state[data-state=INSERTING]")
    # The camera measures the depth live from the needle-hub marker as the hand pushes: it
    # starts at the skin (a tenth of a millimetre either side: a full suite once read -0.1)
    # and grows. 5 mm in is the hand's half second, at 10 mm/s.
    await p.wait_for_function(
        """() => {
          const t = document.querySelector('#measured-depth').textContent;
          return t.endsWith('mm to go') && parseFloat(t) > 5.0;
        }""",
        timeout=15_000,
    )
    measured_mm = float((await p.text_content("#measured-depth") or "").split(" mm")[0])
    assert 5.0 < measured_mm <= guidance["insertion_depth_mm"] + 1.5
    await p.click("[data-action=insertion_complete]")
    await p.wait_for_selector("#state[data-state=INSERTED]")
    await p.wait_for_selector("#result:not([hidden])")
    final = d.service.insert.final
    assert final is not None
    text = await p.text_content("#result-text") or ""
    assert f"within {final['tip_error_bound_95_mm']:.1f} mm" in text
    assert f"(plan {final['plan_id']})" in text
    truth = await p.text_content("#result-truth")
    assert truth == f"Simulator truth: {final['sim_true_error_mm']:.2f} mm from the target"
    await p.click("[data-action=retract]")
    await p.wait_for_selector("#state[data-state=RETRACTED]")
    await p.wait_for_selector("#result", state="hidden")
