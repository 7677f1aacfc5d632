"""The ``bufferx`` command line. Heavy imports are deferred so ``--help`` is instant.

Exit codes: 0 ok; 1 registration judged unsuccessful (only with ``--strict``);
2 bad input or usage (one line on stderr, no traceback).
"""
from __future__ import annotations

import importlib
import os
import sys
from typing import Any, Optional

import typer
from typer.core import TyperCommand, TyperGroup

from .. import __version__
from ..errors import BufferXError

# -h and --help everywhere: set on the app's context, which every command's context inherits, and on each command.
CONTEXT_SETTINGS = {"help_option_names": ["-h", "--help"]}


def _plain_flags(params: list[Any]) -> list[Any]:
    """Flags take no value: no "<bool>" after them in the help (Typer prints one unless a metavar is set);
    arguments read as SOURCE, not {source}."""
    for param in params:
        if getattr(param, "is_flag", False) and param.metavar is None:
            param.metavar = ""
        elif getattr(param, "param_type_name", "") == "argument" and param.metavar is None:
            param.metavar = param.name.upper()
    return params


class _Command(TyperCommand):
    def get_params(self, ctx):
        return _plain_flags(super().get_params(ctx))


class _Group(TyperGroup):
    def get_params(self, ctx):
        return _plain_flags(super().get_params(ctx))


app = typer.Typer(
    cls=_Group,
    add_completion=False,
    no_args_is_help=True,
    context_settings=CONTEXT_SETTINGS,
    rich_markup_mode="rich",
    help="Zero-shot point cloud registration (BUFFER-X). T_target_source maps source points into the target frame.",
    pretty_exceptions_enable=False,
)


def _show_version(value: bool) -> None:
    if value:
        sys.stdout.write(f"bufferx {__version__}\n")
        raise typer.Exit(0)


@app.callback()
def _app_options(
    version: bool = typer.Option(False, "--version", "-V", callback=_show_version, is_eager=True,
                                 help="print the version and exit"),
) -> None:
    """Options of ``bufferx`` itself (the app's help text is the Typer(help=...) above)."""


# One module per command in tools/commands/, each exposing ``<name>_command``; the order is the help's.
COMMANDS = ("register", "register-many", "inspect", "localize", "align", "demo", "synth", "synth-set", "train",
            "distill", "calibrate", "benchmark")


def _add_commands() -> None:
    for name in COMMANDS:
        module = importlib.import_module(f".commands.{name.replace('-', '_')}", __package__)
        app.command(name, cls=_Command, context_settings=CONTEXT_SETTINGS)(
            getattr(module, f"{name.replace('-', '_')}_command"))


_add_commands()


def main(argv: Optional[list[str]] = None) -> int:
    """Console entry point: user errors become one line on stderr and exit code 2."""
    try:
        # without standalone mode, click returns a command's typer.Exit code (--strict) instead of raising it
        returned = app(args=argv, prog_name="bufferx", standalone_mode=False)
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
            message = " ".join(exc.format_message().split()).replace("Value error, ", "")
            sys.stderr.write(f"bufferx: error: {message} (see bufferx -h)\n")
            return 2
        if type(exc).__name__ == "Abort":
            sys.stderr.write("bufferx: aborted\n")
            return 1
        raise
    return returned if isinstance(returned, int) and not isinstance(returned, bool) else 0


def console() -> None:
    """The ``bufferx`` executable (pyproject's script): ``main``, then the process ends once its output is flushed.

    Why not ``sys.exit``: the interpreter's teardown of the loaded runtimes (numba, ONNX Runtime, SciPy) took
    0.2-0.5 s after a registration had printed its answer (2-core EPYC; BENCHMARKS.md "Speed", the command
    line). Every file a command writes is closed when ``main`` returns, and no command leaves a thread or a
    temporary file for the teardown to finish; in-process callers (tests, scripts) call ``main`` and keep theirs.
    """
    code = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe (``bufferx ... | head``): nothing left to deliver
            pass
    os._exit(code)


if __name__ == "__main__":  # pragma: no cover
    console()
