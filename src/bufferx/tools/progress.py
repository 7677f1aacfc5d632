"""A spinner on stderr naming the registration stage that runs (``bufferx register``, ``bufferx demo``).

Shown only on a terminal: never with ``--json`` (the caller passes ``enabled=False``), never when
stderr is piped or redirected, so logs and captured output stay clean. The stage names come from
the pipeline's progress hook (``BufferX.register(..., progress=callable)``).
"""
from __future__ import annotations

import sys
import time
from contextlib import contextmanager
from typing import Callable, Iterator, Optional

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
