"""Two commits' per-frame cost, measured alternately in one run (this machine's speed wanders by
+-15 % between runs, so only ratios measured side by side count).

    python bench/ab_commits.py BASE [HEAD] [--rounds 3] [--approach kinfu|fused] [--voxel-size 0.004]

Checks each commit out into a git worktree under --work (the working tree itself for HEAD when it is
not given), then runs `bench/kinfu_breakdown.py` of the newer commit (the same harness for both) with
PYTHONPATH pointing at each commit's src/, BASE and HEAD in turn, --rounds times; prints each run's
median ms a frame and per-kernel means, then the medians over the rounds and HEAD/BASE ratios.
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
LINE = re.compile(r"^\s+(\w+)\s+([\d.]+) ms per frame")
TOTAL = re.compile(r"median total ([\d.]+) ms per frame")


def worktree(rev: str, work: Path) -> Path:
    sha = subprocess.run(["git", "rev-parse", rev], cwd=ROOT, capture_output=True, text=True, check=True).stdout
    folder = work / f"ab-{sha.strip()[:10]}"
    if not folder.exists():
        subprocess.run(["git", "worktree", "add", "-f", "--detach", str(folder), rev], cwd=ROOT, check=True)
    return folder


def measure(src: Path, args: list[str]) -> dict[str, float]:
    env = {**os.environ, "PYTHONPATH": str(src)}
    cmd = [sys.executable, str(ROOT / "bench" / "kinfu_breakdown.py"), *args]
    out = subprocess.run(cmd, env=env, capture_output=True, text=True, check=True).stdout
    found = {m.group(1): float(m.group(2)) for m in map(LINE.match, out.splitlines()) if m}
    found["total"] = float(TOTAL.search(out).group(1))
    return found


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("base")
    parser.add_argument("head", nargs="?", help="default: the working tree")
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--approach", choices=("kinfu", "fused"), default="kinfu")
    parser.add_argument("--voxel-size", type=float, default=0.004)
    parser.add_argument("--work", type=Path, default=Path(tempfile.gettempdir()))
    args = parser.parse_args()
    sides = {"base": worktree(args.base, args.work) / "src", "head": ROOT / "src"}
    if args.head:
        sides["head"] = worktree(args.head, args.work) / "src"
    bench_args = ["--approach", args.approach, "--voxel-size", str(args.voxel_size)]
    runs = {side: [] for side in sides}
    for n in range(args.rounds):
        for side, src in sides.items():
            runs[side].append(measure(src, bench_args))
            print(f"round {n + 1} {side}: {runs[side][-1]['total']:.1f} ms a frame", file=sys.stderr)
    names = list(runs["head"][0])
    what = f"{args.approach}, {args.voxel_size * 1e3:g} mm, {args.rounds} alternating rounds"
    print(f"{what}; median over rounds, ms a frame")
    print(f"| stage | {args.base} | {args.head or 'working tree'} | ratio |")
    print("|---|---:|---:|---:|")
    for name in ["total", *[n for n in names if n != "total"]]:
        a = statistics.median(r.get(name, float("nan")) for r in runs["base"])
        b = statistics.median(r.get(name, float("nan")) for r in runs["head"])
        print(f"| {name} | {a:.2f} | {b:.2f} | {b / a:.2f} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
