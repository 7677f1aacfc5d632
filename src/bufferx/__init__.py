"""bufferx: zero-shot point cloud registration (BUFFER-X / BUFFER-X-Lite), CPU first.

    import bufferx
    result = bufferx.register(source_xyz, target_xyz)
    result.T_target_source   # (4, 4), maps source points into the target frame

Heavy modules are imported on first use so ``import bufferx`` stays light.
"""
from __future__ import annotations

from typing import Any

from .config import BufferXConfig, PRESETS, get_preset
from .errors import (
    BufferXError,
    ConfigError,
    InputFileError,
    MissingDependencyError,
    PointCloudError,
    WeightsError,
)
from .result import RegistrationResult

__version__ = "0.1.0"

__all__ = [
    "BufferX",
    "BufferXConfig",
    "BufferXError",
    "ConfigError",
    "InputFileError",
    "MissingDependencyError",
    "PRESETS",
    "PointCloudError",
    "RegistrationResult",
    "WeightsError",
    "get_preset",
    "register",
]


def __getattr__(name: str) -> Any:
    if name in ("BufferX", "register"):
        from . import pipeline

        return getattr(pipeline, name)
    raise AttributeError(f"module 'bufferx' has no attribute {name!r}")
