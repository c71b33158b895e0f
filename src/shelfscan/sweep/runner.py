"""Running a grid: a local process pool by default, or Dask distributed. The client alone writes the store.

Workers get a group of RunSpecs (queue_groups: runs that differ only in an approach's bounded
parameters, else one run) and the dataset's path (which they must see), reconstruct, score and
write each run's artefacts, and return a row per run; a run that fails returns its error instead.
Kernels run single-threaded inside a worker, one worker per core.
"""

from __future__ import annotations

import collections
import functools
import os
import resource
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from concurrent.futures.process import BrokenProcessPool
from dataclasses import dataclass
from multiprocessing import get_context
from pathlib import Path

import numpy as np

from shelfscan import code_version
from shelfscan.errors import ConfigError
from shelfscan.files import load_yaml
from shelfscan.progress import Progress
from shelfscan.sweep.grid import RunSpec, expand, load_grid
from shelfscan.sweep.store import SCORES, Store
from shelfscan.sweep.worker import init_pool_worker, init_worker


def dataset_recordings(dataset: Path) -> list[str]:
    """Names of the recordings in a simulated dataset folder (NAME.yaml with a scene)."""
    names = []
    for path in sorted(dataset.glob("*.yaml")):
        text = path.read_text(errors="replace")
        if "localisation_estimates:" in text and "scene:" in text:
            names.append(path.stem)
    if not names:
        raise ConfigError(f"{dataset}: no recordings (NAME.yaml from `shelfscan simulate`) here")
    return names


REFERENCE_FOLDER = "reference"  # in the store's artefacts: the ground-truth projections, shared by its runs
REFERENCE_APPROACH = "assisted"  # thesis §3.4: its ideal projection is the realistic runs' ground truth


def reference_projection(dataset: Path, meta: dict, voxel: float, cache: Path) -> Path | None:
    """The thesis's ground truth (§3.4): the Assisted projection of the ideal recording of the same
    arrangement and direction at the same voxel size; computed once, shared through the cache.
    None when the dataset has no such ideal recording."""
    from shelfscan.compartment import load_compartments
    from shelfscan.config import AssistedParams, UpdateRule
    from shelfscan.run import run_recording

    name = f"ideal_{meta['direction']}_{meta['arrangement']}"
    if not (dataset / f"{name}.yaml").exists():
        return None
    path = cache / f"{name}-{voxel:g}.npy"
    if not path.exists():
        run = run_recording(
            dataset / f"{name}.bag",
            approach=REFERENCE_APPROACH,
            params=AssistedParams(voxel_size_m=voxel, update=UpdateRule.BINARY),  # the thesis's reference
            compartments=load_compartments(dataset / f"{name}.yaml"),
        )
        D = next(iter(run.projections.values()))
        cache.mkdir(parents=True, exist_ok=True)
        tmp = path.with_suffix(f".{os.getpid()}.tmp.npy")
        np.save(tmp, D)
        os.replace(tmp, path)  # two workers may race to make it: either whole file wins
    return path


@functools.cache
def _recordings():
    """This worker process's last recording, in memory for its next runs (the queue takes a
    recording's runs one after another); reference projections bypass it, so they do not evict the
    scan being run."""
    from shelfscan.replay import RecordingCache

    return RecordingCache()


def _reset_peak_rss() -> bool:
    """Start a new peak-RSS interval (Linux: writing 5 to clear_refs resets VmHWM); False if unsupported."""
    try:
        with open("/proc/self/clear_refs", "w") as f:
            f.write("5")
        return True
    except OSError:
        return False


def _peak_rss_mb() -> float:
    """The worker's peak resident memory since the last reset (since it started, where no reset)."""
    try:
        with open("/proc/self/status") as f:
            for line in f:
                if line.startswith("VmHWM:"):
                    return int(line.split()[1]) / 1024
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def run_one(spec: RunSpec, dataset: str, artefacts: str) -> dict:
    """One run, in a worker. Never raises: a failure becomes the row's error."""
    return run_group([spec], dataset, artefacts)[0]


