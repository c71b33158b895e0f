"""The command line as a user meets it: every subcommand, and bad input -> one line, exit code 2."""

import dataclasses
import json
import os
import subprocess
import sys
import zipfile
from pathlib import Path

import numpy as np
from rosbags.rosbag1 import Writer

from shelfscan.io import tum
from shelfscan.io.bag import typestore_for

from conftest import message_lines, run_cli

NAME = "ideal_left_2-boxes"


def _assert_one_line_error(proc, *fragments):
    assert proc.returncode == 2, proc.stderr
    lines = message_lines(proc.stderr)
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("shelfscan: error: ") and "Traceback" not in proc.stderr
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_simulate_reconstruct_evaluate(tmp_path):
    run_cli("simulate", tmp_path / "data", "--dataset", "smoke", "--only", NAME, check_rc=0)
    data = tmp_path / "data"
    proc = run_cli(
        "reconstruct",
        data / f"{NAME}.bag",
        "--compartments",
        data / f"{NAME}.yaml",
        "--approach",
        "assisted",
        "--out",
        tmp_path / "run",
        "--voxel-size",
        "0.01",
        check_rc=0,
    )
    assert "shelf_1_c2" in proc.stdout
    D = np.load(tmp_path / "run" / "shelf_1_c2" / "projection.npy")
    assert D.dtype == np.float32 and D.shape == (141, 37)
    proc = run_cli(
        "evaluate",
        tmp_path / "run",
        "--recording",
        data / f"{NAME}.yaml",
        "--reference",
        tmp_path / "run" / "shelf_1_c2" / "projection.npy",
        check_rc=0,
    )
    assert "ate_true_m" in proc.stdout
    metrics = json.loads((tmp_path / "run" / "metrics.json").read_text())["shelf_1_c2"]
    assert metrics["mismatch_reference"] == 0.0  # against itself
    assert metrics["within_voxel_analytic_interior"] > 0.99
    import matplotlib.image

    picture = matplotlib.image.imread(tmp_path / "run" / "shelf_1_c2" / "trajectory.png")
    assert picture.shape[0] > 400 and picture.shape[1] > 600  # estimate, truth and per-axis error
    # detect: boxes.json beside the projection, the boxes of the 2-boxes arrangement
    proc = run_cli("detect", tmp_path / "run", check_rc=0)
    boxes = json.loads((tmp_path / "run" / "shelf_1_c2" / "boxes.json").read_text())
    assert len(boxes["boxes"]) == 2 and boxes["voxel_size_m"] == 0.01 and "2 boxes in 1 compartment" in proc.stdout
    assert {"x_min_m", "x_max_m", "z_min_m", "z_max_m", "distance_m", "pick_point_m", "confidence"} <= set(
        boxes["boxes"][0]
    )


def test_true_ate_equals_evo_ape(smoke_dir, tmp_path):
    name = "realistic_left_2-boxes"
    run_cli(
        "reconstruct",
        "--approach",
        "assisted",
        smoke_dir / f"{name}.bag",
        "--compartments",
        smoke_dir / f"{name}.yaml",
        "--out",
        tmp_path / "run",
        "--voxel-size",
        "0.01",
        check_rc=0,
    )
    run_cli("evaluate", tmp_path / "run", "--recording", smoke_dir / f"{name}.yaml", check_rc=0)
    ours = json.loads((tmp_path / "run" / "metrics.json").read_text())["shelf_1_c2"]["ate_true_m"]
    evo_home = tmp_path / "home"
    evo_home.mkdir()
    subprocess.run(
        [
            str(Path(sys.executable).with_name("evo_ape")),
            "tum",
            str(smoke_dir / f"{name}.gt.tum"),
            str(tmp_path / "run" / "shelf_1_c2" / "trajectory.tum"),
            "--save_results",
            str(tmp_path / "ape.zip"),
        ],
        check=True,
        capture_output=True,
        env={**os.environ, "HOME": str(evo_home)},
    )
    with zipfile.ZipFile(tmp_path / "ape.zip") as z:
        evo_rmse = json.loads(z.read("stats.json"))["rmse"]
    assert ours > 1e-3  # realistic: a real error to compare, not two zeros
    assert abs(ours - evo_rmse) < 1e-6


