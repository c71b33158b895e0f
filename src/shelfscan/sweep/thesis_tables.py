"""The thesis's published results, Tables 4.1-4.9 and the figures' numbers (chapter 4), as package
data (thesis_tables.yaml, one table row a line). The sweep's thesis grid takes its axes from here,
the report its grey columns and reference lines."""

from __future__ import annotations

from importlib import resources

import yaml

_DATA = yaml.safe_load(resources.files(__package__).joinpath("thesis_tables.yaml").read_text())

AXIS_VALUES: dict[str, list] = _DATA["axis_values"]  # voxel (m), iterations (fine -> coarse), downsample
ARRANGEMENT_ROWS: dict[str, str] = _DATA["arrangement_rows"]  # the thesis's row name -> our arrangement
TABLES: dict[str, dict] = _DATA["tables"]
FIGURES: dict[str, object] = _DATA["figures"]
