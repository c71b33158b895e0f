"""All day: the ROS 2 node (Fused, 4 mm, the defaults) under a looping 640x480 30 Hz scan for a set
time, a map request and a reset after every scan, two compartments added and removed every minute.
Bounded: it stops by itself after --minutes (20 by default), and each step has its own time limit.

Measures the node's resident memory (from /proc, every scan), its latency p95 and the counts it
reports in /diagnostics after each scan (integrated, skipped behind, dropped, lost), the service
replies, and the node's log (tracebacks, errors). Writes bench/results/soak.md.

    python bench/soak.py [--minutes 20] [--recording realistic_left_4-boxes]
"""

from __future__ import annotations

import argparse
import os
import signal
import statistics
import subprocess
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from ros2_stream import OUT, ROOT, VENV, _client, node_config, ros2_env, write_table  # noqa: E402

from shelfscan.compartment import load_compartments  # noqa: E402
from shelfscan.sim.datasets import ensure_recordings  # noqa: E402


def _rss_mb(pid: int) -> float:
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) / 1024
    return float("nan")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--recording", default="realistic_left_4-boxes")
    parser.add_argument("--approach", default="fused")
    args = parser.parse_args()
    if not (VENV / "shelfscan").exists():
        raise SystemExit("the ROS 2 venv is missing: make ros2")
    ensure_recordings(OUT, "thesis", [args.recording])
    bag = OUT / f"{args.recording}.bag"
    compartment = load_compartments(OUT / f"{args.recording}.yaml")[0]
    env = ros2_env()
    config = node_config(OUT / "soak_node.yaml", args.approach, 0.004, compartment)
    log_path = OUT / "soak_node.log"
    log = open(log_path, "w")
    node = subprocess.Popen(
        [str(VENV / "shelfscan"), "node", "--config", str(config)],
        env=env,
        start_new_session=True,
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    scans, samples, replies_failed, manage_failed = 0, [], 0, 0
    started = time.monotonic()
    next_manage = started + 60.0
    try:
        if not _client(env, "wait-service", "/req_agg_scene_data", 120)["available"]:
            raise SystemExit("the node did not come up")
        while time.monotonic() - started < args.minutes * 60:
            player = subprocess.run(
                [str(VENV / "shelfscan"), "play", str(bag), "--wait-subscribers", "1"],
                env=env,
                capture_output=True,
                text=True,
                timeout=120,
            )
            if player.returncode:
                raise SystemExit(player.stderr[-2000:])
            reply = _client(env, "call", compartment.frame_id, OUT / "soak_map.npz")
            replies_failed += not reply["success"]
            status = _client(env, "diagnostics", 30, "images_integrated", "received_image")
            scans += 1
            samples.append(
                {
                    "t_s": time.monotonic() - started,
                    "rss_mb": _rss_mb(node.pid),
                    "p95_ms": float(status.get("latency_ms_p95", "nan")),
                    "behind": int(status.get("behind_since_start", 0)),
                    "dropped": int(status.get("dropped_queue_full", 0)),
                    "lost": sum(int(v) for k, v in status.items() if k.startswith("lost_")),
                    "received": int(status.get("received_image", 0)),
                    "integrated_scan": reply["images_integrated"],
                }
            )
            if not _client(env, "reset", compartment.frame_id)["success"]:
                replies_failed += 1
            if time.monotonic() >= next_manage:
                next_manage += 60.0
                for n in (1, 2):
                    manage_failed += not _client(env, "manage", "add", f"soak_{n}", 1.0, 0.5, 0.3)["success"]
                for n in (1, 2):
                    manage_failed += not _client(env, "manage", "remove", f"soak_{n}")["success"]
            print(f"scan {scans}: {samples[-1]}", flush=True)
    finally:
        os.killpg(node.pid, signal.SIGINT)
        try:
            node.wait(timeout=20)
        except subprocess.TimeoutExpired:
            os.killpg(node.pid, signal.SIGKILL)
        log.close()
    text_log = log_path.read_text()
    tracebacks = text_log.count("Traceback")
    errors = sum(1 for line in text_log.splitlines() if "[ERROR]" in line or " error" in line.lower())
    settled = [s for s in samples if s["t_s"] >= 120.0] or samples
    base, last = settled[0]["rss_mb"], samples[-1]["rss_mb"]
    rows = [
        ("minutes run", f"{(samples[-1]['t_s'] if samples else 0) / 60:.1f}"),
        ("scans played (each followed by a map request and a reset)", scans),
        ("resident memory at 2 min, MB", f"{base:.0f}"),
        ("resident memory at the end, MB", f"{last:.0f}"),
        ("growth after the first 2 minutes", f"{100 * (last - base) / base:+.1f} %"),
        ("resident memory max, MB", f"{max(s['rss_mb'] for s in samples):.0f}"),
        ("latency p95 per scan, worst ms", f"{max(s['p95_ms'] for s in samples):.1f}"),
        ("latency p95 per scan, median ms", f"{statistics.median(s['p95_ms'] for s in samples):.1f}"),
        ("images received", samples[-1]["received"]),
        ("skipped behind (counted)", samples[-1]["behind"]),
        ("dropped (queue full)", samples[-1]["dropped"]),
        ("lost in transport", samples[-1]["lost"]),
        ("map requests or resets that failed", replies_failed),
        ("compartment adds/removes that failed", manage_failed),
        ("tracebacks in the node's log", tracebacks),
        ("error lines in the node's log", errors),
    ]
    write_table(
        ROOT / "bench" / "results" / "soak.md",
        f"Soak: the ROS 2 node ({args.approach}, 4 mm) under a looping 640x480 30 Hz scan",
        f"Command: `make bench-soak` (bench/soak.py --minutes {args.minutes:g}); recording {args.recording}, played "
        "again after each scan's map request and reset, 2 compartments added and removed every minute.",
        rows,
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
