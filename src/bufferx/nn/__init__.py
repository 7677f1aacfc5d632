"""The two networks (Mini-SpinNet descriptor, CostNet yaw head), yaw estimators and weights I/O.

The names below are loaded on first use (module ``__getattr__``), so importing one submodule
(``bufferx.nn.onnx_runtime``, ``bufferx.nn.encoders``, ...) imports torch only if that submodule
needs it.
"""
from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

# exported name -> submodule that defines it
_EXPORTS = {
    "CostNet": "costnet",
    "cost_volume": "costnet",
    "shift_index_table": "costnet",
    "MiniSpinNet": "spinnet",
    "count_parameters": "spinnet",
    "init_he": "spinnet",
    "pad_cylindrical": "spinnet",
    "Networks": "weights",
    "build_networks": "weights",
    "check_state_dict": "weights",
    "load_networks": "weights",
    "map_reference_state_dict": "weights",
    "resolve_device": "weights",
    "save_networks": "weights",
    "to_reference_state_dict": "weights",
    "correlation_scores": "yaw",
    "correlation_yaw_index": "yaw",
    "expected_yaw_index": "yaw",
    "refine_circular_peak": "yaw",
    "wrap_bins": "yaw",
    "yaw_radians": "yaw",
}

__all__ = [
    "CostNet",
    "MiniSpinNet",
    "Networks",
    "build_networks",
    "check_state_dict",
    "correlation_scores",
    "correlation_yaw_index",
    "cost_volume",
    "count_parameters",
    "expected_yaw_index",
    "init_he",
    "load_networks",
    "map_reference_state_dict",
    "pad_cylindrical",
    "refine_circular_peak",
    "resolve_device",
    "save_networks",
    "shift_index_table",
    "to_reference_state_dict",
    "wrap_bins",
    "yaw_radians",
]

if TYPE_CHECKING:
    from .costnet import CostNet, cost_volume, shift_index_table
    from .spinnet import MiniSpinNet, count_parameters, init_he, pad_cylindrical
    from .weights import (
        Networks,
        build_networks,
        check_state_dict,
        load_networks,
        map_reference_state_dict,
        resolve_device,
        save_networks,
        to_reference_state_dict,
    )
    from .yaw import correlation_scores, correlation_yaw_index, expected_yaw_index, refine_circular_peak, wrap_bins, yaw_radians


def __getattr__(name: str) -> Any:
    module = _EXPORTS.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(f"{__name__}.{module}"), name)
    globals()[name] = value  # later look-ups skip __getattr__
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(_EXPORTS))