def run_group(specs: list[RunSpec], dataset: str, artefacts: str) -> list[dict]:
    """The runs of one queue_groups group, in a worker, one after another; one row each. The first
    replays the recording and leaves each other run a checkpoint at the first frame that run would
    have taken differently (replay's share_with), from which it goes on: the same rows as running
    each on its own (tested), with the shared frames computed once. Never raises."""
    from shelfscan.replay import can_share

    init_worker()
    leader, *followers = specs
    checkpoints = []

    def share_with(compartments, params):
        others = [spec.make_params() for spec in followers]
        return others if all(can_share(compartments, leader.approach, params, o) for o in others) else ()

    rows = [_run(leader, dataset, artefacts, share_with=share_with, checkpoints=checkpoints)]
    for n, spec in enumerate(followers):
        checkpoint = None
        if checkpoints:
            checkpoint, checkpoints[n] = checkpoints[n], None  # freed once taken: one volume fewer alive
        rows.append(_run(spec, dataset, artefacts, checkpoint=checkpoint))
    return rows


def _run(
    spec: RunSpec, dataset: str, artefacts: str, *, share_with=None, checkpoints: list | None = None, checkpoint=None
) -> dict:
    """One run's row: run_recording (on its own, sharing its frames with share_with(compartments,
    params)'s runs, whose checkpoints it appends to `checkpoints`, or from a checkpoint), its outputs
    and scores. A failure becomes the row's error."""
    from shelfscan.compartment import load_compartments
    from shelfscan.run import OutputOptions, run_recording

    dataset, artefacts = Path(dataset), Path(artefacts)
    row = _spec_row(spec)
    start = time.perf_counter()
    # peak RSS, not tracemalloc: tracing every allocation slows a KinectFusion run
    _reset_peak_rss()
    try:
        meta = load_yaml(dataset / f"{spec.recording}.yaml")
        row.update(mode=meta["mode"], direction=meta["direction"], arrangement=meta["arrangement"])
        params = spec.make_params()
        row["params"] = spec.params_dict()
        compartments = load_compartments(dataset / f"{spec.recording}.yaml")
        reference = reference_projection(dataset, meta, params.voxel_size_m, artefacts / REFERENCE_FOLDER)
        run = run_recording(
            dataset / meta["bag"],
            approach=spec.approach,
            params=params,
            compartments=compartments,
            options=spec.replay_options(),
            out_dir=artefacts / spec.key,
            truth=dataset / f"{spec.recording}.yaml",
            reference=None if reference is None else np.load(reference),
            output=OutputOptions(annotated_png=False, cloud=False, mesh=False, trajectory_png=False),
            cache=_recordings(),
            share_with=share_with(compartments, params) if share_with else (),
            checkpoint=checkpoint,
        )
        if checkpoints is not None:
            checkpoints.extend(run.replay.checkpoints)
        # the frames it took from the group's first run (run_group) and what they cost there
        shared = run.replay.shared
        row["frames_shared"], row["shared_s"] = (shared["frames"], shared["seconds"]) if shared else (0, 0.0)
        summary = next(iter(run.summaries.values()))
        metrics = next(iter(run.scores.values()))
        row.update({k: metrics.get(k) for k in SCORES})
        row["frames_skipped"] = sum(summary["frames"]["skipped"].values())
        row["status"], row["error"] = ("failed", str(run.error)) if run.error else ("ok", None)
    except Exception as err:  # the sweep goes on: the run is stored with its error
        row["status"] = "failed"
        text = str(err).strip().splitlines()
        row["error"] = f"{type(err).__name__}: {text[0] if text else ''}"
    finally:
        row["peak_memory_mb"] = _peak_rss_mb()
        # a run that went on from a checkpoint also counts what its shared frames cost: as on its own
        row["run_time_s"] = time.perf_counter() - start + row.get("shared_s", 0.0)
    return row


@dataclass
class SweepResult:
    planned: int
    skipped_done: int
    ran: int
    failed: int
    wall_s: float


