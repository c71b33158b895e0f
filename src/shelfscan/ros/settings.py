"""The node's settings: a YAML config file, overridden by the node's private ROS parameters.

approach: assisted
parameters: {voxel_size_m: 0.004, update: hits, min_hits: 3}   # the approach's parameter record
compartments: [{frame_id: shelf_1_c2, size: [1.4, 0.5, 0.36]}]  # the --compartments format
topics: {image: /image_rect, camera_info: /camera_info, tf: /tf, tf_static: /tf_static}
live: {wait_for_tf_s: 0.5, time_jump_s: 1.0}
detect: {pick_tolerance_m: 0.01}                             # the box detector (config.DetectParams)
queue_size: 1000          # images waiting for integration; beyond it the oldest are dropped
publish_rate_hz: 1.0      # colour-mapped projection images and diagnostics
sensor_reliability: auto  # ROS 2 only: auto (the publishers'), reliable or best_effort

ROS 2 parameters cannot hold a list of mappings, so there the compartments are keyed by frame and
their articles by name: `compartments: {shelf_1_c2: {size: [1.4, 0.5, 0.36], articles: {shoebox_m:
{size: [0.18, 0.3, 0.12]}}}}` (see `from_ros2_parameters`); a `config` parameter names a file in the
format above.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from shelfscan.compartment import Compartment, parse_compartments
from shelfscan.config import DetectParams, Topics, make_params
from shelfscan.errors import ConfigError
from shelfscan.files import load_yaml
from shelfscan.live import LiveParams
from shelfscan.recon.approaches import approach as find_approach

KEYS = {
    "approach",
    "parameters",
    "compartments",
    "topics",
    "live",
    "detect",
    "queue_size",
    "publish_rate_hz",
    "sensor_reliability",
}
SENSOR_RELIABILITY = ("auto", "reliable", "best_effort")
# every ROS 2 node has these parameters of ROS 2's own (qos_overrides.TOPIC.*: a publisher's QoS)
ROS2_OWN_PARAMETERS = ("use_sim_time", "start_type_description_service", "qos_overrides")


@dataclass(frozen=True, kw_only=True)
class NodeSettings:
    approach: str = "assisted"
    parameters: Any = None
    compartments: tuple[Compartment, ...] = ()
    topics: Topics = field(default_factory=Topics)
    live: LiveParams = field(default_factory=LiveParams)
    detect: DetectParams = field(default_factory=DetectParams)  # the ~detect_boxes service's detector
    queue_size: int = 1000
    publish_rate_hz: float = 1.0
    sensor_reliability: str = "auto"  # ROS 2: depth and camera_info subscriptions (SENSOR_RELIABILITY)


def merge(base: Mapping, override: Mapping) -> dict:
    out = dict(base)
    for key, value in override.items():
        out[key] = merge(out[key], value) if isinstance(value, Mapping) and isinstance(out.get(key), Mapping) else value
    return out


def parse_settings(data: Mapping, source: str) -> NodeSettings:
    unknown = sorted(set(data) - KEYS)
    if unknown:
        raise ConfigError(f"{source}: unknown key '{unknown[0]}' (known: {', '.join(sorted(KEYS))})")
    approach = data.get("approach", NodeSettings.approach)
    params_type = find_approach(approach).params_type
    compartments = ()
    if data.get("compartments"):
        compartments = tuple(parse_compartments({"compartments": data["compartments"]}, source))
    settings = NodeSettings(
        approach=approach,
        parameters=make_params(params_type, data.get("parameters"), f"{source}: parameters"),
        compartments=compartments,
        topics=make_params(Topics, data.get("topics"), f"{source}: topics"),
        live=make_params(LiveParams, data.get("live"), f"{source}: live"),
        detect=make_params(DetectParams, data.get("detect"), f"{source}: detect"),
        queue_size=int(data.get("queue_size", NodeSettings.queue_size)),
        publish_rate_hz=float(data.get("publish_rate_hz", NodeSettings.publish_rate_hz)),
        sensor_reliability=str(data.get("sensor_reliability", NodeSettings.sensor_reliability)),
    )
    if settings.sensor_reliability not in SENSOR_RELIABILITY:
        raise ConfigError(
            f"{source}: sensor_reliability must be one of {', '.join(SENSOR_RELIABILITY)}, "
            f"got {settings.sensor_reliability!r}"
        )
    if settings.queue_size < 1:
        raise ConfigError(f"{source}: queue_size must be >= 1")
    return settings


def from_ros2_parameters(flat: Mapping[str, Any]) -> tuple[str | None, dict]:
    """ROS 2's dotted parameter names (`parameters.voxel_size_m`, `compartments.FRAME.size`) as the
    settings mapping; returns (the `config` parameter, the mapping). ROS 2's own (use_sim_time,
    qos_overrides...) are left out; any other name is a typo, refused naming the known ones."""
    nested: dict = {}
    for name, value in flat.items():
        head, *rest = name.split(".")
        if head in ROS2_OWN_PARAMETERS or head == "config":
            continue
        if head not in KEYS:
            known = ", ".join(sorted(KEYS | {"config"}))
            raise ConfigError(
                f"ROS parameter {name}: unknown (known: {known}; and ROS 2's own {', '.join(ROS2_OWN_PARAMETERS)})"
            )
        if not rest:
            if isinstance(nested.get(head), dict):
                raise ConfigError(f"ROS parameter {name}: also given as {head}.*")
            nested[head] = value
            continue
        node = nested.setdefault(head, {})
        if not isinstance(node, dict):
            raise ConfigError(f"ROS parameter {name}: '{head}' is also given as a value")
        for part in rest[:-1]:
            node = node.setdefault(part, {})
        node[rest[-1]] = value
    compartments = nested.get("compartments")
    if isinstance(compartments, Mapping):
        nested["compartments"] = [
            {**entry, "articles": _keyed(entry["articles"], "name")}
            if isinstance(entry.get("articles"), Mapping)
            else entry
            for entry in _keyed(compartments, "frame_id")
        ]
    config = flat.get("config")
    if config is not None and not isinstance(config, str):
        raise ConfigError(f"ROS parameter config: expected a file name, got {config!r}")
    return config or None, nested


def _keyed(entries: Mapping, key: str) -> list[dict]:
    """ROS 2 parameters hold no list of mappings: compartments keyed by frame, their articles by name
    (`compartments.FRAME.articles.NAME.size`), as the file's list [{key: ..., size: ...}, ...] (a bare
    value is the size)."""
    return [
        {key: name, **(value if isinstance(value, Mapping) else {"size": value})} for name, value in entries.items()
    ]


def load_settings(config_path, ros_params: Mapping | None) -> NodeSettings:
    data: dict = {}
    source = "node settings"
    if config_path is not None:
        loaded = load_yaml(config_path)
        if loaded is not None and not isinstance(loaded, Mapping):
            raise ConfigError(f"{config_path}: expected a mapping at the top level")
        data = dict(loaded or {})
        source = str(config_path)
    if ros_params:
        unknown = sorted(set(ros_params) - KEYS)
        if unknown:
            raise ConfigError(f"ROS parameter ~{unknown[0]}: unknown (known: {', '.join(sorted(KEYS))})")
        data = merge(data, dict(ros_params))
        source += " + ROS parameters"
    return parse_settings(data, source)
