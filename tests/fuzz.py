"""The fuzz suite (issue #17): seeded, bounded mutants of the smoke recordings, each run through
`shelfscan reconstruct` as a user would. Every case must exit 0 or 2 with at most 3 stderr lines,
no traceback, no signal, within 60 s; a damaged bag that exits 2 after reading images writes its
outputs with summary.json's error set.

    python tests/fuzz.py [--byte N] [--semantic] [--seed S] [--out bench/results/fuzz.md]

Byte-level mutants (ROS 1, mcap and sqlite3 bags): truncations, bit flips in the header, the index
and the data, zeroed and duplicated stretches. Semantic cases: NaN, inf, zero, huge and negative
values in the numeric fields of Image, CameraInfo and TransformStamped, stamps going backwards,
images before any tf. A sample runs in `make test` (tests/test_fuzz_sample.py), all of it in
`make fuzz`.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).parent))
import bagedit  # noqa: E402

from conftest import message_lines  # noqa: E402

NAME = "realistic_left_2-boxes"
FORMATS = ("ros1", "ros2", "ros2-sqlite3")
TIME_LIMIT_S = 60


@dataclass
class Outcome:
    case: str
    returncode: int
    seconds: float
    stderr_lines: int
    problem: str | None  # why the case breaks a promise; None: it keeps them


def recordings(work: Path) -> dict[str, tuple[Path, Path]]:
    """The smoke recording in each bag format: format -> (bag file or folder, its YAML)."""
    from shelfscan.sim.datasets import simulate_dataset

    out = {}
    for fmt in FORMATS:
        folder = work / fmt
        if not (folder / f"{NAME}.yaml").exists():
            simulate_dataset(folder, "smoke", fmt=fmt, only=[NAME])
        bag = folder / (f"{NAME}.bag" if fmt == "ros1" else NAME)
        out[fmt] = (bag, folder / f"{NAME}.yaml")
    return out


def _data_file(bag: Path) -> Path:
    """The file holding a bag's bytes: the .bag itself, or the .mcap/.db3 inside a ROS 2 folder."""
    if bag.is_file():
        return bag
    return next(p for p in sorted(bag.iterdir()) if p.suffix in (".mcap", ".db3"))


