"""Whether two sweep stores hold the same scores, run for run: what "behaviour unchanged" means for
a change that should not move any result.

    python bench/compare_stores.py BEFORE.sqlite AFTER.sqlite [--out bench/results/NAME.md]

Runs are matched by recording, approach, parameters, downsampling and tf drift (not by key: keys
carry the code version). Prints how many runs have every score identical, and for the others the
largest relative difference per score.
"""

from __future__ import annotations

import argparse
import math
import sys
from pathlib import Path

from shelfscan.sweep.store import SCORES, Store

# the scores a run is judged by, and what says how it ran
COMPARED = (*SCORES, "frames_skipped", "frames_shared", "status")


def _identity(row: dict) -> tuple:
    return (
        row["recording"],
        row["approach"],
        row["params_json"],
        row["downsample"],
        float(row.get("tf_drift_z_m_per_s") or 0.0),
    )


def _relative(a, b) -> float:
    if a == b or (isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b)):
        return 0.0
    if not isinstance(a, (int, float)) or not isinstance(b, (int, float)) or a is None or b is None:
        return math.inf
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def compare(before: Path, after: Path) -> list[str]:
    old = {_identity(r): r for r in Store(before).rows()}
    new = {_identity(r): r for r in Store(after).rows()}
    common = sorted(set(old) & set(new))
    identical, worst, differing = 0, {}, []
    for key in common:
        diffs = {s: _relative(old[key].get(s), new[key].get(s)) for s in COMPARED}
        if not any(diffs.values()):
            identical += 1
            continue
        differing.append((key, diffs))
        for score, d in diffs.items():
            worst[score] = max(worst.get(score, 0.0), d)
    lines = [
        f"{before} -> {after}: {len(common)} runs in both ({len(old) - len(common)} only before, "
        f"{len(new) - len(common)} only after); {identical} with every score identical, "
        f"{len(differing)} differing"
    ]
    for score, d in sorted(worst.items()):
        if d:
            lines.append(f"  {score}: largest relative difference {d:.3g}")
    for key, diffs in differing[:20]:
        moved = ", ".join(f"{s} {d:.2g}" for s, d in diffs.items() if d)
        lines.append(f"  {key[0]} {key[1]} downsample {key[3]} {key[2]}: {moved}")
    return lines


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("before", type=Path)
    parser.add_argument("after", type=Path)
    parser.add_argument("--out", type=Path)
    args = parser.parse_args()
    lines = compare(args.before, args.after)
    print("\n".join(lines))
    if args.out:
        args.out.write_text("\n".join(lines) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
