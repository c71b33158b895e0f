"""One test per defect found by trying to break shelfscan (issue #17): bad values inside valid bags,
bad settings, damaged files. Each case: exit 0 or 2, one line on stderr, no traceback, no signal,
and what was computed is kept."""

import json
import multiprocessing
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import threading
import time
from collections import Counter
from pathlib import Path

import bagedit
import numpy as np
import pytest

from shelfscan.compartment import parse_compartments
from shelfscan.sweep.store import Store

from conftest import message_lines, run_cli

NAME = "realistic_left_2-boxes"
NAN, INF = float("nan"), float("inf")


def _one_line_error(proc, *fragments):
    assert proc.returncode == 2, proc.stderr + proc.stdout
    lines = message_lines(proc.stderr)
    assert len(lines) == 1 and lines[0].startswith("shelfscan: error: ") and "Traceback" not in proc.stderr, proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


def _edited(smoke_dir, tmp_path, edit, name=NAME):
    bag = bagedit.rewrite(smoke_dir / f"{name}.bag", tmp_path / "edited.bag", edit)
    return bag, smoke_dir / f"{name}.yaml"


def _reconstruct(bag, yaml_path, out, approach, *extra):
    return run_cli(
        "reconstruct",
        bag,
        "--compartments",
        yaml_path,
        "--approach",
        approach,
        "--voxel-size",
        "0.01",
        "--out",
        out,
        *extra,
    )


def _summary(out):
    return json.loads((out / "shelf_1_c2" / "summary.json").read_text())


@pytest.mark.parametrize("approach", ["kinfu", "fused", "assisted"])
def test_nan_translation_in_tf_static_is_refused_not_a_segfault(smoke_dir, tmp_path, approach):
    def edit(topic, n, msg):
        return bagedit.with_transform(msg, 0, translation=(NAN, 0.0, 0.0)) if topic == "/tf_static" and n == 0 else msg

    bag, yaml_path = _edited(smoke_dir, tmp_path, edit)
    proc = _reconstruct(bag, yaml_path, tmp_path / "out", approach)
    _one_line_error(proc, "nothing integrated", "tf_disconnected", "bad_tf")  # map -> shelf_1 is gone
    summary = _summary(tmp_path / "out")  # the outputs say so too
    assert summary["messages_rejected"]["counts"] == {"bad_tf": 1} and summary["error"]


@pytest.mark.parametrize("rotation", [(0.0, 0.0, 0.0, 0.0), (NAN, 0.0, 0.0, 1.0), (0.0, INF, 0.0, 1.0)])
def test_bad_quaternion_in_tf_is_one_refused_transform(smoke_dir, tmp_path, rotation):
    def edit(topic, n, msg):
        return bagedit.with_transform(msg, 0, rotation=rotation) if topic == "/tf" and n == 20 else msg

    bag, yaml_path = _edited(smoke_dir, tmp_path, edit)
    proc = _reconstruct(bag, yaml_path, tmp_path / "out", "assisted")
    assert proc.returncode == 0 and not proc.stderr, proc.stderr
    summary = _summary(tmp_path / "out")
    assert summary["messages_rejected"]["counts"] == {"bad_tf": 1}
    assert summary["frames"]["integrated"] >= 48  # one tf sample fewer: its neighbours interpolate


@pytest.mark.parametrize("approach", ["assisted", "fused"])
def test_nan_or_inf_translation_near_an_image_keeps_the_run(smoke_dir, tmp_path, approach):
    def edit(topic, n, msg):
        if topic == "/tf" and n in (30, 31):
            return bagedit.with_transform(msg, 0, translation=(INF, NAN, 1e300))
        return msg

    bag, yaml_path = _edited(smoke_dir, tmp_path, edit)
    proc = _reconstruct(bag, yaml_path, tmp_path / "out", approach)
    assert proc.returncode == 0, proc.stderr
    summary = _summary(tmp_path / "out")
    assert summary["messages_rejected"]["counts"]["bad_tf"] == 2
    poses = np.loadtxt(tmp_path / "out" / "shelf_1_c2" / "trajectory.tum")
    assert len(poses) == summary["frames"]["integrated"] > 40 and np.isfinite(poses).all()