def expected_cost_s(spec: RunSpec) -> float:
    """Rough seconds of one run on one core, by its approach's cost model (Approach.cost; 150-image
    scans). Only orders the queue (queue_order) and weighs the ETA."""
    from shelfscan.recon.approaches import approach

    frames = 150 / spec.downsample
    run_s, run_s_mm2, frame_s, frame_s_mm2 = approach(spec.approach).cost
    voxel_mm = 1e3 * spec.make_params().voxel_size_m  # the grid's value, or the approach's default
    return run_s + run_s_mm2 / voxel_mm**2 + frames * (frame_s + frame_s_mm2 / voxel_mm**2)


class SweepProgress:
    """Runs done / failed and an ETA that weighs each run by its expected cost (a mean over runs
    would read minutes when the long runs, started first, are still going), measured from the first
    run's end: the time before it holds the workers' start and numba's compiling, which no later run
    pays again (counted in, the first ETA read ten times the truth)."""

    def __init__(self, todo: list[RunSpec], stream=None) -> None:
        self.failed = 0
        self._cost = {spec.key: expected_cost_s(spec) for spec in todo}
        self._cost_total = sum(self._cost.values())
        self._cost_done = 0.0
        self._first: tuple[float, float] | None = None  # (elapsed s, cost done) when the first run ended
        self.bar = Progress(
            len(todo), "runs", "sweep", stream=stream, eta=self._eta, postfix=lambda: f"{self.failed} failed"
        )

    def _eta(self, done: int, elapsed: float) -> float | None:
        if self._first is None or self._cost_done <= self._first[1]:
            return None
        rate = (elapsed - self._first[0]) / (self._cost_done - self._first[1])
        # (never below zero: the costs summed in another order leave a rounding error at the end)
        return max(0.0, rate * (self._cost_total - self._cost_done))

    def update(self, row: dict) -> None:
        self.failed += row["status"] != "ok"
        self._cost_done += self._cost.get(row["key"], 0.0)
        if self._first is None:
            self._first = (time.monotonic() - self.bar.start, self._cost_done)
        self.bar.update()

    def close(self) -> None:
        self.bar.close()


def run_sweep(
    dataset: Path | str,
    db: Path | str,
    grid="thesis",
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    dask_local: int | None = None,
    progress: bool = True,
) -> SweepResult:
    dataset = Path(dataset).resolve()
    specs = expand(load_grid(grid), dataset_recordings(dataset))  # a bad grid fails before the store is touched
    store = Store(db)
    lock = store.lock_for_writing()
    try:
        done = store.done_keys()
        todo = [s for s in specs if s.key not in done]
        start = time.monotonic()
        failed = execute(
            todo, dataset, store, workers=workers, scheduler=scheduler, dask_local=dask_local, progress=progress
        )
    finally:
        lock.close()
    return SweepResult(len(specs), len(specs) - len(todo), len(todo), failed, time.monotonic() - start)


def queue_order(todo: list[RunSpec]) -> list[RunSpec]:
    """A recording's runs one after another, longest first, the recordings longest in total first.
    A worker then replays a recording's runs from its RecordingCache, decoding and preprocessing each
    image once instead of once a run (the same rows, in less time: bench/results/design-measurements.md);
    no long run is left alone at the end, as the last
    recording's runs end with its short ones."""
    return [spec for group in queue_groups(todo) for spec in group]


def queue_groups(todo: list[RunSpec]) -> list[list[RunSpec]]:
    """The worker's tasks, in queue_order: the runs that differ only in their approach's
    bounded_params (KinectFusion's ICP caps) form one group, largest caps first, which run_group
    runs sharing their common frames; every other run alone."""
    from shelfscan.recon.approaches import approach

    cost = {spec.key: expected_cost_s(spec) for spec in todo}
    per_recording = collections.Counter()
    groups: dict[tuple, list[RunSpec]] = {}
    for spec in todo:
        per_recording[spec.recording] += cost[spec.key]
        bounded = approach(spec.approach).bounded_params
        rest = tuple(item for item in spec.params if item[0] not in bounded)
        key = (spec.recording, spec.approach, rest, spec.downsample, spec.tf_drift_z_m_per_s) if bounded else spec.key
        groups.setdefault(key, []).append(spec)

    def caps(spec: RunSpec) -> list:
        values = spec.params_dict()
        return [values[name] for name in approach(spec.approach).bounded_params]

    ordered = [sorted(group, key=caps, reverse=True) for group in groups.values()]
    return sorted(
        ordered,
        key=lambda group: (
            -per_recording[group[0].recording],
            group[0].recording,
            -sum(cost[spec.key] for spec in group),
        ),
    )


