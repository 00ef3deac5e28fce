"""GENERATED from firmware/protocol.toml by firmware/tools/gen_protocol.py: do not edit.

The host's copy of the message table; a test checks it against the table.
"""

from __future__ import annotations

PROTOCOL_VERSION = 2
TABLE_CRC = 0xAA5D
FIRMWARE_VERSION = 0x0200
CHANNELS = 4
MAX_FRAME_BYTES = 48
HOST_WATCHDOG_MS = 500
REPORT_PERIOD_MS = 20
MAX_RATE_CHZ = 3000
DEFAULT_RATE_CHZ = 800

# name: (id, direction, sequenced, struct format, field names, field counts)
MESSAGES: dict[str, tuple[int, str, bool, str, tuple[str, ...], tuple[int, ...]]] = {
    "IDENTIFY": (
        0x01,
        "h2m",
        False,
        "<H",
        ("host_protocol_version",),
        (1,),
    ),
    "HEARTBEAT": (
        0x02,
        "h2m",
        False,
        "<",
        (),
        (),
    ),
    "MOVE": (
        0x10,
        "h2m",
        True,
        "<BhH",
        (
            "channel",
            "target_steps",
            "rate_chz",
        ),
        (
            1,
            1,
            1,
        ),
    ),
    "STOP": (
        0x11,
        "h2m",
        True,
        "<B",
        ("channel_mask",),
        (1,),
    ),
    "SET_ZERO": (
        0x12,
        "h2m",
        True,
        "<Bh",
        (
            "channel",
            "position_steps",
        ),
        (
            1,
            1,
        ),
    ),
    "SET_LIMITS": (
        0x13,
        "h2m",
        True,
        "<BhhH",
        (
            "channel",
            "min_steps",
            "max_steps",
            "max_rate_chz",
        ),
        (
            1,
            1,
            1,
            1,
        ),
    ),
    "CLEAR_FAULTS": (
        0x14,
        "h2m",
        True,
        "<",
        (),
        (),
    ),
    "IDENTIFY_REPLY": (
        0x81,
        "m2h",
        False,
        "<HHHBHBHBH",
        (
            "protocol_version",
            "table_crc",
            "firmware_version",
            "channels",
            "max_rate_chz",
            "report_period_ms",
            "host_watchdog_ms",
            "reset_cause",
            "boot_id",
        ),
        (
            1,
            1,
            1,
            1,
            1,
            1,
            1,
            1,
            1,
        ),
    ),
    "ACK": (
        0x82,
        "m2h",
        False,
        "<BH",
        (
            "cmd",
            "cmd_crc",
        ),
        (
            1,
            1,
        ),
    ),
    "NAK": (
        0x83,
        "m2h",
        False,
        "<BB",
        (
            "cmd",
            "error",
        ),
        (
            1,
            1,
        ),
    ),
    "STATE": (
        0x84,
        "m2h",
        False,
        "<IHHHBBBB4h4hHH",
        (
            "uptime_ms",
            "last_seq",
            "cmd_count",
            "rx_errors",
            "faults",
            "moving_mask",
            "stop_reason",
            "valves",
            "position_steps",
            "target_steps",
            "boot_id",
            "tx_dropped",
        ),
        (
            1,
            1,
            1,
            1,
            1,
            1,
            1,
            1,
            4,
            4,
            1,
            1,
        ),
    ),
}

ERRORS: dict[str, int] = {
    "NONE": 0,
    "UNKNOWN_MESSAGE": 1,
    "BAD_LENGTH": 2,
    "NOT_IDENTIFIED": 3,
    "STALE_SEQ": 4,
    "BAD_CHANNEL": 5,
    "OUT_OF_RANGE": 6,
    "RATE_TOO_HIGH": 7,
    "FAULT_LATCHED": 8,
    "BUSY": 9,
    "ESTOP_ACTIVE": 10,
    "BAD_VERSION": 11,
    "BAD_LIMITS": 12,
}

FAULTS: dict[str, int] = {
    "ESTOP": 1,
    "WATCHDOG": 2,
}

STOP_REASONS: dict[str, int] = {
    "NONE": 0,
    "REACHED": 1,
    "STOP_COMMAND": 2,
    "WATCHDOG": 3,
    "ESTOP": 4,
}

RESET_CAUSES: dict[str, int] = {
    "POWER_ON": 1,
    "EXTERNAL": 2,
    "BROWN_OUT": 4,
    "WATCHDOG": 8,
    "JTAG": 16,
}
