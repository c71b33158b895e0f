"""The node's settings (no ROS needed): config file, ROS parameters over it, errors naming the field."""

import pytest

from shelfscan.config import UpdateRule
from shelfscan.errors import ConfigError, ShelfscanError
from shelfscan.io.outputs import colour_image
from shelfscan.ros.settings import load_settings

CONFIG = """
approach: assisted
parameters: {voxel_size_m: 0.005, update: hits}
compartments:
  - {frame_id: rack_a_c3, size: [1.0, 0.45, 0.30]}
topics: {image: /cam/depth}
"""


def test_config_file_then_ros_parameters(tmp_path):
    path = tmp_path / "node.yaml"
    path.write_text(CONFIG)
    s = load_settings(path, {"parameters": {"min_hits": 4}, "queue_size": 7})
    assert s.parameters.voxel_size_m == 0.005 and s.parameters.update is UpdateRule.HITS
    assert s.parameters.min_hits == 4 and s.queue_size == 7
    assert s.topics.image == "/cam/depth" and s.topics.tf == "/tf"
    assert [c.frame_id for c in s.compartments] == ["rack_a_c3"]


def test_ros_parameters_alone(tmp_path):
    s = load_settings(None, {"compartments": [{"frame_id": "c", "size": [1, 1, 1]}]})
    assert s.approach == "assisted" and s.parameters.voxel_size_m == 0.004


@pytest.mark.parametrize(
    "text, match",
    [
        ("approach: magic", "approach: unknown 'magic'"),
        ("parameters: {voxel: 1}", r"parameters\.voxel: unknown field"),
        ("parameters: {voxel_size_m: -1}", r"voxel_size_m: must be in \(0, 1\], got -1"),
        ("topics: {images: /x}", r"topics\.images: unknown field"),
        ("compartments: [{frame_id: a, size: [1, 2]}]", r"compartments\[0\]\.size"),
        ("colour: red", "unknown key 'colour'"),
        ("- 1", "expected a mapping"),
    ],
)
def test_bad_settings_name_the_field(tmp_path, text, match):
    path = tmp_path / "node.yaml"
    path.write_text(text)
    with pytest.raises(ShelfscanError, match=match):
        load_settings(path, None)


def test_colour_image_is_the_front_view():
    import numpy as np

    D = np.zeros((4, 3), np.float32)
    D[3, 2] = 0.5  # i' = n_x - 1 is +x (the robot's left), j' = n_z - 1 the top: top-left, far = dark
    rgb = colour_image(D, 0.5)
    assert rgb.shape == (3, 4, 3) and rgb.dtype == np.uint8
    assert rgb[0, 0].sum() < rgb[1, 1].sum()


def test_ros2_parameters_become_the_settings_mapping():
    from shelfscan.ros.settings import from_ros2_parameters, parse_settings

    flat = {
        "approach": "fused",
        "parameters.voxel_size_m": 0.008,
        "compartments.shelf_1_c2.size": [1.4, 0.5, 0.36],
        "compartments.shelf_1_c3.size": [1.0, 0.5, 0.3],
        "topics.image": "/camera/depth",
        "live.time_jump_s": 2.0,
        "use_sim_time": True,  # ROS 2's own: left out
        "qos_overrides./tf.subscription.depth": 10,
        "config": "node.yaml",
    }
    config, nested = from_ros2_parameters(flat)
    assert config == "node.yaml" and "use_sim_time" not in nested and "qos_overrides" not in nested
    settings = parse_settings(nested, "test")
    assert settings.approach == "fused" and settings.parameters.voxel_size_m == 0.008
    assert [(c.frame_id, c.width_m) for c in settings.compartments] == [("shelf_1_c2", 1.4), ("shelf_1_c3", 1.0)]
    assert settings.topics.image == "/camera/depth" and settings.live.time_jump_s == 2.0


def test_ros2_parameters_that_clash_or_are_no_file_name_are_refused():
    from shelfscan.ros.settings import from_ros2_parameters

    with pytest.raises(ConfigError, match="also given as"):
        from_ros2_parameters({"parameters": 3, "parameters.voxel_size_m": 0.01})
    with pytest.raises(ConfigError, match="also given as"):
        from_ros2_parameters({"parameters.voxel_size_m": 0.01, "parameters": 3})
    with pytest.raises(ConfigError, match="config: expected a file name"):
        from_ros2_parameters({"config": 5})


def test_the_example_settings_load(tmp_path):
    """examples/node.yaml as a config file, examples/node_ros2.yaml as ROS 2 reads a params file
    (nested mappings become dotted names)."""
    import yaml

    from shelfscan.compartment import load_compartments
    from shelfscan.ros.settings import from_ros2_parameters, parse_settings

    from conftest import ROOT

    settings = load_settings(ROOT / "examples" / "node.yaml", None)
    assert settings.approach == "fused" and settings.compartments[0].frame_id == "rack_a_c3"

    def flatten(mapping, prefix=""):
        out = {}
        for key, value in mapping.items():
            if isinstance(value, dict):
                out.update(flatten(value, f"{prefix}{key}."))
            else:
                out[prefix + key] = value
        return out

    ros2 = yaml.safe_load((ROOT / "examples" / "node_ros2.yaml").read_text())["scene_aggregator"]["ros__parameters"]
    _, nested = from_ros2_parameters(flatten(ros2))
    from_ros2 = parse_settings(nested, "node_ros2.yaml")
    assert from_ros2.compartments == settings.compartments and from_ros2.parameters == settings.parameters
    assert load_compartments(ROOT / "examples" / "compartments.yaml")[0].frame_id == "shelf_1_c2"


def test_configuration_typos_are_refused_naming_the_key_and_the_known_ones(tmp_path):
    from shelfscan.ros.settings import from_ros2_parameters

    path = tmp_path / "node.yaml"
    path.write_text(CONFIG + "queue_sise: 5\n")
    with pytest.raises(ConfigError, match=r"unknown key 'queue_sise' \(known: approach, compartments,"):
        load_settings(path, None)
    with pytest.raises(
        ConfigError, match=r"ROS parameter queue_sise: unknown \(known: approach, compartments, config,"
    ):
        from_ros2_parameters({"queue_sise": 5, "use_sim_time": False})
    with pytest.raises(ConfigError, match=r"live\.max_latency_sec: unknown field \(known: camera_info_kept,"):
        load_settings(None, from_ros2_parameters({"live.max_latency_sec": 0.2, "compartments.c.size": [1, 1, 1]})[1])
    with pytest.raises(ConfigError, match=r"ROS parameter ~queue_sise: unknown"):
        load_settings(None, {"queue_sise": 5})


@pytest.mark.parametrize(
    "live, match",
    [
        ({"max_latency_s": -0.1}, r"max_latency_s: must be in \[0, 60\]"),
        ({"max_latency_s": "fast"}, r"max_latency_s: expected a number"),
        ({"settle_s": 1e6}, r"settle_s: must be in \[0, 60\]"),
    ],
)
def test_the_latency_bound_and_the_settle_wait_have_ranges(live, match):
    with pytest.raises(ConfigError, match=match):
        load_settings(None, {"compartments": [{"frame_id": "c", "size": [1, 1, 1]}], "live": live})
