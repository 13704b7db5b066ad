"""One request rate shared by every process on a machine: a token bucket whose state lives in a locked file.

Each worker process builds its own provider, so an in-process bucket lets N workers send N times the rate.
`SharedTokenBucket` keeps (tokens, time) in a small file next to the imagery cache, read and updated under an
exclusive `fcntl` lock, so all processes that use the same catalog draw from one bucket. Hand-written because
no installed library shares a token bucket across processes through a file (Prefect's global concurrency
limits need a running server per request; pyrate-limiter is not a dependency); the clock is wall time
(`time.time`), the one clock all processes agree on.
"""

from __future__ import annotations

import fcntl
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Protocol

from spotter.errors import InputError

_RECORD = 64  # bytes of "tokens last" at the start of the file


class Limiter(Protocol):
    """Anything whose `acquire()` blocks until one request may go and returns the seconds waited."""

    def acquire(self) -> float: ...


class SharedTokenBucket:
    """On average `rate_per_s` acquisitions per second over all processes sharing `path`, bursts up to `burst`.

    A caller that finds no token reserves the next free slot (the bucket goes negative) and sleeps until it,
    so concurrent callers queue in lock order instead of polling."""

    def __init__(
        self,
        path: str | Path,
        rate_per_s: float,
        burst: float = 1.0,
        clock: Callable[[], float] = time.time,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if rate_per_s <= 0:
            raise InputError(f"imagery.rate_per_s must be positive, got {rate_per_s}")
        if burst < 1:
            raise InputError(f"a rate limit's burst must be at least 1, got {burst}")
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.rate, self.burst = float(rate_per_s), float(burst)
        self._clock, self._sleep = clock, sleep

    def __repr__(self) -> str:
        return f"SharedTokenBucket({str(self.path)!r}, rate_per_s={self.rate:g}, burst={self.burst:g})"

    def acquire(self) -> float:
        """Take one token (waiting for it if needed); returns the seconds waited."""
        fd = os.open(self.path, os.O_RDWR | os.O_CREAT, 0o600)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX)
            now = self._clock()
            tokens, last = self._read(fd, now)
            tokens = min(self.burst, tokens + max(0.0, now - last) * self.rate) - 1.0
            os.pwrite(fd, f"{tokens!r} {now!r}".ljust(_RECORD).encode(), 0)
        finally:
            os.close(fd)  # closing releases the lock
        wait = max(0.0, -tokens / self.rate)
        if wait > 0:
            self._sleep(wait)
        return wait

    def _read(self, fd: int, now: float) -> tuple[float, float]:
        """The stored (tokens, time); a new or unreadable file is a full bucket now."""
        raw = os.pread(fd, _RECORD, 0).decode("ascii", "replace").split()
        try:
            return float(raw[0]), float(raw[1])
        except (IndexError, ValueError):
            return self.burst, now
