"""Multi-electrode sets: the layout's geometry, the obstacle check against the robot's own
collision model (its side rails, guide carriages and needle), and what the journal keeps."""

from __future__ import annotations

from collections.abc import AsyncIterator
from pathlib import Path

import numpy as np
import pytest
import pytest_asyncio

from needled import config
from needled.journal import Journal
from needled.kinematics.obstacles import Electrode
from needled.kinematics.service import Kinematics
from needled.procedure.clearance import Clearance, Route
from needled.procedure.electrodes import InPatient, layout, spacings_mm
from needled.procedure.insert import NeedleGeometry

REPO = Path(__file__).resolve().parents[2]
DOWN = np.array([0.0, 0.0, -1.0])


@pytest.mark.parametrize("count", [2, 3, 4, 5, 6])
def test_a_pattern_has_its_spacing_around_its_centre(count: int) -> None:
    centre = np.array([5.0, -3.0, -40.0])
    pairs = layout(centre, DOWN, count, 12.0)
    tips = [t for t, _ in pairs]
    assert len(tips) == count
    assert spacings_mm(tips) == pytest.approx([12.0] * count)
    assert np.allclose(np.mean(tips, axis=0), centre)
    for tip, entry in pairs:  # parallel, each 50 mm back up the axis
        assert np.allclose(entry - tip, [0.0, 0.0, 50.0])
    # A pair lies along the robot's y (the carriages' travel); a quarter turn puts it on x.
    a, b = (t for t, _ in layout(centre, DOWN, 2, 12.0))
    assert abs(a[0] - b[0]) < 1e-9 and abs(abs(a[1] - b[1]) - 12.0) < 1e-9
    a, b = (t for t, _ in layout(centre, DOWN, 2, 12.0, orientation_deg=90.0))
    assert abs(abs(a[0] - b[0]) - 12.0) < 1e-9


def test_converging_electrodes_enter_farther_apart_than_their_tips() -> None:
    pairs = layout(np.zeros(3), DOWN, 3, 15.0, convergence_deg=10.0)
    entries = [e for _, e in pairs]
    assert min(spacings_mm(entries)) > 15.0 * 1.2
    with pytest.raises(ValueError, match="2 to 6"):
        layout(np.zeros(3), DOWN, 7, 15.0)


@pytest_asyncio.fixture
async def kin() -> AsyncIterator[Kinematics]:
    cfg, _ = config.load(REPO / "config.toml")
    k = Kinematics(cfg.kinematics)
    await k.start()
    yield k
    await k.stop()


@pytest.mark.asyncio
async def test_the_frame_keeps_clear_of_an_inserted_electrode(kin: Kinematics) -> None:
    needle = NeedleGeometry(kin)
    clearance = Clearance(kin, needle, 3.0)
    first = await kin.plan_line((0.0, 0.0, -40.0), (0.0, 0.0, 10.0), None)
    line = needle.line_mm(first.joints)
    assert first.reachable and line is not None
    tip = needle.tip_mm(first.joints, first)
    electrode = Electrode("A", tuple(tip), tuple(line[0]))  # type: ignore[arg-type]

    async def plan(dx: float, dy: float) -> object:
        sp = await kin.plan_line((dx, dy, -40.0), (dx, dy, 10.0), None)
        assert sp.reachable, sp.reason
        # The move from where the needle was let go of, the guides drawing away from it.
        return await clearance.check_move([electrode], first.steps, sp, departing="A")

    # Along the carriages' travel (y) the guides draw straight out: clear.
    assert await plan(0.0, 15.0) is None
    assert await plan(0.0, -20.0) is None
    # Across it (x) the side rails, 15 mm either side of the needle, sweep through it.
    clash = await plan(15.0, 0.0)
    assert clash is not None and "side_link" in clash.part and clash.electrode == "A"
    assert "clearance 3.0 mm" in clash.describe()
    # The guides start inside the electrode they let go of: only that one may be so.
    sp = await kin.plan_line((0.0, 15.0, -40.0), (0.0, 15.0, 10.0), None)
    held = await clearance.check_move([electrode], first.steps, sp, departing=None)
    assert held is not None and held.at_fraction == 0.0 and held.distance_mm <= 0.0
    # Nothing in the patient: nothing to check.
    assert await clearance.check_move([], first.steps, sp) is None


