"""The sweep: grid sizes, resume after a real kill -9, Dask equals the local pool, failed runs stored."""

import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

import shelfscan
from shelfscan.errors import ConfigError
from shelfscan.sim.datasets import DATASETS, recording_name
from shelfscan.sweep.grid import GRIDS, expand
from shelfscan.sweep.runner import run_sweep
from shelfscan.sweep.store import Store

ASSISTED_GRID = "downsample: [1, 2]\napproaches:\n  assisted: {voxel_size_m: [0.01, 0.02]}\n"
SAME = (
    "key",
    "recording",
    "approach",
    "downsample",
    "status",
    "error",
    "params_json",
    "ate_thesis_m",
    "ate_true_m",
    "mismatch_reference",
    "mismatch_analytic",
    "travel_estimated_m",
    "frames_integrated",
)


def test_thesis_grid_has_the_thesis_run_counts():
    names = [recording_name(*r) for r in DATASETS["thesis"].recordings]
    runs = expand(GRIDS["thesis"], names)
    counts = {a: sum(r.approach == a for r in runs) for a in ("assisted", "kinfu")}
    assert counts == {"assisted": 448, "kinfu": 1792}
    assert len({r.key for r in runs}) == len(runs)
    # the thesis's maps are quantised to whole voxels, as eq. 2.13 (the comparison with the thesis)
    assert all(dict(r.params)["front_map"] == "quantised" for r in runs)
    # the report's grid: the thesis grid as it is, plus Fused on its voxel and downsampling axes
    both = expand(GRIDS["thesis-fused"], names)
    assert {r.key for r in runs} <= {r.key for r in both}
    fused = [r for r in both if r.approach == "fused"]
    assert len(fused) == 448 and len(both) == len(runs) + 448
    assert {(dict(r.params)["voxel_size_m"], r.downsample) for r in fused} == {
        (dict(r.params)["voxel_size_m"], r.downsample) for r in runs if r.approach == "assisted"
    }


def test_cost_model_ranks_the_longest_first():
    """The cost model (the queue's order within a recording, and the ETA's weights): the 2 mm
    KinectFusion runs on every image first, Assisted every 8th image last; a finer voxel, more images
    or a volumetric approach cost more."""
    from shelfscan.sweep.runner import expected_cost_s

    names = [recording_name(*r) for r in DATASETS["thesis"].recordings]
    specs = sorted(expand(GRIDS["thesis"], names), key=expected_cost_s, reverse=True)
    first, last = specs[0], specs[-1]
    assert first.approach == "kinfu" and dict(first.params)["voxel_size_m"] == 0.002 and first.downsample == 1
    assert last.approach == "assisted" and last.downsample == 8
    by = {(s.approach, dict(s.params)["voxel_size_m"], s.downsample): expected_cost_s(s) for s in specs}
    for voxel in (0.002, 0.003, 0.004, 0.005):
        assert by[("kinfu", voxel, 1)] > by[("kinfu", voxel, 2)] > by[("assisted", voxel, 1)]
    assert by[("kinfu", 0.002, 4)] > by[("kinfu", 0.003, 4)] > by[("kinfu", 0.005, 4)]


def test_queue_takes_a_recording_at_a_time_longest_first():
    """Each recording's runs in a row (its worker replays them from memory), longest first within it."""
    from shelfscan.sweep.runner import expected_cost_s, queue_order

    names = [recording_name(*r) for r in DATASETS["thesis"].recordings]
    specs = expand(GRIDS["thesis"], names)
    queue = queue_order(list(reversed(specs)))
    assert sorted(s.key for s in queue) == sorted(s.key for s in specs)
    order = [s.recording for s in queue]
    blocks = [name for n, name in enumerate(order) if n == 0 or order[n - 1] != name]
    assert sorted(blocks) == sorted(names)  # one contiguous block per recording
    for name in names:
        costs = [expected_cost_s(s) for s in queue if s.recording == name]
        assert costs == sorted(costs, reverse=True) and len(costs) == 80


