"""Progress on stderr: a live bar on a terminal, plain lines every few seconds in a log, nothing for
a short job in a log (its one-line error stays alone), a note while the first frame compiles."""

import io
import time

from shelfscan import progress
from shelfscan.progress import PROGRESS_LINE, FrameProgress


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_a_log_gets_plain_lines_with_an_eta_from_the_second_frame_on(monkeypatch):
    monkeypatch.setattr(progress, "LOG_INTERVAL_S", 0.0)
    out = io.StringIO()
    bar = FrameProgress("reconstruct (fused)", stream=out)
    for n in range(11):
        bar(n, 10, None, None)
        time.sleep(0.01)
    bar.close()
    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and len(lines) == 10 and all(PROGRESS_LINE.match(line) for line in lines)
    assert lines[0].startswith("reconstruct (fused): 1/10 frames") and "compiles numba's kernels" in lines[0]
    assert lines[0].endswith("ETA …") and all("ETA 00:0" in line for line in lines[1:-1])
    assert lines[-1].startswith("reconstruct (fused): 10/10 frames") and "ETA" not in lines[-1]


def test_a_short_job_in_a_log_prints_nothing():
    out = io.StringIO()
    bar = FrameProgress(stream=out)
    for n in range(50):
        bar(n, 49, None, None)
    bar.close()
    assert out.getvalue() == ""


def test_a_terminal_gets_a_live_bar_and_the_compile_note(monkeypatch):
    monkeypatch.setattr(progress, "COMPILE_NOTE_AFTER_S", 0.05)
    out = _Terminal()
    bar = FrameProgress("reconstruct (kinfu)", stream=out)
    bar(0, 5, None, None)
    time.sleep(0.3)  # the first frame takes long: the note comes
    for n in range(1, 6):
        bar(n, 5, None, None)
    bar.close()
    text = out.getvalue()
    assert progress.COMPILE_NOTE in text and "\r" in text and "reconstruct (kinfu): 100%" in text
    assert "5/5 frames" in text
