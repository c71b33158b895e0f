"""The scene_aggregator node against a real roscore, fed by a real `rosbag play`."""

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from ros_offline import BOX_FIELDS, box_numbers, offline_boxes, offline_prefixes, offline_state

from shelfscan.config import AssistedParams

from conftest import ROOT

NAME = "realistic_left_2-boxes"
VOXEL = 0.01

if shutil.which("roscore") is None or shutil.which("rosbag") is None:
    if os.environ.get("CI"):
        raise RuntimeError("CI must have ROS 1 (ros/setup.sh installs it): roscore or rosbag not found")
    pytest.skip("ROS 1 is not installed (make ros installs it as root)", allow_module_level=True)

rospy = pytest.importorskip("rospy")
srv = pytest.importorskip("shelfscan_msgs.srv")


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _stop(proc):
    if proc.poll() is None:
        os.killpg(proc.pid, signal.SIGINT)
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
            proc.wait()


@pytest.fixture(scope="module")
def ros_env(tmp_path_factory):
    port = _free_port()
    home = tmp_path_factory.mktemp("ros_home")
    env = {
        **os.environ,
        "ROS_MASTER_URI": f"http://127.0.0.1:{port}",
        "ROS_HOSTNAME": "127.0.0.1",
        "ROS_HOME": str(home),
        "ROS_PACKAGE_PATH": str(ROOT / "ros"),
        "PYTHONPATH": str(ROOT / "build" / "ros" / "python"),
    }
    master = subprocess.Popen(
        ["roscore", "-p", str(port)],
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.STDOUT,
    )
    saved = {k: os.environ.get(k) for k in ("ROS_MASTER_URI", "ROS_HOSTNAME")}
    os.environ.update(ROS_MASTER_URI=env["ROS_MASTER_URI"], ROS_HOSTNAME="127.0.0.1")
    import rosgraph

    deadline = time.monotonic() + 30
    while not rosgraph.is_master_online():
        assert time.monotonic() < deadline and master.poll() is None, "roscore did not come up"
        time.sleep(0.2)
    yield env
    _stop(master)
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture()
def node(ros_env, tmp_path, smoke_dir):
    yield from _node(ros_env, tmp_path)


