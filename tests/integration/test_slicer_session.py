"""A whole BRP session as 3D Slicer has it, Slicer's side played by pyigtl (its own thread,
its own CRC-64), against the daemon with the simulated robot, MCU and camera: workphases,
registration, a target, the clinician's approval and the move as Slicer sees them (position
pushes measured), insertion, the needle seen by the scanner, retraction, STOP."""

from __future__ import annotations

import asyncio
import struct
import time
from collections.abc import AsyncIterator, Callable
from typing import Any

import httpx
import numpy as np
import pyigtl  # type: ignore[import-untyped]
import pyigtl.messages  # type: ignore[import-untyped]
import pytest
import pytest_asyncio

from needled import config
from needled.daemon import Daemon
from needled.igtl import codec

CLINICIAN = {"Authorization": "Bearer clinician-dev"}
PLANNER = {"Authorization": "Bearer planner-dev"}

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]


class StatusMessage(pyigtl.MessageBase):  # type: ignore[misc]
    """OpenIGTLink STATUS, which pyigtl does not decode: code, subcode, error name, text."""

    def __init__(self, timestamp: float | None = None, device_name: str | None = None) -> None:
        super().__init__(timestamp=timestamp, device_name=device_name)
        self._message_type = "STATUS"
        self.code, self.subcode, self.error_name, self.text = 0, 0, "", ""

    def _unpack_content(self, content: bytes) -> None:
        self.code, self.subcode, name = struct.unpack_from(">Hq20s", content)
        self.error_name = name.split(b"\0", 1)[0].decode()
        self.text = content[30:].split(b"\0", 1)[0].decode()


pyigtl.messages.message_type_to_class_constructor["STATUS"] = StatusMessage


class _Recorded(dict[str, Any]):
    """pyigtl keeps the latest message of each device name; every one is recorded here."""

    def __init__(self, log: list[tuple[float, Any]]) -> None:
        super().__init__()
        self._log = log

    def __setitem__(self, key: str, value: Any) -> None:
        self._log.append((time.monotonic(), value))
        super().__setitem__(key, value)


class Slicer:
    def __init__(self, port: int) -> None:
        self.log: list[tuple[float, Any]] = []
        self.client = pyigtl.OpenIGTLinkClient("127.0.0.1", port)
        self.client.incoming_messages = _Recorded(self.log)
        self.read = 0  # messages already taken by expect()
        self._ids = 0

    def send(self, message: Any) -> None:
        self.client.send_message(message, wait=False)

    def command(self, phase: str) -> str:
        self._ids += 1
        ident = f"{self._ids:03d}"
        self.send(pyigtl.StringMessage(phase, device_name=f"CMD_{ident}"))
        return ident

    def transform(self, prefix: str, matrix: np.ndarray) -> str:
        self._ids += 1
        ident = f"{self._ids:03d}"
        self.send(pyigtl.TransformMessage(matrix, device_name=f"{prefix}_{ident}"))
        return ident

    async def expect(
        self, device: str, timeout_s: float = 10.0, where: Callable[[Any], bool] | None = None
    ) -> Any:
        """The next message named ``device`` (and satisfying ``where``) after those already
        taken; others are skipped."""
        async with asyncio.timeout(timeout_s):
            while True:
                for i in range(self.read, len(self.log)):
                    m = self.log[i][1]
                    if m.device_name == device and (where is None or where(m)):
                        self.read = i + 1
                        return self.log[i][1]
                await asyncio.sleep(0.01)

    def named(self, device: str, since_s: float = 0.0) -> list[tuple[float, Any]]:
        return [(t, m) for t, m in self.log if m.device_name == device and t >= since_s]


@pytest_asyncio.fixture
async def session(
    exact_config: config.Config,
) -> AsyncIterator[tuple[Daemon, httpx.AsyncClient, Slicer]]:
    d = Daemon(exact_config)
    await d.start()
    assert d.igtl is not None
    slicer = Slicer(d.igtl.port)
    try:
        async with httpx.AsyncClient(base_url=f"http://127.0.0.1:{d.api.port}", timeout=10) as c:
            yield d, c, slicer
    finally:
        await asyncio.to_thread(slicer.client.stop)
        await d.stop()