@pytest.mark.asyncio
async def test_leaving_an_electrode_the_guides_slide_off_it_first(kin: Kinematics) -> None:
    """The guides let go of an electrode a step beside where the MCU's counts put them (the
    electrode is recorded where the camera saw the needle): moving every channel at once,
    that side rail's first step takes the bottom guide deeper into it. The route slides the
    top carriage along its travel first, then the rest, and each leg is checked."""
    assert kin.steps is not None
    needle = NeedleGeometry(kin)
    clearance = Clearance(kin, needle, 3.0)
    first = await kin.plan_line((0.0, 10.0, -40.0), (0.0, 10.0, 10.0), None)
    line = needle.line_mm(first.joints)
    assert first.reachable and line is not None
    electrode = Electrode("A", tuple(needle.tip_mm(first.joints, first)), tuple(line[0]))  # type: ignore[arg-type]
    nxt = await kin.plan_line((0.0, -5.0, -40.0), (0.0, -5.0, 10.0), None)
    assert nxt.reachable, nxt.reason
    channel = {spec.joint: c for c, spec in kin.steps.channels.items()}
    slider, side = channel["Joint_3_1"], channel["Joint_1_1"]
    # Where the MCU's counts put the robot at the electrode: no clash, all at once.
    assert await clearance.route_move([electrode], first.steps, nxt, "A") == Route()
    beside = {**first.steps, side: first.steps[side] + 1}
    route = await clearance.route_move([electrode], beside, nxt, "A")
    assert route.clash is None and route.legs == ({slider: nxt.steps[slider]},)
    # The same start is refused where no route helps: the electrode is not the one let go
    # of (the guides start inside an obstacle), ...
    held = await clearance.route_move([electrode], beside, nxt, None)
    assert held.legs == () and held.clash is not None and held.clash.at_fraction == 0.0
    # ... or the slider starts past the electrode and would carry the needle through it.
    past = {**first.steps, slider: first.steps[slider] + 1}
    through = await clearance.route_move([electrode], past, nxt, "A")
    assert through.legs == () and through.clash is not None
    assert through.clash.part == "needle_1_0" and through.clash.electrode == "A"
    # check_move is the route's clash.
    assert await clearance.check_move([electrode], beside, nxt, "A") is None


@pytest.mark.asyncio
async def test_the_journal_remembers_what_is_in_the_patient(tmp_path: Path) -> None:
    journal = Journal(tmp_path / "j.sqlite3")
    await journal.start()
    try:
        first = InPatient(journal)
        for name in ("s/1", "s/2"):
            await first.left_in(Electrode(name, (0.0, 0.0, -40.0), (0.0, 0.0, 60.0)), {})
        assert first.departing == "s/2"
        assert await first.removed_all("clinician") == 2
        await first.left_in(Electrode("t/1", (1.0, 2.0, -30.0), (1.0, 2.0, 70.0)), {})
        again = InPatient(journal)
        await again.restore()  # as at the next start
        assert [e.name for e in again.electrodes] == ["t/1"]
        assert again.electrodes[0].tip_mm == (1.0, 2.0, -30.0) and again.departing is None
    finally:
        await journal.stop()


def test_a_row_lies_along_the_carriages_travel() -> None:
    pairs = layout(np.array([0.0, 0.0, -40.0]), DOWN, 4, 12.0, row=True)
    tips = np.array([t for t, _ in pairs])
    assert np.allclose(tips[:, 0], 0.0) and np.allclose(np.diff(tips[:, 1]), -12.0)
    assert np.allclose(tips.mean(axis=0), [0.0, 0.0, -40.0])
    assert spacings_mm(list(tips)) == pytest.approx([12.0] * 4)
    # Converging with a middle electrode (an odd row): that one stays upright.
    middle_tip, middle_entry = layout(np.zeros(3), DOWN, 3, 12.0, 5.0, row=True)[1]
    assert np.allclose(middle_entry - middle_tip, [0.0, 0.0, 50.0])
