"""The `shelfscan` command's arguments: every subcommand, its options and their help."""

from __future__ import annotations

import argparse
import dataclasses
import functools
from pathlib import Path

from shelfscan import code_version
from shelfscan.cli.commands import (
    cmd_demo,
    cmd_detect,
    cmd_evaluate,
    cmd_node,
    cmd_params,
    cmd_play,
    cmd_reconstruct,
    cmd_report,
    cmd_simulate,
    cmd_sweep,
)
from shelfscan.config import AssistedParams, ReplayOptions, Topics, UpdateRule
from shelfscan.io.tum_rgbd import CAMERA_PRESETS
from shelfscan.recon.approaches import APPROACHES
from shelfscan.ros.play import PlayOptions
from shelfscan.run import DEFAULT_APPROACH
from shelfscan.sim.datasets import DATASETS, HANDHELD
from shelfscan.sweep.grid import GRIDS

DESCRIPTION = "The `shelfscan` command: a thin shell over the library. Known errors -> one line, exit code 2."


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in --help, where it has one and its help does not already say it."""

    def _get_help_string(self, action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text or "%(default)" in text:
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="shelfscan", description=DESCRIPTION, formatter_class=_HelpFormatter)
    parser.add_argument("--version", action="version", version=f"shelfscan {code_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    sub.add_parser = functools.partial(sub.add_parser, formatter_class=_HelpFormatter)

    p = sub.add_parser("params", help="print an approach's parameters as YAML (defaults, units, ranges), for --params")
    p.add_argument("approach", choices=list(APPROACHES), help="the approach whose parameters to print")
    p.set_defaults(func=cmd_params)

    p = sub.add_parser("simulate", help="write simulated test scans as bags, each with its truth in NAME.yaml")
    p.add_argument("out_dir", type=Path, help="folder for NAME.bag and NAME.yaml of every recording")
    p.add_argument(
        "--dataset",
        choices=[*DATASETS, HANDHELD],
        default="smoke",
        help="smoke: 4 small scans in seconds; thesis: the thesis's 28 scans at 640x480 (~2.5 min, 2.5 GB); "
        "picking: box arrangements for detection; handheld: a room seen by a handheld camera turning +-60 deg, "
        "a TUM RGB-D folder with ground truth (default %(default)s)",
    )
    p.add_argument("--seed", type=int, default=0, help="seed of the sensor noise and the robot's errors")
    p.add_argument(
        "--format", choices=["ros1", "ros2", "ros2-sqlite3"], default="ros1", help="ROS 1 .bag, ROS 2 mcap or sqlite3"
    )
    p.add_argument("--only", nargs="+", metavar="NAME", help="write only these recordings")
    p.set_defaults(func=cmd_simulate)

    p = sub.add_parser("reconstruct", help="replay a recording and build each compartment's projection")
    p.add_argument("bag", type=Path, help="ROS 1 .bag file, ROS 2 bag folder, or TUM RGB-D folder")
    p.add_argument(
        "--compartments", type=Path, help="YAML with a 'compartments:' list (bags; a simulated NAME.yaml has one)"
    )
    p.add_argument(
        "--approach",
        choices=sorted(APPROACHES),
        help=f"default {DEFAULT_APPROACH['bag']} for bags (the most accurate: depth alignment with tf as prior), "
        f"{DEFAULT_APPROACH['tum']} for TUM folders (no tf to follow); "
        "assisted where no depth alignment is wanted",
    )
    p.add_argument("--out", type=Path, required=True, help="output folder, one subfolder per compartment")
    p.add_argument("--voxel-size", type=float, help=f"metres (default {AssistedParams().voxel_size_m})")
    p.add_argument("--downsample", type=int, help=f"keep every N-th image (default {ReplayOptions().downsample})")
    p.add_argument(
        "--tf-drift-z",
        type=float,
        metavar="M_PER_S",
        help="experiments (thesis Fig. 4.7): raise every tf pose by this rate x time since the first image",
    )
    p.add_argument(
        "--update",
        choices=[u.value for u in UpdateRule],
        help=f"assisted: Alg. 1's update (default {AssistedParams().update.value}; binary is the thesis's f = 1)",
    )
    p.add_argument(
        "--min-hits",
        type=int,
        help=f"assisted: points per voxel for --update hits (default {AssistedParams().min_hits})",
    )
    p.add_argument("--params", type=Path, help="YAML mapping of the approach's parameters")
    p.add_argument(
        "--set",
        action="append",
        metavar="NAME=VALUE",
        help="one parameter of the approach, e.g. --set icp_iterations=20,12,8 (repeatable)",
    )
    p.add_argument(
        "--volume-size",
        type=float,
        help="TUM folders: a cube of this edge (m) in front of the first camera, which the scene may leave "
        "(default: no bound; the block-sparse volume adds blocks wherever the camera looks, up to max_grid_bytes)",
    )
    camera = p.add_mutually_exclusive_group()
    camera.add_argument(
        "--camera",
        choices=sorted(CAMERA_PRESETS),
        help="TUM folders: the camera's intrinsics by name (default: 'default', the benchmark's "
        f"{','.join(f'{v:g}' for v in CAMERA_PRESETS['default'])}, which it advises for its depth images, "
        "registered to the colour camera by the sensor's factory calibration; fr1, fr2, fr3: the calibrated "
        "Freiburg cameras, which hold for undistorted images only, and shelfscan does not undistort)",
    )
    camera.add_argument("--intrinsics", help="TUM folders: fx,fy,cx,cy (instead of --camera)")
    p.add_argument(
        "--truth",
        type=Path,
        metavar="NAME.yaml",
        help="a simulated recording's description: score the run (metrics.json, as evaluate) and log its true poses",
    )
    p.add_argument(
        "--rerun",
        type=Path,
        metavar="FILE.rrd",
        help="write a Rerun recording (depth under the estimated camera, trajectory, box, mesh, projection; "
        "view with `rerun FILE.rrd`; needs the viz extra)",
    )
    for f in dataclasses.fields(Topics):
        p.add_argument(f"--topic-{f.name.replace('_', '-')}", dest=f"topic_{f.name}", help=f"default {f.default}")
    p.set_defaults(func=cmd_reconstruct)

    p = sub.add_parser("evaluate", help="score a run against a simulated recording's or a TUM folder's truth")
    p.add_argument("run_dir", type=Path, help="a reconstruct --out folder")
    p.add_argument(
        "--recording",
        type=Path,
        required=True,
        help="the recording's NAME.yaml (written by simulate), or the TUM RGB-D folder (its groundtruth.txt: "
        "ATE from the true start and aligned, 1-second RPE)",
    )
    p.add_argument("--reference", type=Path, help="a projection.npy to compare against (e.g. the ideal run's)")
    p.set_defaults(func=cmd_evaluate)

    p = sub.add_parser(
        "detect", help="find the visible box front faces and pick points in a run's projections (boxes.json)"
    )
    p.add_argument("run_dir", type=Path, help="a reconstruct --out folder")
    p.add_argument("--params", type=Path, help="YAML mapping of the detector's parameters (config.DetectParams)")
    p.set_defaults(func=cmd_detect)

    p = sub.add_parser("sweep", help="run a parameter grid over a dataset into a resumable SQLite store")
    p.add_argument("dataset_dir", type=Path, help="a simulate folder (NAME.bag + NAME.yaml)")
    p.add_argument("--db", type=Path, required=True, help="results.sqlite (artefacts go beside it)")
    p.add_argument(
        "--grid",
        required=True,
        help=f"a built-in grid ({', '.join(GRIDS)}; thesis is the thesis's 2240 runs, smoke a small one) "
        "or a grid YAML file (its format: shelfscan.sweep.grid)",
    )
    p.add_argument("--workers", type=int, help="local processes (default: one per core)")
    p.add_argument("--scheduler", help="join a Dask cluster: tcp://HOST:PORT")
    p.add_argument("--dask-local", type=int, metavar="N", help="start a Dask LocalCluster of N workers")
    p.add_argument("--export", type=Path, help="also write the store as CSV")
    p.set_defaults(func=cmd_sweep)

    p = sub.add_parser("report", help="an HTML page of a sweep store beside the thesis's chapter 4")
    p.add_argument("db", type=Path, help="results.sqlite of `shelfscan sweep`")
    p.add_argument("--out", type=Path, required=True, help="folder for index.html")
    p.set_defaults(func=cmd_report)

    p = sub.add_parser(
        "node",
        help="run the scene_aggregator ROS node (ROS 1 or ROS 2; see README); "
        "ROS 2 arguments follow --ros-args as for any ROS 2 node",
    )
    p.add_argument("--config", type=Path, help="YAML with approach, parameters, compartments, topics")
    p.add_argument(
        "--ros",
        choices=["auto", "1", "2"],
        default="auto",
        help="client library: auto is ROS 2 where rclpy imports (the ROS 2 venv), else ROS 1 (default auto)",
    )
    p.set_defaults(func=cmd_node)

    p = sub.add_parser(
        "play",
        help="publish a ROS 1 or ROS 2 bag into a ROS 2 graph at recorded speed, with /clock "
        "(what `ros2 bag play` does; needs the ROS 2 venv)",
    )
    p.add_argument("bag", type=Path, help="ROS 1 .bag file or ROS 2 bag folder")
    p.add_argument("--rate", type=float, default=PlayOptions.rate, help="speed factor (default %(default)s)")
    p.add_argument("--topics", nargs="+", metavar="TOPIC", help="play only these topics (default: every topic)")
    p.add_argument("--no-clock", action="store_true", help="do not publish /clock")
    p.add_argument(
        "--best-effort", action="store_true", help="publish every topic but tf best-effort (as many camera drivers)"
    )
    p.add_argument(
        "--wait-subscribers",
        type=int,
        default=PlayOptions.wait_subscribers,
        metavar="N",
        help=f"before playing, wait (up to {PlayOptions.wait_limit_s:g} s) until every played topic has N "
        "subscribers (default %(default)s)",
    )
    p.add_argument(
        "--linger",
        type=float,
        default=PlayOptions.linger_s,
        metavar="S",
        help="stay in the graph this long after the last message, for late joiners of /tf_static (default %(default)s)",
    )
    p.set_defaults(func=cmd_play)

    p = sub.add_parser(
        "demo",
        help="simulate the smoke set, reconstruct one scan with every output, sweep the three approaches "
        "over the set, print their scores and write the report",
    )
    p.add_argument("out_dir", type=Path, nargs="?", default=Path("demo_out"), help="output folder")
    p.set_defaults(func=cmd_demo)
    return parser
