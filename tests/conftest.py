import subprocess
import sys
from pathlib import Path

import pytest

from shelfscan.sim.datasets import DATASETS, simulate_dataset, simulate_recording

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).parent))


@pytest.fixture(scope="session")
def smoke_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("smoke")
    simulate_dataset(out, "smoke")
    return out


@pytest.fixture(scope="session")
def thesis_pair(tmp_path_factory) -> Path:
    """Full-resolution (640x480, 30 Hz) ideal and realistic scans of one arrangement."""
    out = tmp_path_factory.mktemp("thesis")
    spec = DATASETS["thesis"]
    for mode in ("ideal", "realistic"):
        simulate_recording(out, spec, mode, "left", "4-stacks")
    return out


def message_lines(stderr: str) -> list[str]:
    """stderr's lines less the progress lines a run longer than a few seconds writes to a log
    (shelfscan.progress.PROGRESS_LINE): what the one-line-error promise is about."""
    from shelfscan.progress import PROGRESS_LINE

    return [line for line in stderr.strip().splitlines() if not PROGRESS_LINE.match(line)]


def run_cli(*args, check_rc=None):
    """Run the installed console script as a user would."""
    exe = Path(sys.executable).with_name("shelfscan")
    proc = subprocess.run([str(exe), *map(str, args)], capture_output=True, text=True)
    if check_rc is not None:
        assert proc.returncode == check_rc, proc.stderr + proc.stdout
    return proc
