"""The ROS 2 scene_aggregator in a real ROS 2 graph: rclpy over Fast DDS from the ROS 2 venv (make
ros2), on loopback, one ROS_DOMAIN_ID per test run, discovery on localhost only. Player, node and
client are separate processes; the offline model they are compared with is computed here."""

import json
import os
import signal
import subprocess
import time

import numpy as np
import pytest
from ros_offline import FRAME, box_numbers, offline_boxes, offline_prefixes, offline_state

from shelfscan.config import AssistedParams, FusedParams
from shelfscan.sim.datasets import DATASETS, simulate_recording

from conftest import ROOT

NAME = "realistic_left_2-boxes"
VOXEL = 0.01
VENV = ROOT / ".venv-ros2"
PARAMS = {"assisted": AssistedParams(voxel_size_m=VOXEL), "fused": FusedParams(voxel_size_m=VOXEL)}

if not (VENV / "bin" / "shelfscan").exists():
    if os.environ.get("CI"):
        raise RuntimeError("CI must have the ROS 2 venv (make ros2 builds it): .venv-ros2/bin/shelfscan not found")
    pytest.skip("the ROS 2 venv is not built (make ros2)", allow_module_level=True)


@pytest.fixture(scope="module")
def ros2_env(tmp_path_factory):
    return {
        **{k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "RMW_", "AMENT_"))},
        "ROS_DOMAIN_ID": str(1 + os.getpid() % 100),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "ROS_LOG_DIR": str(tmp_path_factory.mktemp("ros2_log")),
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
        "PYTHONUNBUFFERED": "1",
    }