def test_reconstruct_tf_drift_option_raises_the_assisted_trajectory(smoke_dir, tmp_path):
    name = "realistic_left_2-boxes"
    for label, extra in (("plain", ()), ("drift", ("--tf-drift-z", "0.03"))):
        run_cli(
            "reconstruct",
            "--approach",
            "assisted",
            smoke_dir / f"{name}.bag",
            "--compartments",
            smoke_dir / f"{name}.yaml",
            "--out",
            tmp_path / label,
            "--voxel-size",
            "0.01",
            *extra,
            check_rc=0,
        )
    stamps, plain = tum.read_tum(tmp_path / "plain" / "shelf_1_c2" / "trajectory.tum")
    _, drifted = tum.read_tum(tmp_path / "drift" / "shelf_1_c2" / "trajectory.tum")
    rise = drifted[:, 2, 3] - plain[:, 2, 3]
    np.testing.assert_allclose(rise, 0.03 * (stamps - stamps[0]) * 1e-9, atol=1e-6)  # TUM text precision
    summary = json.loads((tmp_path / "drift" / "shelf_1_c2" / "summary.json").read_text())
    assert summary["replay"]["tf_drift_z_m_per_s"] == 0.03


# --- bad input --------------------------------------------------------------------------------


def _reconstruct(bag, compartments, out, *extra):
    if "--approach" not in extra:
        extra = ("--approach", "assisted", *extra)
    return run_cli("reconstruct", bag, "--compartments", compartments, "--out", out, "--voxel-size", "0.01", *extra)


def test_missing_bag_and_not_a_bag(smoke_dir, tmp_path):
    comp = smoke_dir / f"{NAME}.yaml"
    _assert_one_line_error(_reconstruct(tmp_path / "nope.bag", comp, tmp_path / "o"), "nope.bag", "no such")
    junk = tmp_path / "junk.bag"
    junk.write_bytes(os.urandom(5000))
    _assert_one_line_error(_reconstruct(junk, comp, tmp_path / "o"), "junk.bag", "not a readable bag")