def test_a_bad_camera_info_skips_only_its_images(smoke_dir, tmp_path):
    def edit(topic, n, msg):
        if topic == "/camera_info" and n == 10:
            return bagedit.replace(msg, K=np.zeros(9), P=np.zeros(12))
        return msg

    bag, yaml_path = _edited(smoke_dir, tmp_path, edit)
    proc = _reconstruct(bag, yaml_path, tmp_path / "out", "assisted")
    assert proc.returncode == 0, proc.stderr
    summary = _summary(tmp_path / "out")
    assert summary["frames"]["skipped"] == {"bad_camera_info": 1}  # its image, not the 39 after it
    assert summary["frames"]["integrated"] == summary["frames"]["read"] - 1
    assert summary["messages_rejected"]["counts"] == {"bad_camera_info": 1}
    assert "/camera_info" in summary["messages_rejected"]["examples"]["bad_camera_info"]


def test_an_all_nan_image_is_skipped_as_no_depth(smoke_dir, tmp_path):
    def edit(topic, n, msg):
        if topic == "/image_rect" and n == 5:
            return bagedit.replace(msg, data=np.zeros_like(msg.data))  # 16UC1 zero = no return
        return msg

    bag, yaml_path = _edited(smoke_dir, tmp_path, edit)
    proc = _reconstruct(bag, yaml_path, tmp_path / "out", "assisted")
    assert proc.returncode == 0, proc.stderr
    assert _summary(tmp_path / "out")["frames"]["skipped"] == {"no_depth": 1}


def test_no_tf_static_fails_saying_why(smoke_dir, tmp_path):
    bag, yaml_path = _edited(smoke_dir, tmp_path, lambda topic, n, msg: None if topic == "/tf_static" else msg)
    _one_line_error(_reconstruct(bag, yaml_path, tmp_path / "out", "assisted"), "nothing integrated", "49 of 49")


def test_a_compartment_not_in_the_tf_tree_fails_saying_why(smoke_dir, tmp_path):
    (tmp_path / "c.yaml").write_text("compartments:\n  - frame_id: nowhere\n    size: [1.0, 0.5, 0.4]\n")
    proc = _reconstruct(smoke_dir / f"{NAME}.bag", tmp_path / "c.yaml", tmp_path / "out", "kinfu")
    _one_line_error(proc, "nothing integrated", "tf_unknown_frame", "nowhere")


@pytest.mark.parametrize(
    "setting, fragment",
    [
        ("raycast_step_factor=0", "raycast_step_factor: must be in (0, 1]"),
        ("model_stride=0", "model_stride: must be in [1, 16]"),
        ("max_grid_bytes=-1", "max_grid_bytes: must be in [1,"),
        ("icp_iterations=10,-1,4", "icp_iterations"),
        ("voxel_size_m=[1", "not valid YAML"),
        ("truncation_voxels=.nan", "truncation_voxels"),
    ],
)
def test_parameters_out_of_range_are_refused_before_any_work(smoke_dir, tmp_path, setting, fragment):
    proc = _reconstruct(
        smoke_dir / f"{NAME}.bag", smoke_dir / f"{NAME}.yaml", tmp_path / "out", "kinfu", "--set", setting
    )
    _one_line_error(proc, fragment)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("out", ["/proc/shelfscan-test", "/dev/null", "FILE"])
def test_an_unwritable_out_is_refused_before_reading(smoke_dir, tmp_path, out):
    if out == "FILE":
        out = tmp_path / "a-file"
        out.write_text("x")
    proc = _reconstruct(smoke_dir / f"{NAME}.bag", smoke_dir / f"{NAME}.yaml", out, "assisted")
    _one_line_error(proc, "--out")
    assert "integrated" not in proc.stdout  # refused before the replay


