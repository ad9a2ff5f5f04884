"""The force source contract: what every DAQ backend (nidaqmx, sim, replay) provides.

A source numbers its samples from 0 (`Header.first_sample`) and keeps that index
monotonic across restarts and losses; a loss is reported as a `Gap` whose
`header.first_sample` is the index of the first sample after the loss. The
publisher, not the source, assigns `Header.seq`.

Across a restart of the acquisition process (sixaxis.streamstate) the acquisition
continues the index: a source that can continue its own state (the simulator's
scenario) implements `resume` and `checkpoint`; for any other (a DAQ whose hardware
count restarts at 0) the acquisition offsets the indices it publishes itself.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from collections.abc import Mapping
from types import TracebackType
from typing import Any

from wire.messages import ForceBlock, Gap, Status

ForceEvent = ForceBlock | Gap | Status

# Block length of the sources with a `block_ms` option (sim, nidaqmx) when the URL gives
# none: 100 ms, and 50 ms above 100 kHz. A block is decoded as a whole before any of it
# is published, so its latency grows with its samples: at 200 kHz with the fused decoder
# 10,000 instead of 20,000 halve the typical latency (BENCHMARKS.md, "Latency and CPU of
# the whole daemon"). An explicit block_ms wins.
BLOCK_MS = 100.0
FAST_BLOCK_MS = 50.0
FAST_RATE_HZ = 100_000.0


def default_block_ms(rate_hz: float) -> float:
    """The block length, ms, of a source at `rate_hz` whose URL gives no block_ms."""
    return BLOCK_MS if rate_hz <= FAST_RATE_HZ else FAST_BLOCK_MS


class ForceSource(ABC):
    """A stream of 12-channel force blocks."""

    url: str  # the URL the source was opened from
    rate_hz: float  # the sample rate actually in force (read back from the device)

    @abstractmethod
    def start(self) -> None:
        """Open the device / file and start acquiring."""

    @abstractmethod
    def read(self, timeout: float) -> ForceEvent | None:
        """The next block, gap marker or status event; None if nothing came within `timeout` s.

        Raises `EOFError` when a finite source (a replay without loop) is exhausted.
        """

    @abstractmethod
    def close(self) -> None:
        """Stop and release the device; idempotent."""

    def resume(self, next_index: int, t0_utc_ns: int, t0_mono_ns: int,
               checkpoint: Mapping[str, Any]) -> bool:
        """After start(): continue an interrupted stream whose sample 0 was at (t0_utc_ns,
        t0_mono_ns) and whose indices below `next_index` may have been published.

        The next block starts at the index the clocks say (never below `next_index`);
        `checkpoint` is what `checkpoint()` returned with that index. False (the
        default): this source cannot, and the caller offsets its indices instead.
        """
        return False

    def checkpoint(self) -> dict[str, Any]:
        """JSON-able state that `resume` needs to continue from the last block read."""
        return {}

    def counters(self) -> dict[str, int]:
        """Monotonic counters for the status topic (blocks, samples, gaps, restarts...)."""
        return {}

    def __enter__(self) -> ForceSource:
        self.start()
        return self

    def __exit__(
        self, et: type[BaseException] | None, ev: BaseException | None, tb: TracebackType | None
    ) -> None:
        self.close()