def byte_mutants(work: Path, count: int, seed: int) -> list[tuple[str, Path, Path]]:
    """count mutants spread over the formats and kinds: (name, bag, yaml)."""
    rng = random.Random(seed)
    sources = recordings(work)
    kinds = ("truncate", "flip_header", "flip_index", "flip_data", "zero_chunk", "duplicate_chunk")
    cases = []
    for n in range(count):
        fmt, kind = FORMATS[n % len(FORMATS)], kinds[(n // len(FORMATS)) % len(kinds)]
        bag, yaml_path = sources[fmt]
        target = work / "mutants" / f"{n:04d}-{fmt}-{kind}"
        if target.exists():
            subprocess.run(["rm", "-rf", str(target)], check=True)
        target.mkdir(parents=True)
        copy = target / bag.name
        if bag.is_dir():
            subprocess.run(["cp", "-r", str(bag), str(copy)], check=True)
        else:
            copy.write_bytes(bag.read_bytes())
        data_file = _data_file(copy)
        data = bytearray(data_file.read_bytes())
        size = len(data)
        if kind == "truncate":
            data = data[: rng.randrange(16, size)]
        elif kind == "flip_header":
            for _ in range(rng.randint(1, 8)):
                data[rng.randrange(0, min(4096, size))] ^= 1 << rng.randrange(8)
        elif kind == "flip_index":  # the summary/index sits at the end of every format
            for _ in range(rng.randint(1, 16)):
                data[rng.randrange(max(0, size - 8192), size)] ^= 1 << rng.randrange(8)
        elif kind == "flip_data":
            for _ in range(rng.randint(1, 64)):
                data[rng.randrange(4096, max(4097, size - 8192))] ^= 1 << rng.randrange(8)
        elif kind == "zero_chunk":
            start = rng.randrange(0, size)
            length = rng.choice((512, 4096, 65536))
            data[start : start + length] = bytes(len(data[start : start + length]))
        else:
            start = rng.randrange(0, size)
            piece = data[start : start + rng.choice((512, 4096, 65536))]
            at = rng.randrange(0, size)
            data[at:at] = piece
        data_file.write_bytes(bytes(data))
        cases.append((f"{fmt}-{kind}-{n:04d}", copy, yaml_path))
    return cases


def _tf_edit(field: str, value: float):
    def edit(topic, n, msg):
        if topic == "/tf" and n % 7 == 3:
            translation = (value, 0.0, 0.0) if field == "translation" else None
            rotation = (
                (value, 0.0, 0.0, 1.0)
                if field == "rotation_x"
                else (0.0, 0.0, 0.0, value)
                if field == "rotation_w"
                else None
            )
            return bagedit.with_transform(msg, 0, translation=translation, rotation=rotation)
        return msg

    return edit


def _static_edit(value: float):
    def edit(topic, n, msg):
        return bagedit.with_transform(msg, 0, translation=(0.0, value, 0.0)) if topic == "/tf_static" else msg

    return edit


def _image_edit(field: str, value):
    def edit(topic, n, msg):
        if topic == "/image_rect" and n % 5 == 2:
            if field == "data":
                data = np.frombuffer(bytes(msg.data), np.uint16).astype(np.float64)
                with np.errstate(invalid="ignore", over="ignore"):
                    data = np.nan_to_num(data * value, nan=0.0, posinf=65535, neginf=0).clip(0, 65535)
                return bagedit.replace(msg, data=data.astype(np.uint16).view(np.uint8))
            return bagedit.replace(msg, **{field: value})
        return msg

    return edit


def _info_edit(field: str, value):
    def edit(topic, n, msg):
        if topic == "/camera_info" and n % 6 == 1:
            if field in ("K", "P"):
                matrix = np.array(getattr(msg, field), float)
                matrix[0] = value
                return bagedit.replace(msg, **{field: matrix})
            return bagedit.replace(msg, **{field: value})
        return msg

    return edit


def _shifted(header, shift_s: float):
    stamp = header.stamp
    return bagedit.replace(header, stamp=bagedit.replace(stamp, sec=max(0, int(stamp.sec + shift_s))))


def _stamp_edit(topic_name: str, shift_s: float):
    def edit(topic, n, msg):
        if topic != topic_name or n % 4 != 1:
            return msg
        if hasattr(msg, "transforms"):
            return bagedit.replace(
                msg, transforms=[bagedit.replace(t, header=_shifted(t.header, shift_s)) for t in msg.transforms]
            )
        return bagedit.replace(msg, header=_shifted(msg.header, shift_s))

    return edit


def semantic_cases(work: Path) -> list[tuple[str, Path, Path, str]]:
    """(name, bag, yaml, approach) for bags with bad values inside valid messages (ROS 1)."""
    bag, yaml_path = recordings(work)["ros1"]
    values = {
        "nan": float("nan"),
        "inf": float("inf"),
        "-inf": float("-inf"),
        "zero": 0.0,
        "huge": 1e300,
        "negative": -5.0,
    }
    edits = {}
    for label, value in values.items():
        edits[f"tf-translation-{label}"] = _tf_edit("translation", value)
        edits[f"tf-rotation-x-{label}"] = _tf_edit("rotation_x", value)
        edits[f"tf-rotation-w-{label}"] = _tf_edit("rotation_w", value)
        edits[f"tf-static-{label}"] = _static_edit(value)
        edits[f"info-K-{label}"] = _info_edit("K", value)
        edits[f"info-P-{label}"] = _info_edit("P", value)
        edits[f"image-depth-x-{label}"] = _image_edit("data", value)
    for label, value in {"zero": 0, "huge": 2**31 - 1, "small": 3}.items():
        edits[f"image-width-{label}"] = _image_edit("width", value)
        edits[f"image-height-{label}"] = _image_edit("height", value)
        edits[f"image-step-{label}"] = _image_edit("step", value)
        edits[f"info-width-{label}"] = _info_edit("width", value)
    edits["image-encoding-rgb8"] = _image_edit("encoding", "rgb8")
    edits["image-encoding-empty"] = _image_edit("encoding", "")
    edits["image-stamps-backwards"] = _stamp_edit("/image_rect", -3.0)
    edits["tf-stamps-backwards"] = _stamp_edit("/tf", -2.0)
    edits["info-stamps-forwards"] = _stamp_edit("/camera_info", 100.0)
    edits["images-before-tf"] = _stamp_edit("/image_rect", -600.0)
    edits["no-camera-info"] = lambda topic, n, msg: None if topic == "/camera_info" else msg
    edits["no-tf"] = lambda topic, n, msg: None if topic == "/tf" else msg
    cases = []
    approaches = ("assisted", "kinfu", "fused")
    for n, (label, edit) in enumerate(sorted(edits.items())):
        target = work / "semantic" / f"{label}.bag"
        target.parent.mkdir(parents=True, exist_ok=True)
        if not target.exists():
            bagedit.rewrite(bag, target, edit)
        cases.append((label, target, yaml_path, approaches[n % len(approaches)]))
    return cases


def run_case(name: str, bag: Path, yaml_path: Path, approach: str, out: Path) -> Outcome:
    exe = Path(sys.executable).with_name("shelfscan")
    start = time.perf_counter()
    try:
        proc = subprocess.run(
            [
                str(exe),
                "reconstruct",
                str(bag),
                "--compartments",
                str(yaml_path),
                "--approach",
                approach,
                "--voxel-size",
                "0.01",
                "--out",
                str(out),
            ],
            capture_output=True,
            text=True,
            timeout=TIME_LIMIT_S,
        )
    except subprocess.TimeoutExpired:
        return Outcome(name, -1, time.perf_counter() - start, 0, f"ran over {TIME_LIMIT_S} s")
    seconds = time.perf_counter() - start
    lines = message_lines(proc.stderr)
    problem = None
    if proc.returncode < 0:
        problem = f"killed by signal {signal.Signals(-proc.returncode).name}"
    elif proc.returncode not in (0, 2):
        problem = f"exit code {proc.returncode}"
    elif "Traceback" in proc.stderr:
        problem = "traceback"
    elif len(lines) > 3:
        problem = f"{len(lines)} stderr lines"
    elif proc.returncode == 2 and (out / "shelf_1_c2" / "summary.json").exists():
        summary = json.loads((out / "shelf_1_c2" / "summary.json").read_text())
        if not summary.get("error"):
            problem = "exit 2 but summary.json says no error"
    elif proc.returncode == 0 and (out / "shelf_1_c2" / "summary.json").exists():
        summary = json.loads((out / "shelf_1_c2" / "summary.json").read_text())
        if summary["frames"]["integrated"] == 0:
            problem = "exit 0 with nothing integrated"
    return Outcome(name, proc.returncode, seconds, len(lines), problem)


def run_suite(work: Path, byte_count: int, semantic: bool, seed: int, sample: int | None = None) -> list[Outcome]:
    cases = [(name, bag, yaml_path, "assisted") for name, bag, yaml_path in byte_mutants(work, byte_count, seed)]
    if semantic:
        cases += semantic_cases(work)
    if sample is not None:
        cases = random.Random(seed).sample(cases, min(sample, len(cases)))
    return [run_case(name, bag, yaml_path, approach, work / "out" / name) for name, bag, yaml_path, approach in cases]


def table(outcomes: list[Outcome], seed: int) -> str:
    exits = {}
    for o in outcomes:
        exits[o.returncode] = exits.get(o.returncode, 0) + 1
    worst = max(outcomes, key=lambda o: o.seconds)
    broken = [o for o in outcomes if o.problem]
    lines = [
        f"Fuzz suite, seed {seed}: {len(outcomes)} cases "
        f"({sum(1 for o in outcomes if not o.case[0].isalpha() or o.case.startswith(FORMATS))} byte-level, "
        f"{sum(1 for o in outcomes if not o.case.startswith(FORMATS))} semantic)",
        "",
        "| cases | exit 0 | exit 2 | other | worst time | promises broken |",
        "|---:|---:|---:|---:|---|---:|",
        f"| {len(outcomes)} | {exits.get(0, 0)} | {exits.get(2, 0)} | "
        f"{len(outcomes) - exits.get(0, 0) - exits.get(2, 0)} | {worst.seconds:.1f} s ({worst.case}) | "
        f"{len(broken)} |",
    ]
    lines += [f"- {o.case}: {o.problem}" for o in broken]
    return "\n".join(lines)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--byte", type=int, default=300, help="byte-level mutants (default 300)")
    parser.add_argument("--no-semantic", action="store_true")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-fuzz")
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    os.environ.setdefault("NUMBA_NUM_THREADS", "1")
    outcomes = run_suite(args.work, args.byte, not args.no_semantic, args.seed)
    text = table(outcomes, args.seed)
    print(text)
    if args.out:
        args.out.write_text(f"Machine: 2-core x86_64 dev machine, `make fuzz`.\n\n{text}\n")
    return 1 if any(o.problem for o in outcomes) else 0


if __name__ == "__main__":
    sys.exit(main())
