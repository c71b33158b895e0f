"""Compartments: the boxes in the tf tree whose front-side maps shelfscan builds (thesis §2.1, §3).

A compartment frame C has its origin at the compartment's centre, z up, y towards the front (the
robot), x completing a right-handed frame (towards the robot's left).

A compartment may name the articles it stores (what a warehouse management system knows): each an
upright box of width (x), depth (y) and height (z); the box detector parts a flush stack or row of
them by their size.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from shelfscan.errors import InputError
from shelfscan.files import load_yaml

COMPARTMENT_KEYS = ("frame_id", "size", "articles")
MAX_SIDE_M = 100.0  # a compartment (or article) side beyond this is a typo or a hostile request, no shelf
MAX_NAME_CHARS = 256
ARTICLE_KEYS = ("name", "size")


@dataclass(frozen=True)
class Article:
    """An article the compartment stores: an upright box, its front face width_m x height_m."""

    name: str
    width_m: float  # along x
    depth_m: float  # along y
    height_m: float  # along z

    def to_yaml_entry(self) -> dict[str, Any]:
        return {"name": self.name, "size": [self.width_m, self.depth_m, self.height_m]}


@dataclass(frozen=True)
class Compartment:
    """A compartment frame: origin at the centre, z up, y towards the front (the robot)."""

    frame_id: str
    width_m: float  # along x
    depth_m: float  # along y
    height_m: float  # along z
    articles: tuple[Article, ...] = ()

    @property
    def half_extents_m(self) -> tuple[float, float, float]:
        return (self.width_m / 2, self.depth_m / 2, self.height_m / 2)

    def to_yaml_entry(self) -> dict[str, Any]:
        entry: dict[str, Any] = {"frame_id": self.frame_id, "size": [self.width_m, self.depth_m, self.height_m]}
        if self.articles:
            entry["articles"] = [a.to_yaml_entry() for a in self.articles]
        return entry


def _positive_float(value: Any, where: str) -> float:
    if isinstance(value, str):  # YAML 1.1 reads 1e-9 (no dot) as a string
        try:
            value = float(value)
        except ValueError:
            pass
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value) or value <= 0:
        raise InputError(f"{where}: expected a positive number of metres, got {value!r}")
    return float(value)


def _size(value: Any, where: str) -> tuple[float, float, float]:
    if not isinstance(value, (list, tuple)) or len(value) != 3:
        raise InputError(f"{where}: expected [width, depth, height] in metres, got {value!r}")
    width, depth, height = (_positive_float(v, f"{where}[{i}]") for i, v in enumerate(value))
    if max(width, depth, height) > MAX_SIDE_M:
        raise InputError(f"{where}: each side at most {MAX_SIDE_M:g} m, got {[width, depth, height]}")
    return width, depth, height


def _known_keys(entry: Mapping, known: tuple[str, ...], where: str) -> None:
    unknown = [key for key in entry if key not in known]
    if unknown:
        raise InputError(f"{where}.{unknown[0]}: unknown key (known: {', '.join(known)})")


def _name(value: Any, where: str, what: str) -> str:
    if not isinstance(value, str) or not value.strip() or len(value) > MAX_NAME_CHARS:
        raise InputError(
            f"{where}: expected a non-empty {what} of at most {MAX_NAME_CHARS} characters, got {value!r:.80}"
        )
    return value


def parse_articles(value: Any, where: str) -> tuple[Article, ...]:
    """Validate an `articles:` list: [{name: ..., size: [width, depth, height]}, ...], names unique."""
    if value is None:
        return ()
    if not isinstance(value, (list, tuple)):
        raise InputError(f"{where}: expected a list of {{name, size}} entries, got {value!r}")
    articles: list[Article] = []
    for n, entry in enumerate(value):
        at = f"{where}[{n}]"
        if not isinstance(entry, Mapping):
            raise InputError(f"{at}: expected a mapping with 'name' and 'size', got {entry!r}")
        _known_keys(entry, ARTICLE_KEYS, at)
        name = _name(entry.get("name"), f"{at}.name", "name")
        if any(a.name == name for a in articles):
            raise InputError(f"{at}.name: '{name}' is listed twice")
        articles.append(Article(name, *_size(entry.get("size"), f"{at}.size")))
    return tuple(articles)


def parse_compartments(data: Any, source: str) -> list[Compartment]:
    """Validate the `compartments:` list (fixed format, thesis §3) and name the bad field."""
    if not isinstance(data, Mapping) or "compartments" not in data:
        raise InputError(f"{source}: missing top-level key 'compartments'")
    entries = data["compartments"]
    if not isinstance(entries, list) or not entries:
        raise InputError(f"{source}: 'compartments' must be a non-empty list")
    compartments = []
    seen = set()
    for n, entry in enumerate(entries):
        where = f"{source}: compartments[{n}]"
        if not isinstance(entry, Mapping):
            raise InputError(f"{where}: expected a mapping with 'frame_id' and 'size'")
        _known_keys(entry, COMPARTMENT_KEYS, where)
        frame_id = _name(entry.get("frame_id"), f"{where}.frame_id", "frame name")
        frame_id = frame_id.lstrip("/")
        if frame_id in seen:
            raise InputError(f"{where}.frame_id: '{frame_id}' is listed twice")
        seen.add(frame_id)
        width, depth, height = _size(entry.get("size"), f"{where}.size")
        articles = parse_articles(entry.get("articles"), f"{where}.articles")
        compartments.append(Compartment(frame_id, width, depth, height, articles))
    return compartments


def load_compartments(path: Path | str) -> list[Compartment]:
    return parse_compartments(load_yaml(path), str(path))


def compartment_from_entry(entry: Any, source: str) -> Compartment:
    """One compartment from its entry (a summary's `compartment`, a service's fields), checked as in
    a compartments file."""
    return parse_compartments({"compartments": [entry]}, source)[0]
