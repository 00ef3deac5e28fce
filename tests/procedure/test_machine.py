from __future__ import annotations

import asyncio
import json
from collections.abc import AsyncIterator
from pathlib import Path

import pytest
import pytest_asyncio

from needled.events import EventBus
from needled.journal import Journal
from needled.procedure.machine import (
    ALL,
    LATCHED,
    MOVING,
    NEEDLE_IN,
    STATE_TOPIC,
    TABLE,
    ProcedureMachine,
    State,
    WrongState,
    allowed_triggers,
    table_json,
    transition,
)


@pytest_asyncio.fixture
async def journal(tmp_path: Path) -> AsyncIterator[Journal]:
    j = Journal(tmp_path / "j.sqlite3")
    await j.start()
    yield j
    await j.stop()


def test_every_state_is_reachable_and_can_always_stop() -> None:
    targets = {t.target for t in TABLE} | {State.UNCALIBRATED}
    assert targets == set(ALL)
    for state in ALL:
        assert "estop" in allowed_triggers(state)
        if state != State.FAULT:
            assert "fault" in allowed_triggers(state)


def test_nothing_moves_the_robot_with_a_needle_in_the_patient() -> None:
    for t in TABLE:
        if t.target in MOVING:
            assert not (t.sources & NEEDLE_IN), t.trigger
            assert not (t.sources & LATCHED), t.trigger


def test_only_clinicians_start_motion_and_latches_are_left_only_by_reset() -> None:
    for t in TABLE:
        if t.target in MOVING and t.trigger == "identify":
            assert t.roles == {"service"}  # identification is the service role's alone
        elif t.target in MOVING:
            assert "planner" not in t.roles and "clinician" in t.roles
        if t.sources & LATCHED and t.target not in LATCHED:
            assert t.trigger.startswith("reset_")


def test_table_json_is_the_table() -> None:
    doc = json.loads(table_json())
    assert [t["trigger"] for t in doc["transitions"]] == [t.trigger for t in TABLE]
    assert set(doc["states"]) == {s.value for s in State}


@pytest.mark.asyncio
async def test_happy_path_is_journaled_and_published(journal: Journal) -> None:
    bus = EventBus()
    sub = bus.subscribe("procedure")
    m = ProcedureMachine(journal, bus)
    for trigger in [
        "calibrate",
        "calibration_done",
        "plan",
        "approve",
        "positioning_done",
        "insert",
        "insertion_complete",
        "retract",
        "retraction_done",
    ]:
        await m.fire(trigger, cause="test", actor="clinician")
    assert m.state == State.READY and m.position_known
    records = await journal.query(kind="procedure.transition")
    assert [r.payload["trigger"] for r in records][:2] == ["calibrate", "calibration_done"]
    assert len(records) == 9 and sub.pending() == 9
    assert (await sub.get()).topic == STATE_TOPIC.name


@pytest.mark.asyncio
async def test_wrong_state_changes_nothing_and_says_why(journal: Journal) -> None:
    m = ProcedureMachine(journal, EventBus())
    with pytest.raises(WrongState, match="cannot approve in state UNCALIBRATED"):
        await m.fire("approve", "test")
    assert m.state == State.UNCALIBRATED
    assert await journal.count() == 0


@pytest.mark.asyncio
async def test_estop_latches_and_reset_depends_on_position(journal: Journal) -> None:
    m = ProcedureMachine(journal, EventBus())
    await m.fire("calibrate", "t")
    await m.fire("calibration_done", "t")
    await m.fire("estop", "STOP pressed", actor="planner")
    assert m.state == State.ESTOP and m.latched_reason == "STOP pressed"
    # Refused with the latch's cause: a planning system must be able to say what to fix.
    with pytest.raises(WrongState, match=r"in state ESTOP \(STOP pressed\); allowed here"):
        await m.fire("calibrate", "t")
    await m.reset("clinician")
    assert m.state == State.READY  # zero still known
    with pytest.raises(WrongState, match=r"cannot reset in state READY; allowed"):
        await m.reset("clinician")  # no latch, no cause said
    await m.fire("fault", "link lost")
    await m.lose_position("link lost during motion")
    assert m.state == State.FAULT  # stays latched
    await m.reset("clinician")
    assert m.state == State.UNCALIBRATED


@pytest.mark.asyncio
async def test_position_lost_from_anywhere_requires_recalibration(journal: Journal) -> None:
    m = ProcedureMachine(journal, EventBus())
    await m.fire("calibrate", "t")
    await m.fire("calibration_done", "t")
    await m.fire("plan", "t")
    await m.fire("approve", "t")
    await m.lose_position("MCU reset")
    assert m.state == State.UNCALIBRATED and not m.position_known


