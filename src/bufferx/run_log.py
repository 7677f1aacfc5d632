"""One registration's bookkeeping: seconds per stage, warnings, and the progress hook the CLI listens to.

It reads nothing of the data and changes no result; the pipeline times and announces each stage through it.
"""
from __future__ import annotations

import time
from contextlib import contextmanager
from typing import Callable, Iterator

Progress = Callable[[str], None]


class RunLog:
    """Stage timings (``seconds``: stage name -> seconds, summed over repeats), ``warnings``, the progress hook."""

    def __init__(self, progress: Progress | None) -> None:
        self.start = time.perf_counter()
        self.seconds: dict[str, float] = {}
        self.warnings: list[str] = []
        self.progress = progress

    @contextmanager
    def timed(self, stage: str) -> Iterator[None]:
        start = time.perf_counter()
        try:
            yield
        finally:
            self.seconds[stage] = self.seconds.get(stage, 0.0) + time.perf_counter() - start

    def announce(self, stage: str) -> None:
        if self.progress is not None:
            self.progress(stage)

    @contextmanager
    def stage(self, name: str) -> Iterator[None]:
        """A stage the progress hook hears about, timed under its own name."""
        self.announce(name)
        with self.timed(name):
            yield

    def elapsed(self) -> float:
        return time.perf_counter() - self.start
