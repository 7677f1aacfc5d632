"""One exception family for everything a user can get wrong.

Every message says what was wrong with the input and, where it helps, what to do.
The CLI turns any ``BufferXError`` into one line on stderr and exit code 2.
"""
from __future__ import annotations


class BufferXError(Exception):
    """Base class of every error bufferx raises for bad input or configuration."""


class InputFileError(BufferXError):
    """A point-cloud file is missing, unreadable, of unknown type, truncated or corrupt."""


class PointCloudError(BufferXError):
    """An in-memory cloud is unusable: wrong shape, non-numeric, too few finite points, degenerate."""


class ConfigError(BufferXError):
    """A configuration value or preset name is invalid."""


class WeightsError(BufferXError):
    """A weights file is missing, unreadable or does not fit the networks."""


class MissingDependencyError(BufferXError):
    """An optional dependency is needed for what was asked; the message says which extra to install."""


def require(module: str, extra: str, purpose: str):
    """Import an optional module or raise ``MissingDependencyError`` with the pip hint.

    >>> np = require("numpy", "core", "arrays")
    """
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on the environment
        raise MissingDependencyError(
            f"{purpose} needs the Python package '{module}' ({exc}); "
            f"install it with: pip install 'bufferx[{extra}]'"
        ) from exc
