"""The ``bufferx`` command line. Heavy imports are deferred so ``--help`` is instant.

Exit codes: 0 ok; 1 registration judged unsuccessful (only with ``--strict``);
2 bad input or usage (one line on stderr, no traceback).
"""
from __future__ import annotations

import importlib
import sys
from typing import Optional

import typer

from ..errors import BufferXError

app = typer.Typer(
    add_completion=False,
    no_args_is_help=True,
    help="Zero-shot point cloud registration (BUFFER-X). T_target_source maps source points into the target frame.",
    pretty_exceptions_enable=False,
)


# One module per command in tools/commands/, each exposing ``<name>_command``; the order is the help's.
COMMANDS = ("register", "register-many", "inspect", "localize", "demo", "synth", "train", "benchmark")


def _add_commands() -> None:
    for name in COMMANDS:
        module = importlib.import_module(f".commands.{name.replace('-', '_')}", __package__)
        app.command(name)(getattr(module, f"{name.replace('-', '_')}_command"))


_add_commands()


def main(argv: Optional[list[str]] = None) -> int:
    """Console entry point: user errors become one line on stderr and exit code 2."""
    try:
        # without standalone mode, click returns a command's typer.Exit code (--strict) instead of raising it
        returned = app(args=argv, standalone_mode=False)
    except BufferXError as exc:
        one_line = " ".join(str(exc).split())  # a message quoting a library's error may span lines
        sys.stderr.write(f"bufferx: error: {one_line}\n")
        return 2
    except KeyboardInterrupt:
        sys.stderr.write("bufferx: interrupted\n")
        return 130
    except typer.Exit as exc:  # raised by commands for --strict
        return exc.exit_code
    except SystemExit as exc:
        return int(exc.code or 0)
    except Exception as exc:
        # usage errors of the (vendored) click inside typer: duck-typed, one line, exit 2
        if type(exc).__name__ == "NoArgsIsHelpError":
            sys.stdout.write(exc.ctx.get_help() + "\n")
            return 0
        if hasattr(exc, "format_message") and hasattr(exc, "exit_code"):
            sys.stderr.write(f"bufferx: error: {exc.format_message()} (see bufferx --help)\n")
            return 2
        if type(exc).__name__ == "Abort":
            sys.stderr.write("bufferx: aborted\n")
            return 1
        raise
    return returned if isinstance(returned, int) and not isinstance(returned, bool) else 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