def test_truncated_bag(smoke_dir, tmp_path):
    data = (smoke_dir / f"{NAME}.bag").read_bytes()
    cut = tmp_path / "cut.bag"
    cut.write_bytes(data[: len(data) * 2 // 3])
    _assert_one_line_error(_reconstruct(cut, smoke_dir / f"{NAME}.yaml", tmp_path / "o"), "cut.bag")


def test_corrupt_bag_keeps_what_was_computed(smoke_dir, tmp_path):
    data = bytearray((smoke_dir / f"{NAME}.bag").read_bytes())
    # break the opcode of one message record in the second half; the index at the end stays intact
    pos = data.find(b"\x04\x00\x00\x00op=\x02", len(data) * 6 // 10)
    data[pos + 7] = 0x09
    bad = tmp_path / "bad.bag"
    bad.write_bytes(bytes(data))
    proc = _reconstruct(bad, smoke_dir / f"{NAME}.yaml", tmp_path / "o")
    _assert_one_line_error(proc, "bad.bag", "corrupt or truncated")
    summary = json.loads((tmp_path / "o" / "shelf_1_c2" / "summary.json").read_text())
    assert 0 < summary["frames"]["integrated"] < 49
    assert "corrupt" in summary["error"]
    assert np.load(tmp_path / "o" / "shelf_1_c2" / "projection.npy").shape == (141, 37)


def test_missing_topic_lists_the_topics(smoke_dir, tmp_path):
    proc = _reconstruct(
        smoke_dir / f"{NAME}.bag", smoke_dir / f"{NAME}.yaml", tmp_path / "o", "--topic-image", "/camera/depth"
    )
    _assert_one_line_error(proc, "'/camera/depth'", "/image_rect (sensor_msgs/msg/Image)", "/tf_static")


def test_malformed_compartments_file_names_the_field(smoke_dir, tmp_path):
    bad = tmp_path / "c.yaml"
    bad.write_text("compartments:\n  - frame_id: shelf_1_c2\n    size: [1.4, 0.5]\n")
    _assert_one_line_error(_reconstruct(smoke_dir / f"{NAME}.bag", bad, tmp_path / "o"), "compartments[0].size")


def test_grid_over_the_memory_limit_is_refused_before_allocating(smoke_dir, tmp_path):
    proc = run_cli(
        "reconstruct",
        "--approach",
        "assisted",
        smoke_dir / f"{NAME}.bag",
        "--compartments",
        smoke_dir / f"{NAME}.yaml",
        "--out",
        tmp_path / "o",
        "--voxel-size",
        "0.0002",
    )
    _assert_one_line_error(proc, "voxel_size_m=0.0002", "GiB", "limit")
    assert not (tmp_path / "o").exists()


def _tiny_bag(path, *, encoding="16UC1", info_size=(4, 3), image_size=(4, 3)):
    store = typestore_for(ros1=True)
    T = store.types
    hdr = lambda frame: T["std_msgs/msg/Header"](  # noqa: E731
        seq=0, stamp=T["builtin_interfaces/msg/Time"](sec=10, nanosec=0), frame_id=frame
    )
    w_img, h_img = image_size
    bpp = {"16UC1": 2, "rgb8": 3, "32FC1": 4}[encoding]
    img = T["sensor_msgs/msg/Image"](
        header=hdr("cam"),
        height=h_img,
        width=w_img,
        encoding=encoding,
        is_bigendian=0,
        step=w_img * bpp,
        data=np.full(w_img * h_img * bpp, 3, np.uint8),
    )
    w_info, h_info = info_size
    info = T["sensor_msgs/msg/CameraInfo"](
        header=hdr("cam"),
        height=h_info,
        width=w_info,
        distortion_model="",
        D=np.zeros(0),
        K=np.array([2.0, 0, 2, 0, 2, 1.5, 0, 0, 1]),
        R=np.eye(3).reshape(-1),
        P=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=T["sensor_msgs/msg/RegionOfInterest"](x_offset=0, y_offset=0, height=0, width=0, do_rectify=False),
    )
    ts = T["geometry_msgs/msg/TransformStamped"](
        header=hdr("c"),
        child_frame_id="cam",
        transform=T["geometry_msgs/msg/Transform"](
            translation=T["geometry_msgs/msg/Vector3"](x=0, y=0, z=0),
            rotation=T["geometry_msgs/msg/Quaternion"](x=0, y=0, z=0, w=1),
        ),
    )
    with Writer(path) as w:
        for topic, msgtype, msg in (
            ("/tf_static", "tf2_msgs/msg/TFMessage", T["tf2_msgs/msg/TFMessage"](transforms=[ts])),
            ("/camera_info", "sensor_msgs/msg/CameraInfo", info),
            ("/image_rect", "sensor_msgs/msg/Image", img),
        ):
            conn = w.add_connection(topic, msgtype, typestore=store)
            w.write(conn, 10 * 10**9, store.serialize_ros1(msg, msgtype))
    comp = path.with_suffix(".yaml")
    comp.write_text("compartments:\n  - frame_id: c\n    size: [1, 1, 1]\n")
    return comp


def test_unsupported_encoding(tmp_path):
    comp = _tiny_bag(tmp_path / "rgb.bag", encoding="rgb8")
    _assert_one_line_error(_reconstruct(tmp_path / "rgb.bag", comp, tmp_path / "o"), "/image_rect", "rgb8")


def test_image_size_disagreeing_with_camera_info(tmp_path):
    comp = _tiny_bag(tmp_path / "size.bag", info_size=(8, 6))
    _assert_one_line_error(_reconstruct(tmp_path / "size.bag", comp, tmp_path / "o"), "4x3", "8x6")


def test_tiny_valid_bag_reconstructs(tmp_path):
    comp = _tiny_bag(tmp_path / "ok.bag")
    proc = _reconstruct(tmp_path / "ok.bag", comp, tmp_path / "o")
    assert proc.returncode == 0, proc.stderr
    stamps, _ = tum.read_tum(tmp_path / "o" / "c" / "trajectory.tum")
    assert list(stamps) == [10 * 10**9]


def test_params_prints_every_parameter_loadable_by_params(smoke_dir, tmp_path):
    import yaml

    from shelfscan.config import make_params
    from shelfscan.recon.approaches import APPROACHES

    for name, entry in APPROACHES.items():
        text = run_cli("params", name, check_rc=0).stdout
        values = yaml.safe_load(text)
        assert set(values) == {f.name for f in dataclasses.fields(entry.params_type)}
        assert make_params(entry.params_type, values, "params") == entry.params_type()
        assert "# m; range (0, 1]" in text  # voxel_size_m's unit and range
    (tmp_path / "fused.yaml").write_text(
        run_cli("params", "fused", check_rc=0).stdout.replace("voxel_size_m: 0.004", "voxel_size_m: 0.01")
    )
    run_cli(
        "reconstruct",
        smoke_dir / f"{NAME}.bag",
        "--compartments",
        smoke_dir / f"{NAME}.yaml",
        "--approach",
        "fused",
        "--params",
        tmp_path / "fused.yaml",
        "--out",
        tmp_path / "out",
        check_rc=0,
    )
    summary = json.loads((tmp_path / "out" / "shelf_1_c2" / "summary.json").read_text())
    assert summary["parameters"]["voxel_size_m"] == 0.01
    assert run_cli("--version", check_rc=0).stdout.startswith("shelfscan 0.1.0+")
