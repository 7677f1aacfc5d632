"""Value types the commands share, as ``Literal``s: Typer shows them as choices in the help and refuses
any other value while parsing, before a command imports torch or reads a file.

``tests/test_cli.py`` checks that ``PresetName`` lists exactly ``bufferx.config.PRESETS``.
"""
from __future__ import annotations

from typing import Literal

PresetName = Literal["default", "lite"]  # bufferx.config.PRESETS
RefineMethod = Literal["icp", "none"]  # config.refine.method
UnitsName = Literal["m", "cm", "mm", "auto"]  # config.input.units

UNITS_HELP = ("the clouds' unit: m, cm or mm (scaled to metres inside, the pose comes back in this unit), or auto "
              "(the unit their point spacing suggests); default: as given, with a warning when they do not look "
              "like metres")
