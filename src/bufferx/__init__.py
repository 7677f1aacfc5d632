"""bufferx: zero-shot point cloud registration (BUFFER-X / BUFFER-X-Lite), CPU first.

    import bufferx
    result = bufferx.register(source_xyz, target_xyz)
    result.T_target_source   # (4, 4), maps source points into the target frame

Heavy modules are imported on first use so ``import bufferx`` stays light.
"""
from __future__ import annotations

import os
from typing import Any

# OpenMP threads that spin-wait at barriers make every parallel region crawl when another
# process shares the cores (measured: Mini-SpinNet 9x slower at 2 threads under load;
# BENCHMARKS.md). Passive waiting costs nothing measurable when the machine is idle. Read by
# the OpenMP runtime when torch / numba load it, so it only takes effect when bufferx is
# imported first; set OMP_WAIT_POLICY yourself to override.
os.environ.setdefault("OMP_WAIT_POLICY", "PASSIVE")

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
    "align",
    "get_preset",
    "localize",
    "register",
    "register_many",
]


def __getattr__(name: str) -> Any:
    if name == "BufferX":
        from .pipeline import BufferX

        return BufferX
    if name == "register":
        from .api import register

        return register
    if name == "register_many":  # layers on top of the pipeline, imported on first use
        from .tools.batch import register_many

        return register_many
    if name == "align":
        from .tools.align import align

        return align
    if name == "localize":
        from .tools.localize import localize

        return localize
    raise AttributeError(f"module 'bufferx' has no attribute {name!r}")
