"""The `shelfscan` command: a thin shell over the library. Known errors -> one line, exit code 2."""

from __future__ import annotations

import argparse
import dataclasses
import enum
import functools
import re
import sys
from pathlib import Path

from shelfscan import code_version
from shelfscan.compartment import load_compartments
from shelfscan.config import AssistedParams, ReplayOptions, Topics, UpdateRule, make_params, params_to_dict
from shelfscan.errors import ConfigError, ShelfscanError
from shelfscan.files import load_yaml, writable_file, writable_folder
from shelfscan.progress import FrameProgress
from shelfscan.recon.approaches import APPROACHES, approach
from shelfscan.report.table import print_table
from shelfscan.ros.play import PlayOptions
from shelfscan.run import DEFAULT_APPROACH, TumOptions
from shelfscan.sim.datasets import DATASETS, HANDHELD
from shelfscan.sweep.grid import GRIDS

EXIT_INPUT = 2


def cmd_simulate(args) -> int:
    from shelfscan.sim.datasets import simulate_dataset

    paths = simulate_dataset(
        args.out_dir,
        args.dataset,
        seed=args.seed,
        fmt=args.format,
        only=args.only,
        progress=lambda name: print(f"wrote {name}", file=sys.stderr),
    )
    print(f"{len(paths)} recordings in {args.out_dir}")
    return 0


def _approach_params(args):
    """The approach's parameter record: --params FILE, then --set NAME=VALUE, then the named options."""
    import yaml

    params_type = approach(args.approach).params_type
    values = {}
    if args.params:
        loaded = load_yaml(args.params)
        if not isinstance(loaded, dict):
            raise ConfigError(f"{args.params}: expected a mapping of {params_type.__name__} fields")
        values.update(loaded)
    for item in args.set or []:
        name, sep, text = item.partition("=")
        if not sep:
            raise ConfigError(f"--set {item!r}: expected NAME=VALUE")
        try:
            values[name.strip().replace("-", "_")] = yaml.safe_load(text)
        except yaml.YAMLError:
            raise ConfigError(f"--set {item!r}: the value is not valid YAML") from None
    for name in ("voxel_size_m", "update", "min_hits"):
        cli = getattr(args, {"voxel_size_m": "voxel_size"}.get(name, name))
        if cli is not None:
            values[name] = cli
    return make_params(params_type, values, f"{args.approach} parameters")


def _replay_options(args) -> ReplayOptions:
    topics = Topics(**{f.name: getattr(args, f"topic_{f.name}") or f.default for f in dataclasses.fields(Topics)})
    given = {"downsample": args.downsample, "tf_drift_z_m_per_s": args.tf_drift_z}
    return ReplayOptions(topics=topics, **{name: value for name, value in given.items() if value is not None})


def _intrinsics(text: str | None) -> tuple[float, float, float, float] | None:
    if not text:
        return None
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        values = ()
    if len(values) != 4:
        raise ConfigError(f"--intrinsics {text!r}: expected fx,fy,cx,cy")
    return values


