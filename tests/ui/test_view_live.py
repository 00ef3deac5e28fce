"""The live 3D view in a real browser (Debian's chromium): it follows the procedure through
READY, PLANNED and POSITIONED, fed only by the bus, and matches the simulator's truth."""

from __future__ import annotations

import asyncio
import io
import socket
from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio
from playwright.async_api import Page, async_playwright

from needled import config
from needled.bench import simrun
from needled.daemon import Daemon
from needled.view.component import ViewComponent

from .browser import ARGS, nice_playwright_driver, niced_chromium, pytestmark  # noqa: F401

# WebGL without a GPU: chromium's software renderer.
VIEW_ARGS = [*ARGS, "--use-angle=swiftshader", "--enable-unsafe-swiftshader"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest_asyncio.fixture
async def viewed(exact_config: config.Config, tmp_path: Path) -> AsyncIterator[tuple[Daemon, Page]]:
    # Built exactly to its URDF: the view's robot is checked against the truth to 0.5 mm.
    # The camera at 6 fps (a D435 mode) with an ideal lens: a software-rendering browser,
    # the daemon and the simulator share this machine's two cores; the view is under test.
    camera = exact_config.sim.camera.model_copy(
        update={"fps_hz": 6.0, "distortion": (0.0, 0.0, 0.0, 0.0, 0.0)}
    )
    cfg = exact_config.model_copy(
        update={
            "view": config.ViewConfig(enabled=True, port=_free_port()),
            "sim": exact_config.sim.model_copy(update={"camera": camera}),
            # The loop-lag and camera-age monitors are tested elsewhere
            # (tests/procedure/test_safety.py). With a software-rendering browser on the same
            # two cores, even niced, they tripped this test, which is about the view: loop
            # lag up to 290 ms, and processed frames 150-380 ms old while moving (sampled
            # every 20 ms: the pipeline falls behind the simulator's renderer, 577 ms once).
            # And the camera's measurement window, in seconds, five times as long as at the
            # shipped 30 fps: the tracker counts frames (a lost marker searched for every
            # 10, one judged cut held up to 20), and 15 frames of 18 in 3 s at 6 fps left no
            # room; "Joint_0, Joint_1_2 not measured in 3.0 s (17 frames)" in one suite.
            # The following-error watch too (tests/procedure/test_safety.py, the STOP walk):
            # it tripped once in a clean-clone suite at 4.6 steps past its 0.2-step allowance
            # ("Joint_3_1: camera -13.2, MCU -18 steps"; frames up to 351 ms apart, loop lag
            # 61 ms), cause not traced; 10 steps still faults a joint that does not follow.
            "procedure": exact_config.procedure.model_copy(
                update={
                    "loop_lag_limit_ms": 500.0,
                    "camera_max_age_ms": 1500.0,
                    "measurement_timeout_s": 15.0,
                    "following_error_max_steps": 10.0,
                }
            ),
        }
    )
    d = Daemon(cfg)
    await d.start()
    try:
        async with async_playwright() as pw:
            nice_playwright_driver()
            browser = await pw.chromium.launch(
                executable_path=niced_chromium(tmp_path), args=VIEW_ARGS
            )
            page = await browser.new_page(viewport={"width": 900, "height": 700})
            await page.goto(f"http://127.0.0.1:{cfg.view.port}/")
            await page.wait_for_selector("canvas", timeout=30_000)
            yield d, page
            await browser.close()
    finally:
        await d.stop()


def _view(d: Daemon) -> ViewComponent:
    return next(c for c in d.components if isinstance(c, ViewComponent))


async def _shot(page: Page) -> np.ndarray:
    """The rendered canvas as pixels, once the scene has settled."""
    from PIL import Image

    await asyncio.sleep(1.5)
    png = await page.locator("canvas").first.screenshot()
    return np.asarray(Image.open(io.BytesIO(png)).convert("RGB"), dtype=np.int16)


def _changed_fraction(a: np.ndarray, b: np.ndarray) -> float:
    return float((np.abs(a - b).max(axis=2) > 24).mean())


async def _shot_until_changed(
    page: Page, since: np.ndarray, floor: float, timeout_s: float = 12.0
) -> tuple[np.ndarray, float]:
    """Shots until the canvas differs from ``since`` by more than ``floor``, or the last after
    ``timeout_s``: the browser draws what the scene sent once it gets the CPU (a full suite
    caught a plan a third drawn 1.5 s after it was sent)."""
    deadline = asyncio.get_running_loop().time() + timeout_s
    while True:
        shot = await _shot(page)
        changed = _changed_fraction(since, shot)
        if changed > floor or asyncio.get_running_loop().time() > deadline:
            return shot, changed


@pytest.mark.asyncio
@pytest.mark.timeout(180)
async def test_the_view_follows_ready_planned_positioned(
    viewed: tuple[Daemon, Page],
) -> None:
    d, page = viewed
    view = _view(d)
    assert view.scene is not None
    assert d.state.value != "FAULT", d.service.machine.latched_reason
    await simrun.calibrate(d)
    async with asyncio.timeout(10):
        while view.updates == 0:  # noqa: ASYNC110 - the view's own counter
            await asyncio.sleep(0.05)
    ready = await _shot(page)
    ready_pose = view.scene.measured
    # The control: nothing happens, nothing changes (beyond the camera's noise).
    still = _changed_fraction(ready, await _shot(page))
    assert still < 0.001, still

    plan = await d.service.submit_target("robot", (20.0, -8.0, -35.0), None, None, "test")
    assert plan.reachable
    # Above the control by a margin: the plan's line, target and ghost are thin (0.32 % of the
    # canvas), the camera's noise moved the robot's edges by 0.09 % in the same run, so five
    # times the control (once the margin) failed a plan that was fully drawn.
    floor = max(0.001, 2 * still)
    planned, appeared = await _shot_until_changed(page, ready, floor)
    assert view.scene.plan["target"] == plan.target_robot_mm  # the plan came over the bus
    assert view.scene.plan["workspace"] and view.scene.commanded == plan.step_plan.joints
    assert appeared > floor, appeared  # the line, target, ghost appeared

    await d.service.approve(plan.plan_id, "test")
    state = await simrun.wait_state(d, d.state, 60.0)
    assert state == "POSITIONED", await simrun.why(d)
    _positioned, moved = await _shot_until_changed(page, planned, floor)
    assert moved > floor, moved  # the robot moved in the view
    print(f"view changed: still {still:.5f}, planned {appeared:.4f}, positioned {moved:.4f}")
    # The measured robot in the view is where the simulated robot truly is.
    true = await simrun.true_joints(d)
    shown = view.scene.measured
    for joint, value in true.items():
        tol = 0.01 if joint == "Joint_0" else 0.5e-3  # rad, m: the camera's accuracy
        assert abs(shown[joint] - value) < tol, (joint, shown[joint], value)
    assert any(abs(shown[j] - ready_pose[j]) > 1e-3 for j in true)
    # The frustum sits where the camera's own marker measurements put it: near where the
    # simulated camera is mounted (the test knows the simulator's config; the view does not).
    assert view.scene.camera_pose is not None
    mounted_m = np.asarray(d.cfg.sim.camera.position_mm) / 1e3
    assert np.linalg.norm(view.scene.camera_pose[1] - mounted_m) < 0.01