async def _wait_state(d: Daemon, state: str, timeout_s: float = 60.0) -> None:
    async with asyncio.timeout(timeout_s):
        while d.state != state:  # noqa: ASYNC110 - the daemon's own state
            await asyncio.sleep(0.05)


def _distance_to_line(point: np.ndarray, pose: np.ndarray) -> float:
    offset = point - pose[:3, 3]
    z = pose[:3, 2] / np.linalg.norm(pose[:3, 2])
    return float(np.linalg.norm(offset - (offset @ z) * z))


@pytest.mark.asyncio
async def test_a_whole_brp_session_from_slicer(
    session: tuple[Daemon, httpx.AsyncClient, Slicer],
) -> None:
    d, c, slicer = session
    ack = await slicer.expect(f"ACK_{slicer.command('START_UP')}")
    assert ack.string == "START_UP"
    entered = await slicer.expect("CURRENT_STATUS")
    assert (entered.code, entered.error_name) == (codec.STATUS_OK, "START_UP")
    assert (await slicer.expect("START_UP")).code == codec.STATUS_OK

    # Registration: the robot's base in scanner RAS.
    slicer.command("CALIBRATION")
    assert (await slicer.expect("CALIBRATION")).code == codec.STATUS_OK
    a = np.radians(25.0)
    T_scanner_robot = np.eye(4)
    T_scanner_robot[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    T_scanner_robot[:3, 3] = [30.0, -80.0, 120.0]
    ident = slicer.transform("CLB", T_scanner_robot)
    assert np.allclose((await slicer.expect(f"ACK_{ident}")).matrix, T_scanner_robot, atol=1e-4)
    assert (await slicer.expect("CALIBRATION")).code == codec.STATUS_OK

    # TARGETING before the robot is zeroed: refused as the reference robot refuses it.
    slicer.command("TARGETING")
    refused = await slicer.expect("TARGETING")
    assert (refused.code, refused.error_name) == (codec.STATUS_ACCESS_DENIED, "NOT_CALIBRATED")

    # The clinician calibrates at the panel; Slicer hears each state change.
    # Refused until the simulated camera's first frames and the MCU's first report (a few
    # seconds; 20 were once not enough in a full suite): the last refusal says which.
    last = None
    try:
        async with asyncio.timeout(60):
            while True:
                last = await c.post("/api/v1/calibration", headers=CLINICIAN)
                if last.status_code == 202:
                    break
                await asyncio.sleep(0.3)
    except TimeoutError:
        refusal = "no answer" if last is None else f"{last.status_code} {last.text}"
        # The latched cause in the message: a starved host's MCU watchdog is rerun once.
        why = f"{d.state.value}: {d.service.machine.latched_reason}"
        raise AssertionError(f"calibration refused for 60 s: {refusal} ({why})") from None
    await _wait_state(d, "READY", 90)
    # The READY push may still be on its way (the daemon is READY when it sends it).
    await slicer.expect("CURRENT_STATUS", where=lambda m: m.error_name == "READY")
    changes = [m.error_name for _, m in slicer.named("CURRENT_STATUS")]
    assert changes[-2:] == ["CALIBRATING", "READY"], changes
    slicer.read = len(slicer.log)

    slicer.command("TARGETING")
    assert (await slicer.expect("TARGETING")).code == codec.STATUS_OK
    target_robot = np.array([10.0, -8.0, -40.0])
    target = np.eye(4)  # identity rotation: the robot chooses the line
    target[:3, 3] = (T_scanner_robot @ [*target_robot, 1.0])[:3]
    ident = slicer.transform("TGT", target)
    await slicer.expect(f"ACK_{ident}")
    planned = await slicer.expect("TARGET")
    assert planned.code == codec.STATUS_OK and "approves" in planned.text, planned.text
    reachable = (await slicer.expect("REACHABLE_TARGET")).matrix
    assert np.allclose(reachable[:3, 3], target[:3, 3], atol=1e-3)  # tip at the target

    slicer.command("MOVE_TO_TARGET")
    waiting = await slicer.expect("MOVE_TO_TARGET")
    assert (waiting.code, waiting.error_name) == (codec.STATUS_NOT_READY, "APPROVAL_REQUIRED")

    # The clinician approves at the panel: Slicer is told, then follows the move.
    plan_id = d.service.plan.plan_id  # type: ignore[union-attr]
    approved_s = time.monotonic()
    r = await c.post(f"/api/v1/plans/{plan_id}/approve", headers=CLINICIAN)
    assert r.status_code == 202, r.text
    moving = await slicer.expect("CURRENT_STATUS")
    assert moving.error_name == "POSITIONING" and "approved by" in moving.text, moving.text
    arrived = await slicer.expect("MOVE_TO_TARGET", 60)
    assert arrived.code == codec.STATUS_OK
    arrived_s = time.monotonic()
    pushes = [t for t, _ in slicer.named("CURRENT_POSITION", approved_s) if t <= arrived_s]
    assert len(pushes) >= 10, len(pushes)
    rate_hz = (len(pushes) - 1) / (pushes[-1] - pushes[0])
    gaps_s = np.diff(pushes)
    print(f"position pushes during the move: {rate_hz:.1f} Hz, longest gap {gaps_s.max():.3f} s")
    assert rate_hz >= 5.0
    # Where the robot stopped, as Slicer was told: the needle line through the target.
    last = slicer.named("CURRENT_POSITION")[-1][1].matrix
    assert _distance_to_line(target[:3, 3], last) < 1.0
    cos = abs(float(last[:3, 2] @ reachable[:3, 2]))  # float32 on the wire: may pass 1
    assert np.degrees(np.arccos(min(cos, 1.0))) < 1.0

    # The clinician inserts by hand and confirms; Slicer hears the target is reached.
    for action in ("start", "complete"):
        r = await c.post(f"/api/v1/insertion/{action}", headers=CLINICIAN)
        assert r.status_code == 200, r.text
    await slicer.expect("HAS_REACHED_TARGET", where=lambda m: m.string == "1")
    slicer.send(pyigtl.StringMessage("", device_name="CURRENT_POSITION"))
    await slicer.expect("CURRENT_POSITION")
    assert (await slicer.expect("IS_IN_TARGETING_POS")).string == "1"

    # The confirmation scan's needle, sent back: journaled against the plan's target.
    tip_robot = np.array(
        (await c.get("/api/v1/sim/truth", headers=PLANNER)).json()["needle_tip_mm"]
    )
    seen = last.copy()
    seen[:3, 3] = (T_scanner_robot @ [*tip_robot, 1.0])[:3]
    ident = slicer.transform("NPOS", seen)
    await slicer.expect(f"ACK_{ident}")
    noted = await slicer.expect("MOVE_TO_TARGET")
    true_error_mm = float(np.linalg.norm(tip_robot - target_robot))
    assert noted.code == codec.STATUS_OK and "mm from plan" in noted.text, noted.text
    records = (await c.get("/api/v1/journal?kind=igtl.needle_pose", headers=PLANNER)).json()
    assert records["records"][0]["payload"]["tip_to_target_mm"] == pytest.approx(
        true_error_mm, abs=1e-3
    )

    # Retraction is by hand: Slicer's request waits for the clinician's confirmation.
    slicer.send(pyigtl.StringMessage("", device_name="RETRACT_NEEDLE"))
    assert (await slicer.expect("ACK_RETRACT_NEEDLE")).code == codec.STATUS_OK
    pending = await slicer.expect("RETRACT_NEEDLE")
    assert (pending.code, pending.error_name) == (codec.STATUS_NOT_READY, "BY_HAND")
    r = await c.post("/api/v1/insertion/retract", headers=CLINICIAN)
    assert r.status_code == 200, r.text
    assert (await slicer.expect("RETRACT_NEEDLE")).code == codec.STATUS_OK

    # STOP from Slicer: the robot latches, and every client is told.
    stop_s = time.monotonic()
    slicer.command("STOP")
    assert (await slicer.expect("STOP")).code == codec.STATUS_OK
    assert d.state == "ESTOP"
    async with asyncio.timeout(5):  # the push may come before the command's own answer
        while not (  # noqa: ASYNC110 - pyigtl's thread fills the log
            latched := [
                m for _, m in slicer.named("CURRENT_STATUS", stop_s) if m.error_name == "ESTOP"
            ]
        ):
            await asyncio.sleep(0.01)
    assert latched[0].code == codec.STATUS_PANICK_MODE
    assert d.igtl is not None and d.igtl.errors == 0  # pyigtl's CRC-64 and ours agree