def cmd_reconstruct(args) -> int:
    from shelfscan.evaluation.evaluate import Truth
    from shelfscan.io.tum_rgbd import is_tum_folder
    from shelfscan.run import run_recording

    tum = is_tum_folder(args.bag)
    args.approach = args.approach or DEFAULT_APPROACH["tum" if tum else "bag"]
    params = _approach_params(args)
    options = _replay_options(args)
    compartments = None
    if not tum:
        if args.compartments is None:
            raise ConfigError("--compartments: required for a bag (only a TUM RGB-D folder does without)")
        compartments = load_compartments(args.compartments)
    truth = Truth.load(args.truth) if args.truth else None
    bar = FrameProgress(f"reconstruct ({args.approach})")
    observers = [bar]
    if args.rerun:
        from shelfscan.viz import RerunLog

        observers.append(RerunLog(args.rerun, truth))
    try:
        run = run_recording(
            args.bag,
            approach=args.approach,
            params=params,
            compartments=compartments,
            options=options,
            out_dir=args.out,
            tum_options=TumOptions(
                intrinsics=_intrinsics(args.intrinsics),
                **({} if args.volume_size is None else {"volume_size_m": args.volume_size}),
            ),
            truth=truth,
            observe=lambda *seen: [observer(*seen) for observer in observers],
        )
    finally:
        bar.close()
    if args.rerun:
        observers[-1].finish(run.replay.aggregator, run.projections)
    rows = []
    for frame_id, s in run.summaries.items():
        frames = s["frames"]
        rows.append(
            {
                "compartment": frame_id,
                "integrated": frames["integrated"],
                "read": frames["read"],
                "skipped": sum(frames["skipped"].values()),
                "why": ", ".join(f"{k}={v}" for k, v in frames["skipped"].items()) or "-",
                "ms/frame": s["timings_ms"]["integrate"].get("median", float("nan")),
            }
        )
    print_table(rows, ["compartment", "integrated", "read", "skipped", "why", "ms/frame"])
    for frame_id, m in run.scores.items():
        print(
            f"{frame_id}: true ATE {1e3 * m['ate_true_m']:.1f} mm, mismatch {100 * m['mismatch_analytic']:.1f} %, "
            f"pick success {100 * m['pick_success']:.0f} % (metrics.json)"
        )
    print(f"outputs in {args.out}" + (f"; Rerun recording {args.rerun} (rerun {args.rerun})" if args.rerun else ""))
    if run.error is not None:
        raise run.error  # outputs above hold everything read before the damage
    return 0


def cmd_evaluate(args) -> int:
    from shelfscan.evaluation.evaluate import evaluate_run

    results = evaluate_run(args.run_dir, args.recording, args.reference)
    rows = [{"compartment": k, **v} for k, v in results.items()]
    columns = [
        "compartment",
        "frames_integrated",
        "ate_thesis_m",
        "ate_true_m",
        "mismatch_analytic",
        "within_voxel_analytic_interior",
        "travel_estimated_m",
        "travel_true_m",
        "box_recall",
        "pick_success",
    ]
    if args.reference:
        columns.append("mismatch_reference")
    print_table(rows, columns)
    return 0


def cmd_detect(args) -> int:
    from shelfscan.config import DetectParams
    from shelfscan.run import detect_run

    values = {}
    if args.params:
        values = load_yaml(args.params)
    found = detect_run(args.run_dir, make_params(DetectParams, values, str(args.params or "detector parameters")))
    rows = [
        {"compartment": frame_id, "box": n, **face.to_json()}
        for frame_id, faces in found.items()
        for n, face in enumerate(faces)
    ]
    print_table(rows, ["compartment", "box", "x_min_m", "x_max_m", "z_min_m", "z_max_m", "distance_m", "confidence"])
    print(
        f"{sum(len(f) for f in found.values())} boxes in {len(found)} compartment(s); "
        "boxes.json beside each projection.npy"
    )
    return 0


def cmd_sweep(args) -> int:
    from shelfscan.sweep.runner import run_sweep
    from shelfscan.sweep.store import Store

    if args.scheduler and args.dask_local:
        raise ConfigError("--scheduler and --dask-local: give one of them")
    for option, value in (("--workers", args.workers), ("--dask-local", args.dask_local)):
        if value is not None and not 1 <= value <= 1024:
            raise ConfigError(f"{option}: must be in [1, 1024], got {value}")
    if args.scheduler and not re.fullmatch(r"(tcp|tls|inproc|ucx)://[^\s:/]+(:\d{1,5})?", args.scheduler):
        raise ConfigError(f"--scheduler {args.scheduler!r}: expected an address such as tcp://HOST:PORT")
    if args.export:
        writable_file(args.export, "--export")
    result = run_sweep(
        args.dataset_dir, args.db, args.grid, workers=args.workers, scheduler=args.scheduler, dask_local=args.dask_local
    )
    print(
        f"{result.planned} runs planned, {result.skipped_done} already in {args.db}, {result.ran} run "
        f"({result.failed} failed) in {result.wall_s:.1f} s"
    )
    if args.export:
        print(f"{Store(args.db).export_csv(args.export)} rows written to {args.export}")
    return 0


def cmd_report(args) -> int:
    from shelfscan.report.build import build_report

    writable_folder(args.out, "--out")
    print(f"report in {build_report(args.db, args.out)}")
    return 0


