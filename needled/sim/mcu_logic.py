"""The firmware core's behaviour in Python, for the simulated MCU.

A line-for-line port of firmware/src/core.cpp (same table, same rules, same 1 kHz tick),
so the host can be tested against a simulated MCU without hardware; the conformance suite
runs the same scenarios against both and fails where they differ.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Callable
from dataclasses import dataclass

from needled.motion import protocol as proto
from needled.motion import protocol_table as T
from needled.motion.framing import Frame, FrameDecoder, pack_frame

GRAY = (0x0, 0x1, 0x3, 0x2)
STEP_UNIT_CHZ = 100_000  # 1000 ticks/s * 100 (rates are in 0.01 steps/s)
DEFAULT_MIN_STEPS = -400
DEFAULT_MAX_STEPS = 400
E = T.ERRORS
SR = T.STOP_REASONS


@dataclass
class ChannelState:
    position: int = 0
    target: int = 0
    rate_chz: int = 0
    acc: int = 0
    phase: int = 0
    min_steps: int = DEFAULT_MIN_STEPS
    max_steps: int = DEFAULT_MAX_STEPS
    max_rate_chz: int = T.DEFAULT_RATE_CHZ


#: Called on every valve-phase change: (channel, new phase 0..3, step rate in steps/s).
PhaseHook = Callable[[int, int, float], None]


class McuLogic:
    """Protocol and stepping state of one MCU; bytes in, bytes out, time by tick()."""

    def __init__(
        self, reset_cause: int, on_phase: PhaseHook | None = None, *, boot_id: int = 1
    ) -> None:
        self.boot_id = boot_id & 0xFFFF
        self.tx_dropped = 0  # the firmware's full transmit ring; this port queues unbounded
        self.ch = [ChannelState() for _ in range(T.CHANNELS)]
        self.now_ms = 0
        self.last_valid_ms = 0
        self.last_report_ms = 0
        self.report_seq = 0
        self.last_seq = 0
        self.cmd_count = 0
        self.identified = False
        self.faults = 0
        self.stop_reason = 0
        self.estop_active = False
        self.report_now = False
        self.reset_cause = reset_cause
        self._last_resp: tuple[str, int, int] | None = None
        self._decoder = FrameDecoder()
        self._on_phase = on_phase
        self.tx: deque[bytes] = deque()
        #: Executed sequenced commands (seq, name, fields), for tests and benches.
        self.executed: deque[tuple[int, str, dict[str, int]]] = deque(maxlen=100_000)

    @property
    def rx_errors(self) -> int:
        return self._decoder.errors & 0xFFFF

    # --- output ---------------------------------------------------------------------
    def _send(self, name: str, seq: int, **fields: object) -> None:
        data, _ = pack_frame(proto.SPECS[name].id, seq, proto.body(name, **fields))
        self.tx.append(data)

    def moving_mask(self) -> int:
        return sum(1 << i for i, c in enumerate(self.ch) if c.position != c.target)

    def valves(self) -> int:
        return sum(GRAY[c.phase & 3] << (2 * i) for i, c in enumerate(self.ch))

    def _send_state(self) -> None:
        self._send(
            "STATE",
            self.report_seq,
            uptime_ms=self.now_ms & 0xFFFFFFFF,
            last_seq=self.last_seq,
            cmd_count=self.cmd_count & 0xFFFF,
            rx_errors=self.rx_errors,
            faults=self.faults,
            moving_mask=self.moving_mask(),
            stop_reason=self.stop_reason,
            valves=self.valves(),
            position_steps=[c.position for c in self.ch],
            target_steps=[c.target for c in self.ch],
            boot_id=self.boot_id,
            tx_dropped=self.tx_dropped,
        )
        self.report_seq = (self.report_seq + 1) & 0xFFFF
        self.last_report_ms = self.now_ms
        self.report_now = False

    def _respond(self, seq: int, kind: str, cmd: int, arg: int) -> None:
        if kind == "ACK":
            self._send("ACK", seq, cmd=cmd, cmd_crc=arg)
        else:
            self._send("NAK", seq, cmd=cmd, error=arg)

    # --- safety ---------------------------------------------------------------------
    def _stop_channels(self, mask: int, reason: int) -> None:
        was = self.moving_mask() & mask
        for i, c in enumerate(self.ch):
            if mask & (1 << i):
                c.target = c.position
        if was or reason in (SR["WATCHDOG"], SR["ESTOP"]):
            self.stop_reason = reason
            self.report_now = True

    def _shutdown(self, fault: int, reason: int) -> None:
        if self.faults & fault:
            return
        self.faults |= fault
        self._stop_channels(0xFF, reason)

    # --- input ----------------------------------------------------------------------
    def rx(self, data: bytes) -> None:
        for frame in self._decoder.feed(data):
            self.handle_frame(frame)

    def _execute(self, name: str, f: dict[str, int]) -> int:
        if name == "MOVE":
            if f["channel"] >= T.CHANNELS:
                return E["BAD_CHANNEL"]
            c = self.ch[f["channel"]]
            if self.faults:
                return E["FAULT_LATCHED"]
            if not c.min_steps <= f["target_steps"] <= c.max_steps:
                return E["OUT_OF_RANGE"]
            if f["rate_chz"] == 0 or f["rate_chz"] > c.max_rate_chz:
                return E["RATE_TOO_HIGH"]
            if c.position == c.target:
                c.acc = STEP_UNIT_CHZ
            c.target = f["target_steps"]
            c.rate_chz = f["rate_chz"]
            if c.target != c.position:
                self.stop_reason = SR["NONE"]
            return E["NONE"]
        if name == "STOP":
            self._stop_channels(f["channel_mask"], SR["STOP_COMMAND"])
            self.report_now = True
            return E["NONE"]
        if name == "SET_ZERO":
            if f["channel"] >= T.CHANNELS:
                return E["BAD_CHANNEL"]
            c = self.ch[f["channel"]]
            if c.position != c.target:
                return E["BUSY"]
            c.position = c.target = f["position_steps"]
            self.report_now = True
            return E["NONE"]
        if name == "SET_LIMITS":
            if f["channel"] >= T.CHANNELS:
                return E["BAD_CHANNEL"]
            c = self.ch[f["channel"]]
            if c.position != c.target:
                return E["BUSY"]
            if (
                f["min_steps"] > f["max_steps"]
                or f["max_rate_chz"] == 0
                or f["max_rate_chz"] > T.MAX_RATE_CHZ
            ):
                return E["BAD_LIMITS"]
            c.min_steps, c.max_steps, c.max_rate_chz = (
                f["min_steps"],
                f["max_steps"],
                f["max_rate_chz"],
            )
            return E["NONE"]
        if name == "CLEAR_FAULTS":
            if self.estop_active:
                return E["ESTOP_ACTIVE"]
            self.faults = 0
            self.report_now = True
            return E["NONE"]
        return E["UNKNOWN_MESSAGE"]

    def handle_frame(self, frame: Frame) -> None:
        spec = proto.BY_ID.get(frame.type)
        if spec is None or spec.direction != "h2m":
            self._respond(frame.seq, "NAK", frame.type, E["UNKNOWN_MESSAGE"])
            return
        if len(frame.body) != spec.codec.size:
            self._respond(frame.seq, "NAK", frame.type, E["BAD_LENGTH"])
            return
        self.last_valid_ms = self.now_ms
        msg = proto.decode(frame)
        seq = frame.seq
        if spec.name == "HEARTBEAT":
            return
        if spec.name == "IDENTIFY":
            if msg["host_protocol_version"] == T.PROTOCOL_VERSION:
                self.identified = True
                self.last_seq = seq
                self._last_resp = None
            self._send(
                "IDENTIFY_REPLY",
                seq,
                protocol_version=T.PROTOCOL_VERSION,
                table_crc=T.TABLE_CRC,
                firmware_version=T.FIRMWARE_VERSION,
                channels=T.CHANNELS,
                max_rate_chz=T.MAX_RATE_CHZ,
                report_period_ms=T.REPORT_PERIOD_MS,
                host_watchdog_ms=T.HOST_WATCHDOG_MS,
                reset_cause=self.reset_cause,
                boot_id=self.boot_id,
            )
            return
        if not self.identified:
            self._respond(seq, "NAK", frame.type, E["NOT_IDENTIFIED"])
            return
        d = (seq - self.last_seq) & 0xFFFF
        if d == 0:
            if self._last_resp is not None:
                self._respond(seq, *self._last_resp)
            else:
                self._respond(seq, "NAK", frame.type, E["STALE_SEQ"])
            return
        if d >= 0x8000:
            self._respond(seq, "NAK", frame.type, E["STALE_SEQ"])
            return
        err = self._execute(spec.name, dict(msg.fields))
        self.last_seq = seq
        if err == E["NONE"]:
            self.cmd_count += 1
            self._last_resp = ("ACK", frame.type, frame.crc)
            self.executed.append((seq, spec.name, dict(msg.fields)))
        else:
            self._last_resp = ("NAK", frame.type, err)
        self._respond(seq, *self._last_resp)

    # --- time -----------------------------------------------------------------------
    def _step(self, i: int) -> None:
        c = self.ch[i]
        if c.position == c.target:
            return
        c.acc += c.rate_chz
        if c.acc < STEP_UNIT_CHZ:
            return
        c.acc -= STEP_UNIT_CHZ
        if c.acc >= STEP_UNIT_CHZ:
            c.acc = 0
        if c.target > c.position:
            c.position += 1
            c.phase = (c.phase + 1) & 3
        else:
            c.position -= 1
            c.phase = (c.phase + 3) & 3
        if self._on_phase is not None:
            self._on_phase(i, c.phase, c.rate_chz / 100.0)
        if c.position == c.target:
            self.stop_reason = SR["REACHED"]
            self.report_now = True

    def tick(self, now_ms: int, estop_active: bool, host_heard: bool = False) -> None:
        """One millisecond of firmware time (call once per ms, in order). ``host_heard``:
        the host's bytes for this millisecond are known to be waiting (the simulator itself
        did not run meanwhile), so the host watchdog must not count it as silence."""
        self.now_ms = now_ms
        self.estop_active = estop_active
        if estop_active:
            self._shutdown(T.FAULTS["ESTOP"], SR["ESTOP"])
        if host_heard:
            self.last_valid_ms = max(self.last_valid_ms, now_ms - T.HOST_WATCHDOG_MS + 1)
        if self.identified and now_ms - self.last_valid_ms >= T.HOST_WATCHDOG_MS:
            self._shutdown(T.FAULTS["WATCHDOG"], SR["WATCHDOG"])
        for i in range(T.CHANNELS):
            self._step(i)
        if self.report_now or now_ms - self.last_report_ms >= T.REPORT_PERIOD_MS:
            self._send_state()
