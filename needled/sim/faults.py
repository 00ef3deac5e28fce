"""Byte-level fault injection on a simulated serial line (drop, corrupt, duplicate, delay).

Used by the simulated MCU on both directions of its line, and by tests and the link bench
around any transport. Seeded: a run is reproducible from its generator.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass
class ByteFaults:
    """Per-byte probabilities, plus one-shot faults armed from tests or the sim API."""

    rng: np.random.Generator
    drop_probability: float = 0.0
    corrupt_probability: float = 0.0
    duplicate_probability: float = 0.0
    #: Extra latency the line adds to every chunk (s); order is kept.
    delay_s: float = 0.0
    dropped: int = 0
    corrupted: int = 0
    duplicated: int = 0
    _drop_next: int = field(default=0, repr=False)
    _corrupt_next: int = field(default=0, repr=False)

    def drop_next(self, n_bytes: int) -> None:
        """Drop the next ``n_bytes`` bytes that pass."""
        self._drop_next += n_bytes

    def corrupt_next(self, n_bytes: int) -> None:
        """Flip one random bit in each of the next ``n_bytes`` bytes."""
        self._corrupt_next += n_bytes

    def apply(self, data: bytes) -> bytes:
        """The bytes that reach the far end of the line for ``data`` sent."""
        if not (
            self.drop_probability
            or self.corrupt_probability
            or self.duplicate_probability
            or self._drop_next
            or self._corrupt_next
        ):
            return data
        out = bytearray()
        r = self.rng.random((len(data), 3))
        for i, b in enumerate(data):
            if self._drop_next > 0:
                self._drop_next -= 1
                self.dropped += 1
                continue
            if r[i, 0] < self.drop_probability:
                self.dropped += 1
                continue
            if self._corrupt_next > 0 or r[i, 1] < self.corrupt_probability:
                if self._corrupt_next > 0:
                    self._corrupt_next -= 1
                b ^= 1 << int(self.rng.integers(0, 8))
                self.corrupted += 1
            out.append(b)
            if r[i, 2] < self.duplicate_probability:
                out.append(b)
                self.duplicated += 1
        return bytes(out)