def test_bad_configuration_files_and_options_are_one_line_errors(smoke_dir, tmp_path):
    binary = tmp_path / "binary.yaml"
    binary.write_bytes(b"\xff\xfe\x00compartments")
    _one_line_error(_reconstruct(smoke_dir / f"{NAME}.bag", binary, tmp_path / "o", "assisted"), "not a UTF-8")
    partial = tmp_path / "partial.yaml"
    partial.write_text("scene: {}\nlocalisation_estimates: {}\nground_truth: x.tum\n")
    run_cli(
        "reconstruct",
        "--approach",
        "assisted",
        smoke_dir / f"{NAME}.bag",
        "--compartments",
        smoke_dir / f"{NAME}.yaml",
        "--voxel-size",
        "0.01",
        "--out",
        tmp_path / "run",
        check_rc=0,
    )
    _one_line_error(run_cli("evaluate", tmp_path / "run", "--recording", partial), "malformed")
    other = sqlite3.connect(tmp_path / "other.sqlite")
    other.execute("CREATE TABLE runs (a, b)")
    other.commit()
    _one_line_error(run_cli("report", tmp_path / "other.sqlite", "--out", tmp_path / "rep"), "not a shelfscan results")
    grid = tmp_path / "grid.yaml"
    for text, fragment in (
        ("downsample: 2\napproaches: {assisted: {}}\n", "downsample"),
        ("downsample: [abc]\napproaches: {assisted: {}}\n", "whole numbers"),
        ("approaches: {assisted: {voxel_size_m: 0.01}}\n", "voxel_size_m"),
    ):
        grid.write_text(text)
        _one_line_error(run_cli("sweep", smoke_dir, "--db", tmp_path / "s.sqlite", "--grid", grid), fragment)
    for option in (("--scheduler", "notanaddress"), ("--workers", "-2")):
        _one_line_error(
            run_cli("sweep", smoke_dir, "--db", tmp_path / "s.sqlite", "--grid", "smoke", *option), option[0]
        )


def test_evaluate_refuses_another_recordings_run(smoke_dir, tmp_path):
    run_cli(
        "reconstruct",
        "--approach",
        "assisted",
        smoke_dir / "ideal_left_2-boxes.bag",
        "--compartments",
        smoke_dir / f"{NAME}.yaml",
        "--voxel-size",
        "0.01",
        "--out",
        tmp_path / "run",
        check_rc=0,
    )
    _one_line_error(
        run_cli("evaluate", tmp_path / "run", "--recording", smoke_dir / f"{NAME}.yaml"),
        "ideal_left_2-boxes.bag",
        f"{NAME}.bag",
    )


def test_a_second_sweep_on_one_store_is_refused(tmp_path):
    store = Store(tmp_path / "s.sqlite")
    held = store.lock_for_writing()
    try:
        with pytest.raises(Exception, match="another sweep .* is writing to this store"):
            Store(tmp_path / "s.sqlite").lock_for_writing()
    finally:
        held.close()
    Store(tmp_path / "s.sqlite").lock_for_writing().close()  # free again once the first is done


def test_numbers_written_as_strings_are_numbers_in_a_compartments_file():
    (c,) = parse_compartments({"compartments": [{"frame_id": "c", "size": ["1e-9", 0.5, "3e-1"]}]}, "x.yaml")
    assert (c.width_m, c.depth_m, c.height_m) == (1e-9, 0.5, 0.3)


@pytest.mark.parametrize("approach", ["kinfu", "fused"])
def test_tsdf_projections_hold_no_negative_distance(smoke_dir, tmp_path, approach):
    for name in ("ideal_right_4-stacks", NAME):
        out = tmp_path / name
        run_cli(
            "reconstruct",
            smoke_dir / f"{name}.bag",
            "--compartments",
            smoke_dir / f"{name}.yaml",
            "--approach",
            approach,
            "--voxel-size",
            "0.004",
            "--out",
            out,
            check_rc=0,
        )
        D = np.load(out / "shelf_1_c2" / "projection.npy")
        fall_through = _summary(out)["grid"]["shape"][1] * 0.004  # v (j_max - j_min + 1)
        assert D.min() >= 0.0 and D.max() <= fall_through + 1e-6


def _children(pid: int) -> list[int]:
    kids = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid:
            kids.append(int(stat.parent.name))
    return kids


