"""The ROS 2 node under a camera's stream: one thesis scan (640x480 depth at 30 Hz) played at recorded
speed by `shelfscan play` into the ROS 2 node (Fused, 4 mm unless told), player and node in their
own processes over Fast DDS on loopback, as on a robot.

Prints and writes (bench/results/ros2-stream-APPROACH-VOXEL.md): images played, received, integrated
(share), skipped behind the latency bound, dropped by the queue and lost in transport, latency from
receipt to integration (median, p95, max), the final map's mismatch against the offline every-image
map and whether it holds the bag's last image, and the baseline measured in the same run: the same
bag through offline `reconstruct` (its seconds per image against the stream's 33 ms).

    python bench/ros2_stream.py [--approach fused] [--voxel 0.004] [--recording realistic_left_4-boxes]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import signal
import subprocess
import sys
import time
from pathlib import Path

from shelfscan.compartment import load_compartments
from shelfscan.recon.approaches import approach
from shelfscan.run import run_recording
from shelfscan.sim.datasets import ensure_recordings

ROOT = Path(__file__).resolve().parent.parent
VENV = ROOT / ".venv-ros2" / "bin"
OUT = ROOT / "bench" / "out" / "thesis"


def _client(env, *args) -> dict:
    proc = subprocess.run(
        [str(VENV / "python"), str(ROOT / "tests" / "ros2_client.py"), *map(str, args)],
        env=env,
        capture_output=True,
        text=True,
        timeout=300,
    )
    if proc.returncode:
        raise SystemExit(proc.stderr[-2000:])
    return json.loads(proc.stdout.strip().splitlines()[-1])


def ros2_env() -> dict:
    """The benchmark's own ROS 2 graph: a domain of its own, discovery on localhost, Fast DDS."""
    return {
        **{k: v for k, v in os.environ.items() if not k.startswith(("ROS_", "RMW_"))},
        "ROS_DOMAIN_ID": str(1 + os.getpid() % 100),
        "ROS_AUTOMATIC_DISCOVERY_RANGE": "LOCALHOST",
        "RMW_IMPLEMENTATION": "rmw_fastrtps_cpp",
    }