def _stop(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


def _client(env, *args, timeout=120) -> dict:
    proc = subprocess.run(
        [str(VENV / "bin" / "python"), str(ROOT / "tests" / "ros2_client.py"), *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _play(env, bag, *extra, wait=True):
    proc = subprocess.Popen(
        [str(VENV / "bin" / "shelfscan"), "play", str(bag), *extra],
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    if wait:
        assert proc.wait(timeout=120) == 0, proc.stderr.read()
        time.sleep(1.0)  # the last images wait for the tf past their stamp
    return proc


class Node:
    """The node; every_image: without the latency bound, so that its maps are the offline prefixes
    image for image on a loaded machine too (the tests of the bound use the defaults)."""

    def __init__(self, env, tmp_path, approach="assisted", extra="", voxel=VOXEL, every_image=True):
        if every_image:
            extra = "    live: {max_latency_s: 0.0}\n" + extra
        params = tmp_path / "node.yaml"
        params.write_text(
            "scene_aggregator:\n  ros__parameters:\n"
            f"    approach: {approach}\n    parameters: {{voxel_size_m: {voxel}}}\n"
            f"    compartments:\n      {FRAME}: {{size: [1.4, 0.5, 0.36]}}\n{extra}"
        )
        self.log_path = tmp_path / "node.log"
        self.log = open(self.log_path, "w")
        self.proc = subprocess.Popen(
            [str(VENV / "bin" / "shelfscan"), "node", "--ros-args", "--params-file", str(params)],
            env=env,
            start_new_session=True,
            stdout=self.log,
            stderr=subprocess.STDOUT,
        )
        if not _client(env, "wait-service", "/req_agg_scene_data", 60)["available"]:
            self.stop()
            raise AssertionError(self.log_path.read_text())

    def stop(self):
        _stop(self.proc)
        self.log.close()


@pytest.fixture()
def node(ros2_env, tmp_path):
    started = Node(ros2_env, tmp_path)
    yield started
    started.stop()


def _call(env, tmp_path, frame=FRAME):
    out = tmp_path / f"call_{time.monotonic_ns()}.npz"
    reply = _client(env, "call", frame, out)
    return reply, np.load(out)["projection"]


def _offline(smoke_dir, approach="assisted"):
    return offline_state(smoke_dir / f"{NAME}.bag", smoke_dir / f"{NAME}.yaml", approach, PARAMS[approach])


@pytest.mark.parametrize("approach", ["assisted", "fused"])
def test_projection_after_playback_equals_offline_reconstruct(ros2_env, tmp_path, smoke_dir, approach):
    node = Node(ros2_env, tmp_path, approach)
    try:
        _play(ros2_env, smoke_dir / f"{NAME}.bag", "--wait-subscribers", "1")
        reply, D = _call(ros2_env, tmp_path)
        missing, _ = _call(ros2_env, tmp_path, "no_such_compartment")
        boxes = _client(ros2_env, "detect", FRAME)
        no_boxes = _client(ros2_env, "detect", "no_such_compartment")
    finally:
        node.stop()
    offline = _offline(smoke_dir, approach)
    assert boxes["success"] and boxes["images_integrated"] == 49 and not no_boxes["success"]
    expected = offline_boxes(offline)
    assert len(boxes["boxes"]) == len(expected) >= 1
    for got, want in zip(boxes["boxes"], expected, strict=True):
        assert box_numbers(got) == pytest.approx(box_numbers(want), abs=1e-6)
    assert reply["success"] and reply["images_integrated"] == offline.frames_integrated == 49, reply
    np.testing.assert_array_equal(D, offline.model.projection())  # 100 % of cells
    assert reply["voxel_size_m"] == pytest.approx(VOXEL)
    assert reply["size"] == pytest.approx([1.4, 0.5, 0.36]) and reply["frame_id"] == FRAME
    assert reply["last_image_stamp_ns"] == offline.stamps_ns[-1]
    assert not missing["success"] and "not active" in missing["message"]


def test_200_calls_from_two_threads_during_playback_are_consistent(node, ros2_env, tmp_path, smoke_dir):
    player = _play(ros2_env, smoke_dir / f"{NAME}.bag", "--wait-subscribers", "1", wait=False)
    out = tmp_path / "hammer.npz"
    summary = _client(ros2_env, "hammer", FRAME, 2, 100, out)
    assert player.wait(timeout=120) == 0
    assert summary == {"replies": 200, "errors": []}
    replies = np.load(out)
    assert replies["success"].all()
    counts = set(replies["counts"].tolist())
    assert len(counts) > 5, f"calls did not overlap the playback: {sorted(counts)}"
    prefixes = offline_prefixes(
        smoke_dir / f"{NAME}.bag", smoke_dir / f"{NAME}.yaml", "assisted", PARAMS["assisted"], counts
    )
    for count, D in zip(replies["counts"], replies["projections"], strict=True):
        np.testing.assert_array_equal(D, prefixes[int(count)])


def test_tf_static_published_before_the_node_starts_is_received(ros2_env, tmp_path, smoke_dir):
    bag = smoke_dir / f"{NAME}.bag"
    static = _play(ros2_env, bag, "--topics", "/tf_static", "--linger", "120", wait=False)
    try:
        time.sleep(2.0)  # published and held (transient-local) before the node exists
        node = Node(ros2_env, tmp_path)
        try:
            _play(ros2_env, bag, "--topics", "/tf", "/camera_info", "/image_rect", "--wait-subscribers", "1")
            reply, D = _call(ros2_env, tmp_path)
        finally:
            node.stop()
    finally:
        _stop(static)
    assert reply["images_integrated"] == 49, node.log_path.read_text()[-2000:]
    np.testing.assert_array_equal(D, _offline(smoke_dir).model.projection())


def test_a_best_effort_camera_is_received(node, ros2_env, tmp_path, smoke_dir):
    """A best-effort publisher of images and camera_info (a camera driver's sensor-data QoS)."""
    _play(ros2_env, smoke_dir / f"{NAME}.bag", "--best-effort", "--wait-subscribers", "1")
    reply, D = _call(ros2_env, tmp_path)
    assert reply["images_integrated"] == 49, node.log_path.read_text()[-2000:]
    np.testing.assert_array_equal(D, _offline(smoke_dir).model.projection())
    assert "/image_rect subscribed best-effort" in node.log_path.read_text()


def test_bag_played_twice_resets_and_reports(node, ros2_env, tmp_path, smoke_dir):
    _play(ros2_env, smoke_dir / f"{NAME}.bag", "--wait-subscribers", "1")
    _play(ros2_env, smoke_dir / f"{NAME}.bag", "--wait-subscribers", "1")  # a new player: discovery first
    reply, D = _call(ros2_env, tmp_path)
    assert reply["resets"] == 1 and reply["images_integrated"] == 49, reply
    np.testing.assert_array_equal(D, _offline(smoke_dir).model.projection())


def test_reset_and_manage_compartments(node, ros2_env, tmp_path, smoke_dir):
    _play(ros2_env, smoke_dir / f"{NAME}.bag", "--rate", "4", "--wait-subscribers", "1")
    added = _client(ros2_env, "manage", "add", "shelf_1", 2.0, 0.6, 2.0)
    assert added["success"] and set(added["active"]) == {FRAME, "shelf_1"}
    refused = _client(ros2_env, "manage", "add", "shelf_1", 1.0, 1.0)
    assert not refused["success"] and "size" in refused["message"]
    # articles: taken with the size, a bad one refused naming its field
    stored = _client(ros2_env, "manage", "add", "shelf_3", 1.4, 0.5, 0.36, "shoebox:0.18,0.3,0.11")
    assert stored["success"] and "shelf_3" in stored["active"], stored
    bad = _client(ros2_env, "manage", "add", "shelf_4", 1.4, 0.5, 0.36, "shoebox:0.18,-0.3,0.11")
    assert not bad["success"] and "articles[0].size[1]" in bad["message"], bad
    assert _client(ros2_env, "manage", "remove", "shelf_3")["success"]
    # untrusted requests: refused with a message, the node goes on
    for frame, size in [
        ("shelf_5", ("nan", 0.5, 0.36)),
        ("shelf_5", (-1.0, 0.5, 0.36)),
        ("shelf_5", (0.0, 0.5, 0.36)),
        ("shelf_5", (1e9, 1e9, 1e9)),
        ("shelf_5", (90.0, 90.0, 90.0)),  # within the side limit, beyond the volume budget
        ("", (1.4, 0.5, 0.36)),
        ("x" * 10_000, (1.4, 0.5, 0.36)),
    ]:
        refused = _client(ros2_env, "manage", "add", frame, *size)
        assert not refused["success"] and refused["message"], (frame[:20], size, refused)
    assert set(_client(ros2_env, "manage", "add", "shelf_6", 1.4, 0.5, 0.36)["active"]) == {FRAME, "shelf_1", "shelf_6"}
    assert _client(ros2_env, "manage", "remove", "shelf_6")["success"]
    assert _call(ros2_env, tmp_path, "shelf_1")[0]["images_integrated"] == 0
    assert _call(ros2_env, tmp_path)[0]["images_integrated"] > 0
    assert _client(ros2_env, "reset", FRAME)["success"]
    assert _call(ros2_env, tmp_path)[0]["images_integrated"] == 0
    assert _client(ros2_env, "manage", "remove", "shelf_1")["active"] == [FRAME]


def test_a_nan_tf_and_a_malformed_image_are_counted_and_the_node_goes_on(node, ros2_env, tmp_path, smoke_dir):
    import bagedit

    def edit(topic, n, msg):
        if topic == "/tf" and n in (12, 13):
            return bagedit.with_transform(msg, 0, translation=(float("nan"), 0.0, 0.0))
        if topic == "/image_rect" and n == 7:
            return bagedit.replace(msg, data=msg.data[:100])  # shorter than step x height
        return msg

    bad = bagedit.rewrite(smoke_dir / f"{NAME}.bag", tmp_path / "bad.bag", edit)
    _play(ros2_env, bad, "--wait-subscribers", "1")
    found = _client(ros2_env, "diagnostics", 30, "problem_bad_tf", "problem_broken_image")
    assert found, "no /diagnostics with both problems counted"
    assert node.proc.poll() is None  # still running
    reply, _ = _call(ros2_env, tmp_path)
    assert 40 <= reply["images_integrated"] <= 48  # the broken image, and any the refused tf left uncovered


def test_sim_time_latched_outputs_and_a_ros2_bag(ros2_env, tmp_path, smoke_dir):
    """use_sim_time follows the player's /clock; the projection image and the surface cloud reach a
    subscriber that joins after playback; a ROS 2 (mcap) bag of the same recording plays alike."""
    spec = DATASETS["smoke"]
    simulate_recording(tmp_path / "ros2", spec, "realistic", "left", "2-boxes", fmt="ros2")
    node = Node(ros2_env, tmp_path, "fused", extra="    use_sim_time: true\n    publish_rate_hz: 5.0\n")
    try:
        _play(ros2_env, tmp_path / "ros2" / NAME, "--wait-subscribers", "1")
        diagnostics = _client(ros2_env, "diagnostics", 30, "images_integrated", "latency_ms_median")
        reply, D = _call(ros2_env, tmp_path)
        picture = _client(ros2_env, "latched", f"/scene_aggregator/projection/{FRAME}", "image", 30)
        cloud = _client(ros2_env, "latched", f"/scene_aggregator/cloud/{FRAME}", "cloud", 30)
    finally:
        node.stop()
    offline = _offline(smoke_dir, "fused")
    assert reply["images_integrated"] == 49
    np.testing.assert_array_equal(D, offline.model.projection())
    # the node's clock is the bag's: its diagnostics carry a recorded stamp, not today's
    assert offline.stamps_ns[0] - 5e9 <= diagnostics["stamp_ns"] <= offline.stamps_ns[-1] + 5e9
    assert picture["frame_id"] == FRAME and (picture["height"], picture["width"]) == D.shape[::-1]  # front view
    assert cloud["frame_id"] == FRAME and cloud["width"] > 100
    assert cloud["fields"] == ["x", "y", "z", "normal_x", "normal_y", "normal_z"]
    assert cloud["finite"] and cloud["normals_unit"]


def test_play_refuses_bad_input_in_one_line(ros2_env, tmp_path, smoke_dir):
    exe = str(VENV / "bin" / "shelfscan")
    cases = [
        ([str(tmp_path / "missing.bag")], "no such bag"),
        ([str(smoke_dir / f"{NAME}.bag"), "--topics", "/nope"], "no topic '/nope'"),
        ([str(smoke_dir / f"{NAME}.bag"), "--rate", "0"], "rate: must be in"),
    ]
    for args, message in cases:
        proc = subprocess.run([exe, "play", *args], env=ros2_env, capture_output=True, text=True, timeout=60)
        assert proc.returncode == 2 and message in proc.stderr, proc.stderr
        assert "Traceback" not in proc.stderr and len(proc.stderr.strip().splitlines()) == 1, proc.stderr


def test_a_map_asked_for_50_ms_after_the_scans_last_image_holds_it(ros2_env, tmp_path, smoke_dir):
    """Fused at 4 mm and the defaults: the reply waits for the images received before it, so its
    last image stamp is the scan's last image's, and it comes within 0.6 s."""
    node = Node(ros2_env, tmp_path, "fused", voxel=0.004, every_image=False)
    try:
        watcher = subprocess.Popen(
            [str(VENV / "bin" / "python"), str(ROOT / "tests" / "ros2_client.py"), "call-after-last", FRAME]
            + ["/image_rect", "49", "0.05"],
            env=ros2_env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert watcher.stdout.readline().strip() == "subscribed"
        _play(ros2_env, smoke_dir / f"{NAME}.bag", "--wait-subscribers", "2")
        out, err = watcher.communicate(timeout=120)
    finally:
        node.stop()
    assert watcher.returncode == 0, err[-3000:]
    reply = json.loads(out.strip().splitlines()[-1])
    assert reply["images_seen"] == 49 and reply["success"], reply
    assert reply["last_image_stamp_ns"] == reply["last_seen_stamp_ns"], reply
    assert reply["call_s"] <= 0.6, reply
    assert reply["images_integrated"] + reply["images_skipped"] == 49, reply


def test_a_parameter_typo_stops_the_node_at_start_with_one_line(ros2_env, tmp_path):
    params = tmp_path / "node.yaml"
    params.write_text(
        "scene_aggregator:\n  ros__parameters:\n    approach: assisted\n    queue_sise: 5\n"
        f"    compartments:\n      {FRAME}: {{size: [1.4, 0.5, 0.36]}}\n"
    )
    done = subprocess.run(
        [str(VENV / "bin" / "shelfscan"), "node", "--ros-args", "--params-file", str(params)],
        env=ros2_env,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 2, done.stderr
    errors = [line for line in done.stderr.splitlines() if "queue_sise" in line]
    assert len(errors) == 1 and "unknown (known: approach," in errors[0] and "Traceback" not in done.stderr
