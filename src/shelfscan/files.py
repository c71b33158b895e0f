"""Reading the YAML files a user gives (compartments, parameters, grids, recording descriptions)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import yaml

from shelfscan.errors import ConfigError, InputError


def load_yaml(path: Path | str) -> Any:
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except OSError as err:
        raise InputError(f"{path}: cannot read ({err.strerror or err})") from err
    except UnicodeDecodeError as err:
        raise InputError(f"{path}: not a UTF-8 text file (byte {err.start} is not text)") from err
    try:
        # libyaml's loader when present: sweeps read thousands of recording descriptions
        return yaml.load(text, Loader=getattr(yaml, "CSafeLoader", yaml.SafeLoader))
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        at = f" at line {mark.line + 1}" if mark is not None else ""
        raise InputError(f"{path}: not valid YAML{at}") from err


def writable_folder(path: Path | str, what: str) -> Path:
    """Make sure results can be written into folder `path` before any work, creating nothing: it
    is a writable folder, or its nearest existing ancestor is one. ConfigError naming `what` (the
    option) where it is not."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{what} {path}: exists and is not a folder")
    existing = path
    while not existing.exists():
        existing = existing.parent
    if not existing.is_dir():
        raise ConfigError(f"{what} {path}: {existing} is not a folder")
    # a probe file, removed at once: root passes os.access everywhere, but not into /proc or a
    # read-only mount
    probe = existing / f".shelfscan-write-test-{os.getpid()}"
    try:
        probe.write_bytes(b"")
        probe.unlink()
    except OSError as err:
        raise ConfigError(f"{what} {path}: cannot write there ({err.strerror or err})") from None
    return path


def writable_file(path: Path | str, what: str) -> Path:
    """The same for a file to be written: its folder must take it, and it must not be a folder."""
    path = Path(path)
    if path.is_dir():
        raise ConfigError(f"{what} {path}: is a folder, not a file")
    if path.exists() and not path.is_file():
        raise ConfigError(f"{what} {path}: exists and is not a regular file")
    writable_folder(path.parent, what)
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{what} {path}: cannot write there (permission denied)")
    return path