def _node(ros_env, tmp_path, approach="assisted", voxel=VOXEL, every_image=True):
    """The node; every_image: without the latency bound, so that its maps are the offline
    prefixes image for image on a loaded machine too (the tests of the bound use the defaults)."""
    config = tmp_path / "node.yaml"
    config.write_text(
        f"approach: {approach}\nparameters: {{voxel_size_m: {voxel}}}\n"
        "compartments: [{frame_id: shelf_1_c2, size: [1.4, 0.5, 0.36]}]\n"
        + ("live: {max_latency_s: 0}\n" if every_image else "")
    )
    exe = Path(sys.executable).with_name("shelfscan")
    log = open(tmp_path / "node.log", "w")
    proc = subprocess.Popen(
        [str(exe), "node", "--config", str(config)],
        env=ros_env,
        start_new_session=True,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    try:
        rospy.wait_for_service("/req_agg_scene_data", timeout=60)
    except rospy.ROSException as err:
        _stop(proc)
        raise AssertionError((tmp_path / "node.log").read_text()) from err
    yield proc
    _stop(proc)
    log.close()


def _play(ros_env, bag, *extra, wait=True):
    proc = subprocess.Popen(
        ["rosbag", "play", "-q", *extra, str(bag)],
        env=ros_env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    if wait:
        assert proc.wait(timeout=120) == 0, proc.stderr.read()
        time.sleep(1.0)  # the last messages are in flight and images wait for the tf past their stamp
    return proc


def _call(frame_id="shelf_1_c2"):
    return rospy.ServiceProxy("/req_agg_scene_data", srv.ReqAggSceneData)(frame_id)


def _projection(reply) -> np.ndarray:
    assert reply.projection.encoding == "32FC1" and not reply.projection.is_bigendian
    return np.frombuffer(reply.projection.data, np.float32).reshape(reply.projection.height, reply.projection.width)


def _offline(smoke_dir):
    return offline_state(
        smoke_dir / f"{NAME}.bag", smoke_dir / f"{NAME}.yaml", "assisted", AssistedParams(voxel_size_m=VOXEL)
    )


def _offline_prefixes(smoke_dir, counts: set[int]) -> dict[int, np.ndarray]:
    return offline_prefixes(
        smoke_dir / f"{NAME}.bag", smoke_dir / f"{NAME}.yaml", "assisted", AssistedParams(voxel_size_m=VOXEL), counts
    )


def test_projection_after_playback_equals_offline_reconstruct(node, ros_env, smoke_dir):
    _play(ros_env, smoke_dir / f"{NAME}.bag")
    reply = _call()
    offline = _offline(smoke_dir)
    assert reply.success and reply.images_integrated == offline.frames_integrated == 49
    D, D_offline = _projection(reply), offline.model.projection()
    # at the recorded rate nothing is dropped: every cell agrees (the floor is 99 %)
    assert np.mean(D == D_offline) == 1.0
    assert reply.voxel_size_m == pytest.approx(VOXEL)
    assert (reply.compartment_size_m.x, reply.compartment_size_m.y, reply.compartment_size_m.z) == pytest.approx(
        (1.4, 0.5, 0.36)
    )
    assert reply.last_image_stamp.to_nsec() == offline.stamps_ns[-1]
    assert not _call("no_such_compartment").success
    detect = rospy.ServiceProxy("/scene_aggregator/detect_boxes", srv.DetectBoxes)
    found = detect("shelf_1_c2")
    assert found.success and found.images_integrated == 49 and not detect("no_such_compartment").success
    expected = offline_boxes(offline)
    assert len(found.boxes) == len(expected)
    for got, want in zip(found.boxes, expected, strict=True):
        p = got.pick_point
        values = {k: getattr(got, k) for k in BOX_FIELDS} | {"pick_point": [p.x, p.y, p.z]}
        assert box_numbers(values) == pytest.approx(box_numbers(want), abs=1e-6)


def test_200_calls_from_two_threads_during_playback_are_consistent(node, ros_env, smoke_dir):
    replies, errors = [], []

    def client():
        proxy = rospy.ServiceProxy("/req_agg_scene_data", srv.ReqAggSceneData)
        for _ in range(100):
            try:
                replies.append(proxy("shelf_1_c2"))
            except Exception as err:  # noqa: BLE001 - a failed call is what this test counts
                errors.append(err)
            time.sleep(0.02)

    player = _play(ros_env, smoke_dir / f"{NAME}.bag", wait=False)
    threads = [threading.Thread(target=client) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert player.wait(timeout=120) == 0
    assert not errors and len(replies) == 200 and all(r.success for r in replies)
    counts = {r.images_integrated for r in replies}
    assert len(counts) > 5, f"calls did not overlap the playback: {sorted(counts)}"
    prefixes = _offline_prefixes(smoke_dir, counts)
    for reply in replies:
        np.testing.assert_array_equal(_projection(reply), prefixes[reply.images_integrated])


def test_bag_played_twice_resets_and_reports(node, ros_env, smoke_dir):
    _play(ros_env, smoke_dir / f"{NAME}.bag")
    _play(ros_env, smoke_dir / f"{NAME}.bag")
    reply = _call()
    assert reply.resets == 1 and reply.images_integrated == 49
    np.testing.assert_array_equal(_projection(reply), _offline(smoke_dir).model.projection())


def test_reset_and_manage_compartments(node, ros_env, smoke_dir):
    _play(ros_env, smoke_dir / f"{NAME}.bag", "--rate", "4")
    manage = rospy.ServiceProxy("/scene_aggregator/manage_compartments", srv.ManageCompartments)
    added = manage(srv.ManageCompartmentsRequest.ADD, "shelf_1", [2.0, 0.6, 2.0], [])
    assert added.success and set(added.active_compartments) == {"shelf_1_c2", "shelf_1"}
    assert not manage(srv.ManageCompartmentsRequest.ADD, "shelf_1", [1.0, 1.0], []).success
    # articles: taken with the size, a bad one refused naming its field
    from shelfscan_msgs.msg import Article

    shoebox = Article(name="shoebox", width_m=0.18, depth_m=0.3, height_m=0.11)
    assert manage(srv.ManageCompartmentsRequest.ADD, "shelf_3", [1.4, 0.5, 0.36], [shoebox]).success
    bad = Article(name="shoebox", width_m=0.18, depth_m=float("nan"), height_m=0.11)
    refused = manage(srv.ManageCompartmentsRequest.ADD, "shelf_4", [1.4, 0.5, 0.36], [bad])
    assert not refused.success and "articles[0].size[1]" in refused.message, refused.message
    assert manage(srv.ManageCompartmentsRequest.REMOVE, "shelf_3", [], []).success
    # untrusted requests: refused with a message, the node goes on
    ADD = srv.ManageCompartmentsRequest.ADD
    for frame, size in [
        ("shelf_5", [float("nan"), 0.5, 0.36]),
        ("shelf_5", [-1.0, 0.5, 0.36]),
        ("shelf_5", [0.0, 0.5, 0.36]),
        ("shelf_5", [1e9, 1e9, 1e9]),
        ("shelf_5", [90.0, 90.0, 90.0]),  # within the side limit, beyond the volume budget
        ("", [1.4, 0.5, 0.36]),
        ("x" * 10_000, [1.4, 0.5, 0.36]),
    ]:
        refused = manage(ADD, frame, size, [])
        assert not refused.success and refused.message, (frame[:20], size)
    assert manage(ADD, "shelf_6", [1.4, 0.5, 0.36], []).success
    assert manage(srv.ManageCompartmentsRequest.REMOVE, "shelf_6", [], []).success
    assert _call("shelf_1").images_integrated == 0
    reset = rospy.ServiceProxy("/scene_aggregator/reset_compartment", srv.ResetCompartment)
    assert _call().images_integrated > 0
    assert reset("shelf_1_c2").success
    assert _call().images_integrated == 0
    assert manage(srv.ManageCompartmentsRequest.REMOVE, "shelf_1", [], []).active_compartments == ["shelf_1_c2"]


def test_rosservice_call_from_the_command_line(node, ros_env, smoke_dir):
    _play(ros_env, smoke_dir / f"{NAME}.bag", "--rate", "4")
    proc = subprocess.run(
        ["rosservice", "call", "/req_agg_scene_data", "compartment_frame_id: shelf_1_c2"],
        env=ros_env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    assert "success: True" in proc.stdout and 'encoding: "32FC1"' in proc.stdout
    assert "images_integrated: " in proc.stdout


def test_a_nan_tf_and_a_malformed_image_are_counted_and_the_node_goes_on(node, ros_env, smoke_dir, tmp_path):
    import bagedit

    def edit(topic, n, msg):
        if topic == "/tf" and n in (12, 13):
            return bagedit.with_transform(msg, 0, translation=(float("nan"), 0.0, 0.0))
        if topic == "/image_rect" and n == 7:
            return bagedit.replace(msg, data=msg.data[:100])  # shorter than step x height
        return msg

    bad = bagedit.rewrite(smoke_dir / f"{NAME}.bag", tmp_path / "bad.bag", edit)
    _play(ros_env, bad)
    echo = subprocess.run(
        ["rostopic", "echo", "-n", "1", "/diagnostics"], env=ros_env, capture_output=True, text=True, timeout=60
    )
    assert "problem_bad_tf" in echo.stdout and "problem_broken_image" in echo.stdout, echo.stdout[-2000:]
    assert node.poll() is None  # still running
    reply = _call()
    assert 40 <= reply.images_integrated <= 48  # the broken image, and any the refused tf left uncovered


@pytest.mark.parametrize("sig, status", [(signal.SIGINT, 130), (signal.SIGTERM, 143)])
def test_the_node_waiting_for_its_master_stops_on_a_signal_with_one_line(tmp_path, sig, status):
    """No master at ROS_MASTER_URI: the node says it waits; a signal ends it with one line, the
    exit status 128 + the signal, no traceback."""
    config = tmp_path / "node.yaml"
    config.write_text("approach: assisted\ncompartments: [{frame_id: c, size: [1.4, 0.5, 0.36]}]\n")
    env = {
        **os.environ,
        "ROS_MASTER_URI": f"http://127.0.0.1:{_free_port()}",  # nothing listens there
        "ROS_HOSTNAME": "127.0.0.1",
        "ROS_HOME": str(tmp_path),
        "PYTHONPATH": str(ROOT / "build" / "ros" / "python"),
    }
    proc = subprocess.Popen(
        [str(Path(sys.executable).with_name("shelfscan")), "node", "--config", str(config)],
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 60
        said = ""
        while "waiting for the ROS master" not in said and time.monotonic() < deadline:
            said += proc.stderr.readline()
        assert "waiting for the ROS master" in said, said
        proc.send_signal(sig)
        out, err = proc.communicate(timeout=30)
    finally:
        proc.kill()
    assert proc.returncode == status, err
    assert "Traceback" not in err and err.strip().splitlines() == [
        f"scene_aggregator: stopped by {signal.Signals(sig).name} while waiting for the ROS master at "
        f"{env['ROS_MASTER_URI']}"
    ], err


WATCHER = """
import json, sys, time
import rospy
from sensor_msgs.msg import Image
from shelfscan_msgs.srv import ReqAggSceneData
rospy.init_node("watcher", anonymous=True, disable_signals=True)
seen = []
rospy.Subscriber("/image_rect", Image, lambda msg: seen.append(msg.header.stamp.to_nsec()), queue_size=100)
rospy.wait_for_service("/req_agg_scene_data", timeout=30)
call = rospy.ServiceProxy("/req_agg_scene_data", ReqAggSceneData, persistent=True)  # connected before the call
print("subscribed", flush=True)
deadline = time.monotonic() + 120
while len(seen) < int(sys.argv[1]) and time.monotonic() < deadline:
    time.sleep(0.002)
time.sleep(float(sys.argv[2]))
start = time.monotonic()
reply = call("shelf_1_c2")
took = time.monotonic() - start
print(json.dumps({"success": reply.success, "call_s": took, "seen": len(seen), "last_seen": seen[-1] if seen else None,
                  "last_in_map": reply.last_image_stamp.to_nsec(), "integrated": reply.images_integrated,
                  "skipped": reply.images_skipped}))
"""


def test_a_map_asked_for_50_ms_after_the_scans_last_image_holds_it(ros_env, tmp_path, smoke_dir):
    """Fused at 4 mm and the defaults: the reply's last image stamp is the scan's last image's,
    within 0.6 s of the call."""
    nodes = _node(ros_env, tmp_path, "fused", 0.004, every_image=False)
    next(nodes)
    try:
        watcher = subprocess.Popen(
            [sys.executable, "-c", WATCHER, "49", "0.05"],
            env=ros_env,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
        )
        assert watcher.stdout.readline().strip() == "subscribed", watcher.stderr.read()
        time.sleep(1.0)  # the subscription connects
        _play(ros_env, smoke_dir / f"{NAME}.bag", wait=False)
        out, err = watcher.communicate(timeout=120)
    finally:
        next(nodes, None)
    assert watcher.returncode == 0, err[-3000:]
    reply = json.loads(out.strip().splitlines()[-1])
    assert reply["seen"] == 49 and reply["success"], reply
    assert reply["last_in_map"] == reply["last_seen"], reply
    assert reply["call_s"] <= 0.6, reply
    assert reply["integrated"] + reply["skipped"] == 49, reply
