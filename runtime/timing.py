"""Stage timings: (stage, seconds) in call order, one list shared by the parts of a pipeline."""
from __future__ import annotations

import time
from contextlib import contextmanager


class StageTimer:
    """Appends ``(name, seconds)`` to :attr:`records` for every :meth:`stage` block, also
    when the block raises. Parts built for one :class:`runtime.pipeline.Renderer` share one
    timer, so its ``timings`` list holds every stage of a call in order."""

    def __init__(self, records: list[tuple[str, float]] | None = None):
        self.records: list[tuple[str, float]] = records if records is not None else []

    @contextmanager
    def stage(self, name: str):
        t0 = time.perf_counter()
        try:
            yield
        finally:
            self.records.append((name, time.perf_counter() - t0))

    def reset(self) -> None:
        self.records.clear()


__all__ = ("StageTimer",)