def node_config(path: Path, approach_name: str, voxel_m: float, compartment) -> Path:
    """The node's settings file: the approach at a voxel size, one compartment (with its articles)."""
    import yaml

    settings = {"approach": approach_name, "parameters": {"voxel_size_m": voxel_m}}
    path.write_text(yaml.safe_dump({**settings, "compartments": [compartment.to_yaml_entry()]}))
    return path


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--approach", default="fused")
    parser.add_argument("--voxel", type=float, default=0.004)
    parser.add_argument("--recording", default="realistic_left_4-boxes")
    args = parser.parse_args()
    if not (VENV / "shelfscan").exists():
        raise SystemExit("the ROS 2 venv is missing: make ros2")
    ensure_recordings(OUT, "thesis", [args.recording])
    bag, recording_yaml = OUT / f"{args.recording}.bag", OUT / f"{args.recording}.yaml"
    compartment = load_compartments(recording_yaml)[0]
    params = approach(args.approach).params_type(voxel_size_m=args.voxel)

    # baseline, same machine, same run: offline reconstruct of the bag
    start = time.perf_counter()
    offline = run_recording(bag, approach=args.approach, params=params, compartments=[compartment])
    offline_s = time.perf_counter() - start
    images = offline.summaries[compartment.frame_id]["frames"]["in_recording"]
    last_stamp_ns = int(offline.replay.aggregator.states[compartment.frame_id].stamps_ns[-1])

    env = ros2_env()
    config = node_config(OUT / "bench_node.yaml", args.approach, args.voxel, compartment)
    node = subprocess.Popen(
        [str(VENV / "shelfscan"), "node", "--config", str(config)],
        env=env,
        start_new_session=True,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        if not _client(env, "wait-service", "/req_agg_scene_data", 120)["available"]:
            raise SystemExit("the node did not come up")
        start = time.perf_counter()
        player = subprocess.run(
            [str(VENV / "shelfscan"), "play", str(bag), "--wait-subscribers", "1"],
            env=env,
            capture_output=True,
            text=True,
        )
        play_s = time.perf_counter() - start
        if player.returncode:
            raise SystemExit(player.stderr[-2000:])
        # the node may be behind the stream: wait until it has handled every image it received
        ended = time.perf_counter()
        while True:
            status = _client(env, "diagnostics", 30, "images_integrated", "received_image")
            handled = int(status["images_integrated"]) + sum(
                int(v) for k, v in status.items() if k.startswith(("skipped_", "dropped_"))
            )
            if (
                int(status["waiting"]) == 0 and handled >= int(status["received_image"])
            ) or time.perf_counter() > ended + 120:
                break
            time.sleep(0.5)
        behind_s = time.perf_counter() - ended
        live_map = OUT / f"bench_live_{args.approach}.npz"
        reply = _client(env, "call", compartment.frame_id, live_map)
    finally:
        os.killpg(node.pid, signal.SIGINT)
        node.wait(timeout=20)
    lost = sum(int(v) for k, v in status.items() if k.startswith("lost_"))
    import numpy as np

    from shelfscan.evaluation.metrics import mismatch_ratio

    D_live = np.load(live_map)["projection"]
    D_offline = offline.projections[compartment.frame_id]
    integrated = int(status.get("images_integrated", 0))
    rows = [
        ("images in the bag", images),
        ("images received by the node", status.get("received_image")),
        ("images integrated", status.get("images_integrated")),
        ("dropped (queue full)", status.get("dropped_queue_full")),
        ("lost in transport (all topics)", lost),
        ("skipped", sum(int(v) for k, v in status.items() if k.startswith("skipped_"))),
        *[(f"skipped: {k[len('skipped_') :]}", v) for k, v in sorted(status.items()) if k.startswith("skipped_")],
        ("share integrated", f"{100 * integrated / images:.1f} %"),
        ("latency receipt -> integrated, median ms", status.get("latency_ms_median")),
        ("latency receipt -> integrated, p95 ms", status.get("latency_ms_p95")),
        ("latency receipt -> integrated, max ms", status.get("latency_ms_max")),
        ("integration ms per image (the node's moving average)", status.get("integration_ms")),
        (
            "final map's mismatch against the offline every-image map (cells > 10 cm apart)",
            f"{100 * mismatch_ratio(D_live, D_offline):.2f} %" if D_live.shape == D_offline.shape else "no map",
        ),
        ("final map: last image stamp = the bag's last image's", reply.get("last_image_stamp_ns") == last_stamp_ns),
        ("playback wall s (with discovery and linger)", f"{play_s:.1f}"),
        ("node done after the player, s (how far behind it ran)", f"{behind_s:.1f}"),
        ("baseline: offline reconstruct, ms per image", f"{offline_s / images * 1e3:.1f}"),
        ("stream budget, ms per image (30 Hz)", "33.3"),
    ]
    write_table(
        ROOT / "bench" / "results" / f"ros2-stream-{args.approach}-{args.voxel * 1e3:g}mm.md",
        f"ROS 2 node under a 640x480 30 Hz stream: {args.approach}, {args.voxel * 1e3:g} mm, {args.recording}",
        "Command: `make bench-ros2` (bench/ros2_stream.py).\n"
        "Player and node in separate processes, Fast DDS on loopback; the baseline ran in the same run.",
        rows,
    )
    return 0


def write_table(path: Path, title: str, how: str, rows: list) -> None:
    """A results file (printed too): the title, the machine and how it was measured, a quantity | value table."""
    machine = f"{platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}"
    lines = [f"# {title}", "", f"Machine: {machine}. {how}", "", "| quantity | value |", "|---|---:|"]
    text = "\n".join([*lines, *[f"| {name} | {value} |" for name, value in rows], ""])
    print(text)
    path.write_text(text)


if __name__ == "__main__":
    sys.exit(main())