def test_code_version_follows_the_sources(tmp_path):
    """Store keys carry the code version: a change to any source gives new keys, so a re-run sweep
    runs again rather than keep rows that other code made."""
    package = Path(shelfscan.__file__).parent
    copy = tmp_path / "shelfscan"
    shutil.copytree(package, copy, ignore=shutil.ignore_patterns("__pycache__"))
    digest = shelfscan.source_digest(copy)
    assert shelfscan.code_version() == f"{shelfscan.__version__}+{digest}"
    kernel = copy / "recon" / "tsdf" / "integrate.py"
    kernel.write_text(kernel.read_text() + "\n# one more comment\n")
    assert shelfscan.source_digest(copy) != digest


def test_grid_errors_name_the_problem():
    with pytest.raises(ConfigError, match="unknown 'magic'"):
        expand({"approaches": {"magic": {}}}, ["a"])
    with pytest.raises(ConfigError, match="voxel_size_m"):
        expand({"approaches": {"assisted": {"voxel_size_m": [-1]}}}, ["a"])
    with pytest.raises(ConfigError, match="'nope' is not in the dataset"):
        expand({"recordings": ["nope"], "approaches": {"assisted": {}}}, ["a"])


def test_drift_axis_expands_like_any_other_and_keeps_undrifted_keys():
    names = [recording_name(*r) for r in DATASETS["thesis"].recordings]
    runs = expand(GRIDS["drift"], names)
    assert len(runs) == 3 * 3 * 5 and len({r.key for r in runs}) == len(runs)
    undrifted = [r for r in runs if r.tf_drift_z_m_per_s == 0.0]
    assert len(undrifted) == 9
    # a grid without the axis plans the same zero-drift runs under the same keys (nothing re-runs)
    plain = {k: v for k, v in GRIDS["drift"].items() if k != "tf_drift_z_m_per_s"}
    assert {r.key for r in expand(plain, names)} == {r.key for r in undrifted}
    with pytest.raises(ConfigError, match="tf_drift_z_m_per_s"):
        expand({"tf_drift_z_m_per_s": [float("nan")], "approaches": {"assisted": {}}}, ["a"])


def test_tf_drift_raises_the_assisted_trajectory_by_rate_times_time(smoke_dir):
    from shelfscan.compartment import load_compartments
    from shelfscan.config import AssistedParams, ReplayOptions
    from shelfscan.replay import replay

    name = recording_name("realistic", "left", "2-boxes")
    compartments = load_compartments(smoke_dir / f"{name}.yaml")
    rate = 0.02
    trajectories = []
    for drift in (0.0, rate):
        result = replay(
            smoke_dir / f"{name}.bag",
            compartments,
            "assisted",
            AssistedParams(voxel_size_m=0.01),
            ReplayOptions(tf_drift_z_m_per_s=drift),
        )
        trajectories.append(next(iter(result.aggregator.states.values())).trajectory())
    (stamps, plain), (stamps_drifted, drifted) = trajectories
    assert (stamps == stamps_drifted).all() and len(stamps) > 10
    expected = rate * (stamps - stamps[0]) * 1e-9
    assert abs(drifted[:, 2, 3] - plain[:, 2, 3] - expected).max() < 1e-9
    assert abs(drifted[:, :2, :] - plain[:, :2, :]).max() < 1e-12  # nothing but z moves
    assert expected[-1] > 0.01


def _rows(db):
    return {r["key"]: r for r in Store(db).rows()}


def test_dask_local_cluster_equals_local_pool(smoke_dir, tmp_path):
    grid = tmp_path / "grid.yaml"
    grid.write_text(ASSISTED_GRID)
    local = run_sweep(smoke_dir, tmp_path / "local.sqlite", grid, workers=2, progress=False)
    dask = run_sweep(smoke_dir, tmp_path / "dask.sqlite", grid, dask_local=2, progress=False)
    assert local.ran == dask.ran == 16 and local.failed == dask.failed == 0
    a, b = _rows(tmp_path / "local.sqlite"), _rows(tmp_path / "dask.sqlite")
    assert a.keys() == b.keys()
    for key in a:
        assert {c: a[key][c] for c in SAME} == {c: b[key][c] for c in SAME}
    again = run_sweep(smoke_dir, tmp_path / "local.sqlite", grid, workers=2, progress=False)
    assert again.ran == 0 and again.skipped_done == 16


