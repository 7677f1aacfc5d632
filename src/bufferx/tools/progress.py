"""The progress displays of the commands, on stderr: the one place that draws them.

``stage_spinner``: a spinner naming the registration stage that runs (``bufferx register``,
``bufferx demo``). Shown only on a terminal: never with ``--json`` (the caller passes
``enabled=False``), never when stderr is piped or redirected, so logs and captured output stay
clean. The stage names come from the pipeline's progress hook (``BufferX.register(..., progress=callable)``).

``ProgressBar``: a bar counting finished items ("label  bar  done/total  elapsed  remaining  last item")
for the commands that run many registrations (``bufferx register-many``, ``bufferx align``, whose
total grows as it finds candidate pairs). Off with ``--no-progress``; on a pipe rich prints its
final state once.
"""
from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Any, Callable, Iterator, Optional

Progress = Callable[[str], None]


def stderr_is_terminal() -> bool:
    """Whether stderr is an interactive terminal (the tests replace this check)."""
    isatty = getattr(sys.stderr, "isatty", None)
    return bool(isatty and isatty())


@contextmanager
def stage_spinner(enabled: bool = True, *, label: str = "bufferx") -> Iterator[Optional[Progress]]:
    """Yield the progress callable to hand to ``register`` (``None`` when nothing is shown).

    On a terminal: a rich status line "label: <stage>  (<seconds> s)" that disappears when the
    block ends, so the result prints on a clean screen.
    """
    if not enabled or not stderr_is_terminal():
        yield None
        return
    from rich.console import Console
    from rich.live import Live
    from rich.spinner import Spinner

    console = Console(stderr=True, force_terminal=True)  # the check above decided it is a terminal
    line = _StageLine(label)
    with Live(Spinner("dots", text=line), console=console, refresh_per_second=8, transient=True) as live:

        def progress(stage: str) -> None:
            line.stage = stage
            live.refresh()  # show the new stage now, not at the next tick

        yield progress


class _StageLine:
    """"label: stage  N s", the seconds counted from the start at every refresh."""

    def __init__(self, label: str) -> None:
        self.label, self.stage, self.start = label, "starting", time.perf_counter()

    def __rich__(self):
        from rich.text import Text

        return Text(f"{self.label}: {self.stage}  {time.perf_counter() - self.start:.0f} s")


class ProgressBar:
    """Context manager: a rich bar on ``console`` (default: stderr) whose total ``add`` can grow; a no-op when off."""

    def __init__(self, label: str, enabled: bool = True, *, total: int = 0, console: Any = None) -> None:
        self.label, self.enabled, self.total, self.console = label, enabled, total, console
        self._progress = None

    def __enter__(self) -> "ProgressBar":
        if self.enabled:
            from rich.console import Console
            from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn, \
                TimeRemainingColumn

            self._progress = Progress(TextColumn(self.label), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
                                      TimeRemainingColumn(), TextColumn("{task.description}"),
                                      console=self.console or Console(stderr=True))
            self._progress.__enter__()
            self._task = self._progress.add_task("", total=self.total)
        return self

    def add(self, count: int) -> None:
        """``count`` more items to do."""
        if self._progress is not None:
            self._progress.update(self._task, total=(self._progress.tasks[0].total or 0) + count)

    def advance(self, label: str) -> None:
        """One item done; ``label`` names it."""
        if self._progress is not None:
            self._progress.update(self._task, advance=1, description=label)

    def __exit__(self, *exc: Any) -> None:
        if self._progress is not None:
            self._progress.__exit__(*exc)