def _alive(pid: int) -> bool:
    """Running (not gone, not a zombie left for an init that does not reap)."""
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


def _wait_for(condition, timeout_s: float) -> bool:
    end = time.monotonic() + timeout_s
    while time.monotonic() < end:
        if condition():
            return True
        time.sleep(0.2)
    return False


def test_pool_workers_end_with_a_killed_sweep(smoke_dir, tmp_path):
    exe = Path(sys.executable).with_name("shelfscan")
    sweep = subprocess.Popen(
        [str(exe), "sweep", str(smoke_dir), "--db", str(tmp_path / "s.sqlite"), "--grid", "smoke", "--workers", "2"],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        # the resource tracker and two workers, their initialisers run (they import shelfscan first)
        assert _wait_for(lambda: len(_children(sweep.pid)) >= 3, 60), "no workers started"
        time.sleep(5)
        workers = _children(sweep.pid)
    finally:
        os.kill(sweep.pid, signal.SIGKILL)
        sweep.wait()
    assert _wait_for(lambda: not any(_alive(pid) for pid in workers), 20), "orphaned workers"


def test_a_killed_workers_runs_are_run_again(smoke_dir, tmp_path):
    """kill -9 of one pool worker used to abort the sweep (BrokenProcessPool); its runs go on."""
    from shelfscan.sweep.runner import run_sweep

    killed = []

    def kill_one_worker():
        def workers():
            return [c for c in multiprocessing.active_children() if c.name.startswith("SpawnProcess")]

        if _wait_for(lambda: workers(), 60):  # as soon as one exists: the sweep cannot be over yet
            victim = workers()[0]
            os.kill(victim.pid, signal.SIGKILL)
            killed.append(victim.pid)

    killer = threading.Thread(target=kill_one_worker)
    killer.start()
    result = run_sweep(smoke_dir, tmp_path / "s.sqlite", "smoke", workers=2, progress=False)
    killer.join()
    assert killed, "no worker was killed: the test tested nothing"
    rows = Store(tmp_path / "s.sqlite").rows()
    assert result.planned == len(rows) == 24 and result.failed == 0
    assert all(row["status"] == "ok" for row in rows)


@pytest.mark.parametrize("share", [0.3, 0.6])
@pytest.mark.parametrize("fmt", ["ros2", "ros2-sqlite3"])
def test_a_cut_short_ros2_bag_writes_what_it_held(tmp_path, fmt, share):
    """An mcap file without its end (a recording cut short: no summary, no footer), an sqlite3
    database without its last pages: read forward, the outputs hold the images before the cut, and
    the run exits 2 saying what was lost."""
    from shelfscan.sim.datasets import DATASETS, simulate_recording

    yaml_path = simulate_recording(tmp_path / "data", DATASETS["smoke"], "realistic", "left", "2-boxes", fmt=fmt)
    (storage,) = (tmp_path / "data" / NAME).glob("*.mcap" if fmt == "ros2" else "*.db3")
    data = storage.read_bytes()
    storage.write_bytes(data[: int(share * len(data))])  # 0.3: inside the first of two mcap chunks
    proc = _reconstruct(tmp_path / "data" / NAME, yaml_path, tmp_path / "out", "assisted")
    _one_line_error(proc, "index or end is missing or damaged", "of the 49 its metadata.yaml lists recovered")
    summary = _summary(tmp_path / "out")
    assert 0.5 * share * 49 < summary["frames"]["integrated"] <= share * 49 + 1
    assert summary["frames"]["in_recording"] == 49 and "read forward" in summary["error"]
    assert (tmp_path / "out" / "shelf_1_c2" / "projection.npy").exists()


@pytest.mark.parametrize("share", [0.35, 0.6, 0.81])
def test_a_cut_short_ros1_bag_writes_what_it_held(smoke_dir, tmp_path, share):
    """A ROS 1 bag cut short (its index gone with its end) is read forward chunk by chunk: the
    outputs hold the images of the chunks before the cut, and the run exits 2 saying what was lost."""
    data = (smoke_dir / f"{NAME}.bag").read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: int(share * len(data))])
    proc = _reconstruct(cut, smoke_dir / f"{NAME}.yaml", tmp_path / "out", "assisted")
    _one_line_error(proc, "cut.bag", "index or end is missing or damaged", "read forward")
    summary = _summary(tmp_path / "out")
    # 49 images over the bag: the cut keeps about its share of them, less the chunk it cut
    assert 0.5 * share * 49 < summary["frames"]["read"] <= share * 49 + 1
    assert summary["frames"]["integrated"] > 0 and "read forward" in summary["error"]
    assert (tmp_path / "out" / "shelf_1_c2" / "projection.npy").exists()


