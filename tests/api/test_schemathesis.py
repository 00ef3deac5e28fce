"""The REST API against its own OpenAPI document, fuzzed by schemathesis (every check: no
5xx, documented status codes and bodies, Allow on 405, schema-valid requests accepted)."""

from __future__ import annotations

import asyncio
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import pytest

from needled import config
from needled.daemon import Daemon

pytestmark = [pytest.mark.slow, pytest.mark.timeout(240)]

# Left out: STOP (it latches ESTOP, and every later request would be a 409; it is tested
# from every interface in tests/integration/test_stop_everywhere.py), the shutdown, and
# the streams that never end (events, MJPEG, the journal's export).
EXCLUDED = "stop|shutdown|events|mjpeg|export"
# JSON Schema cannot say "no two fiducials coincide" or "not all on one line": such a set
# is refused with a 422 and its reason, which schemathesis reads as a schema-valid request
# rejected. The only failure accepted.
ACCEPTED = {("POST /api/v1/registration", "ST202")}


@pytest.fixture
def test_config(full_config: config.Config) -> config.Config:
    """The conftest's daemon, with its camera: the camera's and identification's routes
    answer as on the cart (without one they are a documented 503, which schemathesis
    counts as a server error)."""
    return full_config


@pytest.mark.asyncio
@pytest.mark.parametrize("token", ["clinician-dev", "planner-dev", "service-dev"])
async def test_schemathesis_finds_nothing_but_the_semantic_refusal(
    daemon: Daemon, tmp_path: Path, token: str
) -> None:
    st = Path(sys.executable).with_name("st")
    report = tmp_path / "junit.xml"
    proc = await asyncio.create_subprocess_exec(
        *(str(st), "run", f"http://127.0.0.1:{daemon.api.port}/openapi.json"),
        *("-H", f"Authorization: Bearer {token}", "-n", "4", "--seed", "1"),
        *("--checks", "all", "--request-timeout", "5", "--exclude-path-regex", EXCLUDED),
        *("--report", "junit", "--report-junit-path", str(report), "--no-color"),
        stdout=asyncio.subprocess.PIPE,
        stderr=asyncio.subprocess.STDOUT,
        # Its cache of past failures (.schemathesis/, replayed first) stays with this run.
        cwd=tmp_path,
    )
    out, _ = await proc.communicate()
    assert report.exists(), out.decode(errors="replace")[-3000:]
    root = ET.parse(report).getroot()
    tested = int(root.attrib["tests"])
    found = {
        (case.attrib["name"], (f.attrib.get("message") or "").split()[0])
        for case in root.iter("testcase")
        for f in case
        if f.tag in ("failure", "error")
    }
    assert tested >= 25, out.decode(errors="replace")[-3000:]  # every operation but those left out
    assert found <= ACCEPTED, (found - ACCEPTED, out.decode(errors="replace")[-4000:])