@pytest.mark.asyncio
async def test_estop_during_a_pending_transition_wins(journal: Journal) -> None:
    m = ProcedureMachine(journal, EventBus())
    await m.fire("calibrate", "t")
    await m.fire("calibration_done", "t")
    pending = asyncio.create_task(m.fire("plan", "t"))
    await asyncio.sleep(0)  # plan is now waiting on the journal
    m.latch_now("estop", "STOP", "clinician")
    with pytest.raises(WrongState):
        await pending
    assert m.state == State.ESTOP
    await m.flush()
    kinds = [r.kind for r in await journal.query(kind="procedure")]
    assert "procedure.superseded" in kinds
    last = (await journal.query(kind="procedure.transition"))[-1]
    assert last.payload["trigger"] == "estop"


_CLINICIAN = "clinician"


def test_no_path_from_a_needle_in_the_patient_to_motion_without_retraction() -> None:
    """Whatever happens (STOP, FAULT, position lost, reset), motion is reachable from a
    needle-in state only through a clinician's confirmation that the needle is out of the
    robot's guides: withdrawn, or let go of in the patient (multi-electrode), where it stays
    an obstacle that every later move keeps clear of (tests/integration/test_electrodes.py)."""
    confirm = {
        "retraction_done",
        "retraction_done_uncalibrated",
        "release_needle",
        "release_needle_uncalibrated",
    }
    assert all(_CLINICIAN in transition(t).roles for t in confirm)
    # Over-approximate the runtime: every reset variant is possible from a latch.
    frontier, seen = [State.INSERTING, State.INSERTED], set()
    while frontier:
        state = frontier.pop()
        if state in seen:
            continue
        seen.add(state)
        for t in TABLE:
            if state in t.sources and t.trigger not in confirm:
                if t.trigger in ("reset_ready", "reset_uncalibrated"):
                    continue  # never chosen while a needle is in (see next test)
                frontier.append(t.target)
    assert not (seen & MOVING), seen & MOVING


@pytest.mark.asyncio
async def test_reset_with_a_needle_in_waits_for_its_retraction(journal: Journal) -> None:
    m = ProcedureMachine(journal, EventBus())
    for trigger in [
        "calibrate",
        "calibration_done",
        "plan",
        "approve",
        "positioning_done",
        "insert",
        "insertion_complete",
    ]:
        await m.fire(trigger, "t")
    await m.fire("estop", "STOP")
    await m.lose_position("MCU reset while stopped")
    await m.reset("clinician")
    assert m.state == State.RETRACTED and m.needle_in
    for forbidden in ("calibrate", "approve", "plan"):
        with pytest.raises(WrongState):
            await m.fire(forbidden, "t")
    await m.fire("retraction_done_uncalibrated", "needle out")
    assert m.state == State.UNCALIBRATED and not m.needle_in


_NEEDLE_STATES = {"INSERTING", "INSERTED", "RETRACTED"}


@pytest.mark.asyncio
@pytest.mark.parametrize("clean", [True, False])
@pytest.mark.parametrize("was", [s.value for s in State])
async def test_a_restart_recovers_from_every_state_the_last_run_ended_in(
    journal: Journal, was: str, clean: bool
) -> None:
    """RETRACTED (still, until the needle is confirmed out) when a needle may be in the
    patient, UNCALIBRATED otherwise; said so, and journaled, unless nothing was under way."""
    for needle_in in (True, False) if was in ("FAULT", "ESTOP") else (was in _NEEDLE_STATES,):
        m = ProcedureMachine(journal, EventBus())
        last = {"from": "READY", "to": was, "trigger": "t", "needle_in": needle_in}
        await m.recover(last, clean)
        assert m.state == (State.RETRACTED if needle_in else State.UNCALIBRATED)
        assert m.needle_in is needle_in and m.position_known is False
        if was == "UNCALIBRATED" and clean:
            assert m.recovery is None
            continue
        assert m.recovery is not None
        assert m.recovery["previous_state"] == was and m.recovery["clean_stop"] is clean
        assert ("unclean stop" in m.recovery["note"]) is (not clean)
        assert ("needle may be in the patient" in m.recovery["note"]) is needle_in
        assert not m.can("calibrate") if needle_in else m.can("calibrate")


@pytest.mark.asyncio
async def test_a_journal_from_before_needle_in_was_recorded_errs_towards_the_needle(
    journal: Journal,
) -> None:
    m = ProcedureMachine(journal, EventBus())
    await m.recover({"from": "INSERTED", "to": "ESTOP", "trigger": "estop"}, clean=False)
    assert m.state == State.RETRACTED


@pytest.mark.asyncio
async def test_every_transition_record_says_whether_a_needle_may_be_in(journal: Journal) -> None:
    m = ProcedureMachine(journal, EventBus())
    for trigger in ("calibrate", "calibration_done", "plan", "approve", "positioning_done"):
        await m.fire(trigger, "t")
    await m.fire("insert", "t")
    m.latch_now("estop", "STOP", "clinician")
    await m.flush()
    await m.reset("clinician")
    await m.fire("retraction_done", "t")
    records = await journal.query(kind="procedure.transition")
    flags = [(r.payload["to"], r.payload["needle_in"]) for r in records]
    assert flags[-4:] == [
        ("INSERTING", True),
        ("ESTOP", True),
        ("RETRACTED", True),
        ("READY", False),
    ]
