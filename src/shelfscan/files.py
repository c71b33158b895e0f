"""Reading the YAML files a user gives (compartments, parameters, grids, recording descriptions)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from shelfscan.errors import InputError


def load_yaml(path: Path | str) -> Any:
    path = Path(path)
    try:
        text = path.read_text()
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror or err})") from err
    try:
        # libyaml's loader when present: sweeps read thousands of recording descriptions
        return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"{path}: not valid YAML{at}") from err