def execute(
    todo: list[RunSpec],
    dataset: Path,
    store: Store,
    *,
    workers: int | None = None,
    scheduler: str | None = None,
    dask_local: int | None = None,
    progress: bool = True,
) -> int:
    """Run the specs in queue_order on a local process pool (default), a Dask LocalCluster of
    dask_local workers, or the Dask scheduler at `scheduler`; the client alone writes the store.
    Returns how many failed."""
    groups = queue_groups(todo)
    bar = SweepProgress(todo) if progress and todo else None
    try:
        return _execute(todo, groups, dataset, store, bar, workers=workers, scheduler=scheduler, dask_local=dask_local)
    finally:
        bar and bar.close()


def _execute(todo, groups, dataset, store, bar, *, workers, scheduler, dask_local) -> int:
    failed = 0

    def record(row: dict) -> None:
        nonlocal failed
        store.add(row)
        failed += row["status"] != "ok"
        bar and bar.update(row)

    args = (str(Path(dataset).resolve()), str(store.artefacts.resolve()))
    if scheduler or dask_local:
        from distributed import Client, LocalCluster
        from distributed import as_completed as dask_completed

        cluster = (
            None
            if scheduler
            else LocalCluster(n_workers=dask_local, threads_per_worker=1, processes=True, dashboard_address=None)
        )
        with Client(scheduler or cluster) as client:
            # the scheduler runs higher priorities first: the queue's order
            futures = [
                client.submit(
                    run_group, group, dataset=args[0], artefacts=args[1], pure=False, priority=len(groups) - i
                )
                for i, group in enumerate(groups)
            ]
            for future in dask_completed(futures):
                for row in future.result():
                    record(row)
        if cluster is not None:
            cluster.close()
    elif todo:
        _run_on_local_pool(groups, args, workers or os.cpu_count(), record)
    return failed


WORKER_LOSSES_TOLERATED = 2  # a group whose worker died this often more is stored as failed


def _run_on_local_pool(groups: list[list[RunSpec]], args: tuple, workers: int, record) -> None:
    """The groups on a process pool whose workers end with this process (init_pool_worker). A
    worker that dies (killed, out of memory) breaks the pool: the groups not yet done run again
    on a new one, each at most WORKER_LOSSES_TOLERATED more times, then are stored as failed."""
    losses = collections.Counter()
    pending = list(range(len(groups)))
    while pending:
        with ProcessPoolExecutor(
            max_workers=workers, mp_context=get_context("spawn"), initializer=init_pool_worker
        ) as pool:
            futures = {pool.submit(run_group, groups[n], *args): n for n in pending}
            pending = []
            for future in as_completed(futures):
                n = futures[future]
                try:
                    rows = future.result()
                except BrokenProcessPool:
                    losses[n] += 1
                    if losses[n] > WORKER_LOSSES_TOLERATED:
                        rows = [_lost_row(spec, losses[n]) for spec in groups[n]]
                    else:
                        pending.append(n)
                        continue
                for row in rows:
                    record(row)


def _spec_row(spec: RunSpec) -> dict:
    """A row's columns that come from its RunSpec alone (params: the grid's axes)."""
    return {
        "key": spec.key,
        "recording": spec.recording,
        "approach": spec.approach,
        "downsample": spec.downsample,
        "tf_drift_z_m_per_s": spec.tf_drift_z_m_per_s,
        "code_version": code_version(),
        "params": dict(spec.params),
    }


def _lost_row(spec: RunSpec, losses: int) -> dict:
    return {
        **_spec_row(spec),
        "params": spec.params_dict(),
        "status": "failed",
        "error": f"WorkerLost: the worker running it died {losses} times",
    }