def test_resume_after_kill_9_loses_nothing_and_duplicates_nothing(smoke_dir, tmp_path):
    db = tmp_path / "results.sqlite"
    exe = Path(sys.executable).with_name("shelfscan")
    cmd = [str(exe), "sweep", str(smoke_dir), "--db", str(db), "--grid", "smoke", "--workers", "1"]
    proc = subprocess.Popen(cmd, start_new_session=True, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline = time.monotonic() + 120
    while True:  # wait for a few finished runs, then kill the sweep and its worker mid-run
        assert time.monotonic() < deadline and proc.poll() is None, "the sweep ended before it could be killed"
        if db.exists():
            try:
                if sqlite3.connect(db).execute("SELECT COUNT(*) FROM runs").fetchone()[0] >= 3:
                    break
            except sqlite3.OperationalError:
                pass
        time.sleep(0.2)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    before = _rows(db)
    assert 3 <= len(before) < 24
    subprocess.run(cmd, check=True, capture_output=True)
    after = Store(db).rows()
    assert len(after) == 24 and len({r["key"] for r in after}) == 24
    for row in after:  # no half-written row: every one is complete
        assert row["status"] == "ok" and row["ate_true_m"] is not None and row["finished_at"]
    for key, row in before.items():  # the finished runs were kept, not redone
        assert _rows(db)[key]["finished_at"] == row["finished_at"]


def test_a_corrupt_recording_becomes_one_failed_row(smoke_dir, tmp_path):
    data = tmp_path / "data"
    shutil.copytree(smoke_dir, data)
    bag = data / "realistic_left_2-boxes.bag"
    bag.write_bytes(bag.read_bytes()[:100_000])
    grid = tmp_path / "grid.yaml"
    grid.write_text("approaches:\n  assisted: {voxel_size_m: [0.01]}\n")
    result = run_sweep(data, tmp_path / "r.sqlite", grid, workers=2, progress=False)
    assert result.ran == 4 and result.failed == 1
    failed = [r for r in Store(tmp_path / "r.sqlite").rows() if r["status"] == "failed"]
    assert len(failed) == 1 and failed[0]["recording"] == "realistic_left_2-boxes"
    assert "realistic_left_2-boxes.bag" in failed[0]["error"] and "\n" not in failed[0]["error"]


def test_cli_sweep_exports_csv(smoke_dir, tmp_path):
    from conftest import run_cli

    grid = tmp_path / "grid.yaml"
    grid.write_text("approaches:\n  assisted: {voxel_size_m: [0.02]}\n")
    proc = run_cli(
        "sweep", smoke_dir, "--db", tmp_path / "r.sqlite", "--grid", grid, "--export", tmp_path / "r.csv", check_rc=0
    )
    assert "4 run (0 failed)" in proc.stdout
    lines = (tmp_path / "r.csv").read_text().splitlines()
    assert len(lines) == 5 and "param_voxel_size_m" in lines[0]


def test_peak_memory_is_the_runs_own_peak_resident_memory():
    """Each run's peak_memory_mb is the worker's peak RSS since that run started, not since the
    worker started (a worker runs many)."""
    import numpy as np

    from shelfscan.sweep.runner import _peak_rss_mb, _reset_peak_rss

    if not _reset_peak_rss():
        pytest.skip("this kernel cannot reset the peak RSS")
    baseline = _peak_rss_mb()
    block = np.ones(300 * 2**20 // 8)  # 300 MB, touched
    grown = _peak_rss_mb()
    del block
    assert grown > baseline + 250
    _reset_peak_rss()
    assert _peak_rss_mb() < grown - 250


def test_runs_sharing_frames_equal_runs_alone(smoke_dir, tmp_path):
    """KinectFusion runs that differ only in ICP's iteration caps share the frames they track alike
    (run_group): each run's row, trajectory and projection equal the run's alone, for a run that took
    every frame from the first and one that forked within the scan (caps chosen from the first's
    iteration counts: at a frame where one level needs more than at any frame before)."""
    import json

    from shelfscan.sweep.grid import RunSpec
    from shelfscan.sweep.runner import queue_groups, run_group, run_one

    def spec(caps):
        return RunSpec("realistic_left_2-boxes", "kinfu", (("icp_iterations", caps), ("voxel_size_m", 0.01)), 1)

    alone = tmp_path / "alone"
    first = spec((40, 30, 20))
    own = {first.key: run_one(first, str(smoke_dir), str(alone))}
    summary = json.loads(next((alone / first.key).glob("*/summary.json")).read_text())
    tracked = [f["iterations"][::-1] for f in summary["per_frame"] if "iterations" in f]  # fine first
    assert tracked and not any(any(f.get("capped", ())) for f in summary["per_frame"])
    every = tuple(max(column) for column in zip(*tracked))
    fork_at = max(
        (m for m in range(1, len(tracked)) if any(a > max(b) for a, b in zip(tracked[m], zip(*tracked[:m])))),
        default=None,
    )
    assert fork_at is not None, "no frame needs more iterations than every frame before it"
    until = tuple(max(column) for column in zip(*tracked[:fork_at]))
    group = queue_groups([spec(until), first, spec(every)])[0]
    assert [s.params_dict()["icp_iterations"] for s in group] == [(40, 30, 20), every, until]
    shared = tmp_path / "shared"
    rows = run_group(group, str(smoke_dir), str(shared))
    for run, row in zip(group, rows):
        if run.key not in own:
            own[run.key] = run_one(run, str(smoke_dir), str(alone))
        assert row["status"] == own[run.key]["status"] == "ok"
        columns = [c for c in SAME if c != "params_json"] + ["params", "frames_skipped", "travel_true_m"]
        assert {c: row[c] for c in columns} == {c: own[run.key][c] for c in columns}
        for name in ("projection.npy", "trajectory.tum"):
            a, b = (next((root / run.key).glob(f"*/{name}")) for root in (shared, alone))
            assert a.read_bytes() == b.read_bytes(), (run, name)
    frames = rows[0]["frames_integrated"] + rows[0]["frames_skipped"]
    assert [row["frames_shared"] for row in rows[:2]] == [0, frames]
    assert 1 < rows[2]["frames_shared"] < frames
    assert rows[0]["shared_s"] == 0 and 0 < rows[2]["shared_s"] < rows[2]["run_time_s"]
    assert '"shared_prefix"' in next((shared / group[2].key).glob("*/summary.json")).read_text()


def test_progress_counts_runs_and_never_shows_a_negative_eta(smoke_dir, monkeypatch):
    """The log's lines count runs and failures, with an ETA from the second run on, never negative
    (the expected costs, summed in queue order, leave a rounding error below zero that once read
    -1:60), none on the last line; no carriage return in a log."""
    import io

    from shelfscan import progress
    from shelfscan.sweep.runner import SweepProgress, dataset_recordings, queue_groups

    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 0.0)  # a line per run
    todo = expand(GRIDS["smoke"], dataset_recordings(smoke_dir))
    out = io.StringIO()
    bar = SweepProgress(todo, stream=out)
    for n, spec in enumerate(spec for group in queue_groups(todo) for spec in group):
        bar.update({"key": spec.key, "status": "failed" if n == 3 else "ok"})
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == len(todo)
    assert lines[0].startswith(f"sweep: 1/{len(todo)} runs") and lines[0].endswith("0 failed, ETA …")
    assert all("ETA -" not in line and "ETA …" not in line for line in lines[1:])
    assert all(line.endswith("ETA 00:00") or "ETA 00:0" not in line for line in lines[1:-1])
    assert lines[-1].startswith(f"sweep: {len(todo)}/{len(todo)} runs") and lines[-1].endswith("1 failed")
