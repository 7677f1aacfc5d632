"""The two networks (Mini-SpinNet descriptor, CostNet yaw head), yaw estimators and weights I/O."""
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
