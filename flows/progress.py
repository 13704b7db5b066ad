"""Build progress reported from the flow to whoever runs it (the CLI's live bar), through a context variable."""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from contextvars import ContextVar
from dataclasses import dataclass, field


@dataclass
class BuildProgress:
    """Counts of one build: tiles planned/skipped/done/failed, viewpoints processed, elapsed time."""

    region: str = ""
    tiles_total: int = 0
    tiles_skipped: int = 0
    tiles_done: int = 0
    tiles_failed: int = 0
    viewpoints: int = 0
    viewpoint_failures: int = 0
    started: float = field(default_factory=time.monotonic)

    @property
    def viewpoints_per_s(self) -> float:
        """Viewpoints built per second since the build started."""
        elapsed = time.monotonic() - self.started
        return self.viewpoints / elapsed if elapsed > 0 else 0.0


_listener: ContextVar[Callable[[BuildProgress], None] | None] = ContextVar("spotter_build_progress", default=None)


@contextmanager
def progress_listener(callback: Callable[[BuildProgress], None]) -> Iterator[None]:
    """Call `callback` with the running counts each time a build in this context makes progress."""
    token = _listener.set(callback)
    try:
        yield
    finally:
        _listener.reset(token)


def report(progress: BuildProgress) -> None:
    """Tell the current listener (if any) about the counts."""
    callback = _listener.get()
    if callback is not None:
        callback(progress)