def test_an_unclosed_ros1_recording_is_read_forward(smoke_dir, tmp_path):
    """`rosbag record` stopped short leaves NAME.bag.active: index_pos 0 in the header (rosbag writes
    the index only on close) and the last chunk cut. Its chunks are read."""
    data = bytearray((smoke_dir / f"{NAME}.bag").read_bytes())
    pos = data.find(b"index_pos=") + len(b"index_pos=")
    data[pos : pos + 8] = bytes(8)
    active = tmp_path / f"{NAME}.bag.active"
    active.write_bytes(bytes(data[: len(data) // 2]))
    proc = _reconstruct(active, smoke_dir / f"{NAME}.yaml", tmp_path / "out", "assisted")
    _one_line_error(proc, ".bag.active", "read forward")
    read = _summary(tmp_path / "out")["frames"]["read"]
    assert 10 < read < 49


@pytest.mark.parametrize("fmt", ["ros1", "ros2", "ros2-sqlite3"])
def test_what_a_cut_bag_gives_is_the_whole_bags_first_messages(tmp_path, fmt):
    """Read forward, a bag cut at 55 % gives the intact bag's messages up to the cut, each as
    recorded (topic, stamp, content), and nothing made up. (Order is compared by stamp: at equal
    stamps rosbags' indexed reader goes by connection, a forward read by file position.)"""
    from shelfscan.io.bag import BagRecording
    from shelfscan.sim.datasets import DATASETS, simulate_recording

    yaml_path = simulate_recording(tmp_path / "data", DATASETS["smoke"], "realistic", "left", "2-boxes", fmt=fmt)
    whole_path = tmp_path / "data" / (yaml_path.stem + ".bag" if fmt == "ros1" else yaml_path.stem)
    with BagRecording(whole_path) as bag:
        whole = [(c.topic, stamp, msg) for c, stamp, msg in bag.recorded()]
    cut_path = tmp_path / "cut" / whole_path.name
    if fmt == "ros1":
        cut_path.parent.mkdir()
        data = whole_path.read_bytes()
        cut_path.write_bytes(data[: int(0.55 * len(data))])
    else:
        shutil.copytree(whole_path, cut_path)
        (storage,) = [p for p in cut_path.iterdir() if p.suffix in (".mcap", ".db3")]
        data = storage.read_bytes()
        storage.write_bytes(data[: int(0.55 * len(data))])
    with BagRecording(cut_path) as bag:
        assert bag.damage is not None and "read forward" in str(bag.damage)
        cut = [(c.topic, stamp, msg) for c, stamp, msg in bag.recorded()]
    assert 0.4 * len(whole) < len(cut) < 0.6 * len(whole)
    stamps = [stamp for _, stamp, _ in cut]
    assert stamps == sorted(stamps)
    cut_keys = Counter((topic, stamp) for topic, stamp, _ in cut)
    assert cut_keys <= Counter((topic, stamp) for topic, stamp, _ in whole)  # nothing made up
    assert Counter((t, s) for t, s, _ in whole if s < stamps[-1]) <= cut_keys  # nothing lost before the cut
    recorded_images = {stamp: msg for topic, stamp, msg in whole if topic == "/image_rect"}
    images = [(stamp, msg) for topic, stamp, msg in cut if topic == "/image_rect"]
    for stamp, msg in (images[0], images[-1]):
        recorded = recorded_images[stamp]
        assert bytes(msg.data) == bytes(recorded.data) and msg.header.stamp == recorded.header.stamp