def cmd_demo(args) -> int:
    from shelfscan.demo import run_demo

    run_demo(Path(args.out_dir))
    return 0


def _ros_version(requested: str) -> str:
    """auto: ROS 2 where rclpy imports (the ROS 2 venv), else ROS 1."""
    if requested != "auto":
        return requested
    import importlib.util

    return "2" if importlib.util.find_spec("rclpy") is not None else "1"


def cmd_node(args) -> int:
    if _ros_version(args.ros) == "2":
        from shelfscan.ros.node2 import run_node2

        return run_node2(args.config, args.ros_args)
    if args.ros_args:
        raise ConfigError("--ros-args is ROS 2's; the ROS 1 node takes name:=value remappings and ~parameters")
    from shelfscan.ros.node import run_node

    return run_node(args.config)


def cmd_play(args) -> int:
    from shelfscan.ros.play import PlayOptions, play

    options = PlayOptions(
        rate=args.rate,
        clock=not args.no_clock,
        wait_subscribers=args.wait_subscribers,
        linger_s=args.linger,
        topics=tuple(args.topics or ()),
        best_effort=args.best_effort,
    )
    played = play(args.bag, options, args.ros_args)
    print(f"played {played} messages of {args.bag}", file=sys.stderr)
    return 0


UNITS = {
    "_m": "m",
    "_deg": "degrees",
    "_px": "pixels",
    "_s": "s",
    "_m_per_s": "m/s",
    "_deg_per_s": "degrees/s",
    "_per_m": "per m travelled",
    "_deg_per_m": "degrees per m travelled",
    "_bytes": "bytes",
}


def params_yaml(name: str) -> str:
    """Every parameter of an approach as YAML, with its default, unit and range as comments:
    what --params loads."""
    import json

    entry = approach(name)
    defaults = params_to_dict(entry.params_type())
    lines = [f"# {name}: {entry.summary}", "# every parameter at its default; edit and load with --params FILE"]
    for field in dataclasses.fields(entry.params_type):
        notes = []
        unit = next(
            (u for suffix, u in sorted(UNITS.items(), key=lambda kv: -len(kv[0])) if field.name.endswith(suffix)), None
        )
        if unit:
            notes.append(unit)
        interval = entry.params_type.RANGES.get(field.name)
        if interval:
            notes.append(f"range {interval}")
        if isinstance(getattr(entry.params_type(), field.name), enum.Enum):
            notes.append("one of " + ", ".join(m.value for m in type(getattr(entry.params_type(), field.name))))
        comment = f"  # {'; '.join(notes)}" if notes else ""
        lines.append(f"{field.name}: {json.dumps(defaults[field.name])}{comment}")
    return "\n".join(lines) + "\n"


def cmd_params(args) -> int:
    print(params_yaml(args.approach), end="")
    return 0


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Every option's default in --help, where it has one and its help does not already say it."""

    def _get_help_string(self, action) -> str:
        text = action.help or ""
        if action.default in (None, False, argparse.SUPPRESS) or "default" in text or "%(default)" in text:
            return text
        return super()._get_help_string(action)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="shelfscan", description=__doc__, formatter_class=_HelpFormatter)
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
    p.add_argument("--intrinsics", help="TUM folders: fx,fy,cx,cy (default: the benchmark's 525,525,319.5,239.5)")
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

    p = sub.add_parser("evaluate", help="score a run against a simulated recording's truth")
    p.add_argument("run_dir", type=Path, help="a reconstruct --out folder")
    p.add_argument("--recording", type=Path, required=True, help="the recording's NAME.yaml (written by simulate)")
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


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    # ROS 2's own arguments follow --ros-args; rosrun/roslaunch append remappings (name:=value,
    # __name:=...) that are ROS 1's, not ours
    ros_args = argv[argv.index("--ros-args") :] if "--ros-args" in argv else []
    argv = argv[: len(argv) - len(ros_args)]
    args = build_parser().parse_args([a for a in argv if ":=" not in a])
    args.ros_args = ros_args
    try:
        return args.func(args)
    except ShelfscanError as err:
        print(f"shelfscan: error: {err}", file=sys.stderr)
        return EXIT_INPUT
    except KeyboardInterrupt:
        print("shelfscan: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
