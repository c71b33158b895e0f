"""The sweep's SQLite store: one row per finished run, written in one transaction (kill -9 safe)."""

from __future__ import annotations

import csv
import json
import os
import sqlite3
import time
from pathlib import Path

from shelfscan.errors import ConfigError, InputError

# a run's scores (evaluate's metrics.json), then what the runner measures of the run itself
SCORES = (
    "ate_thesis_m",
    "ate_true_m",
    "mismatch_reference",
    "mismatch_analytic",
    "travel_estimated_m",
    "travel_true_m",
    "frames_integrated",
    # box detection on the map (evaluation/boxes.py): per face, and per region of touching faces
    "box_precision",
    "box_recall",
    "pick_success",
    "region_recall",
    "region_pick_success",
    # ... and with the compartment's articles (detection/split.py)
    "box_precision_articles",
    "box_recall_articles",
    "pick_success_articles",
    "region_pick_success_articles",
    # where the map puts the surfaces against their true distances, edges left out (metrics.map_error_mm)
    "map_error_rms_mm",
    "map_error_p95_mm",
    "map_error_gross",
)
METRICS = (
    *SCORES,
    "frames_skipped",
    "run_time_s",
    "peak_memory_mb",
    "frames_shared",
    "shared_s",
)
BASE_COLUMNS = (
    "key",
    "recording",
    "mode",
    "direction",
    "arrangement",
    "approach",
    "downsample",
    "tf_drift_z_m_per_s",
    "code_version",
    "status",
    "error",
    "params_json",
    "finished_at",
)


class Store:
    """create: make the store if missing (a sweep); else it must exist and be one (a report)."""

    def __init__(self, path: Path | str, *, create: bool = True) -> None:
        self.path = Path(path)
        if not create:
            self._check_existing()
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self.db = sqlite3.connect(self.path)
            self.db.execute("PRAGMA journal_mode=WAL")
            types = {"downsample": "INTEGER", "tf_drift_z_m_per_s": "REAL"}
            columns = ", ".join(f"{c} {types.get(c, 'TEXT')}" for c in BASE_COLUMNS[1:])
            metrics = ", ".join(f"{m} REAL" for m in METRICS)
            self.db.execute(f"CREATE TABLE IF NOT EXISTS runs (key TEXT PRIMARY KEY, {columns}, {metrics})")
            # a store made before a score existed gains its column (empty for the runs it holds)
            have = {row[1] for row in self.db.execute("PRAGMA table_info(runs)")}
            for metric in METRICS:
                if metric not in have and create:
                    self.db.execute(f"ALTER TABLE runs ADD COLUMN {metric} REAL")
            self.db.commit()
        except (sqlite3.DatabaseError, OSError) as err:
            raise InputError(f"{self.path}: not a usable SQLite results store ({err})") from err

    def _check_existing(self) -> None:
        if not self.path.is_file():
            raise InputError(f"{self.path}: no such results store")
        try:
            with sqlite3.connect(f"file:{self.path}?mode=ro", uri=True) as db:
                columns = {row[1] for row in db.execute("PRAGMA table_info(runs)")}
        except sqlite3.DatabaseError as err:
            raise InputError(f"{self.path}: not an SQLite file ({err})") from err
        missing = {"key", *BASE_COLUMNS} - columns
        if missing:
            raise InputError(
                f"{self.path}: not a shelfscan results store (its 'runs' table lacks "
                f"{', '.join(sorted(missing)[:3])}; make one with `shelfscan sweep`)"
            )

    def lock_for_writing(self):
        """Hold the store for one writing sweep (an flock the OS drops with the process, even on
        kill -9); a second sweep on the same store is refused, naming the first."""
        import fcntl

        handle = open(self.path.with_suffix(self.path.suffix + ".lock"), "a+")
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            handle.close()
            raise ConfigError(
                f"{self.path}: another sweep ({holder}) is writing to this store; wait for it "
                "to finish or give another --db"
            ) from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()}")
        handle.flush()
        return handle

    @property
    def artefacts(self) -> Path:
        """Run artefacts live in a folder beside the store: NAME.sqlite -> NAME.artefacts/KEY/."""
        return self.path.with_suffix(".artefacts")

    def columns(self) -> list[str]:
        return [row[1] for row in self.db.execute("PRAGMA table_info(runs)")]

    def done_keys(self) -> set[str]:
        return {row[0] for row in self.db.execute("SELECT key FROM runs")}

    def add(self, row: dict) -> None:
        """Insert one finished (or failed) run; parameters become param_<name> columns."""
        row = dict(row)
        params = row.pop("params", {})
        row["params_json"] = json.dumps(params, sort_keys=True)
        row["finished_at"] = time.strftime("%Y-%m-%dT%H:%M:%S")
        for name, value in params.items():
            row[f"param_{name}"] = json.dumps(value) if isinstance(value, (list, tuple, dict)) else value
        existing = set(self.columns())
        with self.db:  # one transaction: the row is there whole or not at all
            for column in row:
                if column not in existing:
                    self.db.execute(f'ALTER TABLE runs ADD COLUMN "{column}"')
            names = ", ".join(f'"{c}"' for c in row)
            self.db.execute(
                f"INSERT OR REPLACE INTO runs ({names}) VALUES ({', '.join('?' * len(row))})", list(row.values())
            )

    def rows(self) -> list[dict]:
        cursor = self.db.execute("SELECT * FROM runs ORDER BY recording, approach, params_json, downsample")
        names = [d[0] for d in cursor.description]
        return [dict(zip(names, values)) for values in cursor]

    def export_csv(self, path: Path | str) -> int:
        rows = self.rows()
        columns = self.columns()
        with open(path, "w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=columns)
            writer.writeheader()
            writer.writerows(rows)
        return len(rows)
