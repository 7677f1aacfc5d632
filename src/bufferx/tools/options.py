"""The options the commands share, defined once: value types as ``Literal``s (Typer shows them as choices
in the help and refuses any other value while parsing, before a command imports torch or reads a file)
and whole options as ``Annotated`` types, used as ``preset: PresetOption = "default"`` (the default is
the command's).

``tests/test_cli.py`` checks that ``PresetName`` lists exactly ``bufferx.config.PRESETS``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Annotated, Literal, Optional

import typer

PresetName = Literal["default", "lite"]  # bufferx.config.PRESETS
RefineMethod = Literal["icp", "none"]  # config.refine.method
UnitsName = Literal["m", "cm", "mm", "auto"]  # config.input.units
ScaleName = Literal["fixed", "estimate"]  # config.scale

UNITS_HELP = ("the clouds' unit: auto (default: the unit their point spacing suggests, a note says which; metre "
              "clouds stay metres), or m, cm or mm to pin it (scaled to metres inside, the pose comes back in this "
              "unit; m: metres, nothing guessed); a --config file's input.units when not given")

PresetOption = Annotated[PresetName, typer.Option(
    "--preset", help="default, or lite: faster, stops after one scale when that scale is convincing")]
ConfigFileOption = Annotated[Optional[Path], typer.Option(
    "--config", help="JSON/YAML config file (overrides --preset)")]
WeightsOption = Annotated[Optional[str], typer.Option(
    "--weights", help="weights file (own format or reference layout)")]
DeviceOption = Annotated[str, typer.Option("--device", help="auto (CUDA when present), cpu, cuda or cuda:N")]
RefineOption = Annotated[Optional[RefineMethod], typer.Option(
    "--refine", help="icp: refine with Open3D GICP from the global pose (needs the open3d extra; align: every used "
                     "edge of the graph, then the graph again); none: off (default: the config's; off in both presets)",
    show_default=False)]
# Not given (None): the configuration's input.units, "auto" unless a --config file pins another, so the
# file's unit is not overridden by a default.
UnitsOption = Annotated[Optional[UnitsName], typer.Option("--units", help=UNITS_HELP, show_default=False)]
# Not given (None): the configuration's scale, "fixed" unless a --config file says "estimate".
ScaleOption = Annotated[Optional[ScaleName], typer.Option(
    "--scale", help="fixed (default): a rigid pose; estimate: also the source's scale s, for clouds in unknown or "
                    "different units (SfM, photogrammetry, CAD): T_target_source = [s R | t]", show_default=False)]
WorkersOption = Annotated[int, typer.Option(
    "--workers", "-j", min=0, help="N worker processes, each loading its model once (0: all in this process)")]
RayOption = Annotated[Optional[str], typer.Option(
    "--ray", metavar="ADDRESS", help="run on a Ray cluster instead: ADDRESS, 'auto' (a running one) or 'local' (a "
                                     "fresh local one, stopped afterwards)")]
