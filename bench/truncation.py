"""Recordings cut short: each smoke bag (ROS 1, mcap, sqlite3) cut at 5, 10, ... 95 % of its length
and reconstructed (Assisted) as a user would. Prints per format how many cuts wrote outputs, the
exit codes, tracebacks, and the images read at each cut; writes bench/results/truncation.md.

    python bench/truncation.py [--work DIR]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

FORMATS = ("ros1", "ros2", "ros2-sqlite3")
SHARES = [i / 20 for i in range(1, 20)]


def main() -> int:
    from shelfscan.sim.datasets import DATASETS, simulate_recording

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()) / "shelfscan-truncation")
    work = parser.parse_args().work
    shelfscan = str(Path(sys.executable).with_name("shelfscan"))
    lines = [
        "Smoke bags (realistic_left_2-boxes, 49 images) cut at 5 ... 95 % of their length, `shelfscan reconstruct "
        "--approach assisted` (`python bench/truncation.py`). Images read at each cut:",
        "",
        "| format | cuts | wrote outputs | exit codes | tracebacks | images read, cut at 5, 10, ... 95 % |",
        "|---|---:|---:|---|---:|---|",
    ]
    for fmt in FORMATS:
        yaml_path = simulate_recording(work / fmt, DATASETS["smoke"], "realistic", "left", "2-boxes", fmt=fmt)
        source = work / fmt / (yaml_path.stem + ".bag" if fmt == "ros1" else yaml_path.stem)
        rows = []
        for share in SHARES:
            case = work / "case"
            shutil.rmtree(case, ignore_errors=True)
            if fmt == "ros1":
                case.mkdir()
                bag = storage = case / source.name
                shutil.copy(source, storage)
            else:
                shutil.copytree(source, case)
                bag = case
                (storage,) = [p for p in case.iterdir() if p.suffix in (".mcap", ".db3")]
            data = storage.read_bytes()
            storage.write_bytes(data[: int(share * len(data))])
            out = work / "out"
            shutil.rmtree(out, ignore_errors=True)
            command = [shelfscan, "reconstruct", str(bag), "--compartments", str(yaml_path), "--approach", "assisted"]
            proc = subprocess.run([*command, "--out", str(out)], capture_output=True, text=True)
            summary = out / "shelf_1_c2" / "summary.json"
            read = json.loads(summary.read_text())["frames"]["read"] if summary.exists() else 0
            rows.append((proc.returncode, read, "Traceback" in proc.stderr))
            print(f"{fmt} {share:.2f}: exit {proc.returncode}, {read} images read", file=sys.stderr)
        lines.append(
            f"| {fmt} | {len(rows)} | {sum(r[1] > 0 for r in rows)} | {sorted({r[0] for r in rows})} | "
            f"{sum(r[2] for r in rows)} | {', '.join(str(r[1]) for r in rows)} |"
        )
    text = "\n".join(lines)
    print(text)
    (Path(__file__).parent / "results" / "truncation.md").write_text(text + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
