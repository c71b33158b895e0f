"""Progress of long jobs on stderr (tqdm): a live bar on a terminal; in a log file or pipe, where a
bar's carriage returns would make one endless line, a plain line every few seconds (none for a job
shorter than that, so a quick run's stderr holds its one-line error alone). A log line reads
`DESC: DONE/TOTAL UNIT, MM:SS elapsed[, EXTRA]` (PROGRESS_LINE)."""

from __future__ import annotations

import re
import sys
import threading
import time

from tqdm import tqdm

LOG_INTERVAL_S = 5.0  # without a terminal: one line this often (and one at the end, after any)
PROGRESS_LINE = re.compile(r"^[\w ()-]+: \d+/\d+ \w+, [\d:]+ elapsed")
# the first frame still running after this long: say why (numba compiles the kernels on a first run)
COMPILE_NOTE_AFTER_S = 3.0
COMPILE_NOTE = "first frame: numba is compiling the kernels (a first run only; they are cached for the next)"


class Progress:
    """Counts work items (frames, runs) towards a known total. eta: a function of (done, elapsed s)
    giving the seconds left (None: not known yet), for work whose items differ in cost (the sweep's
    runs); by default the rate since the first item ended: the first holds numba's compiling, which
    no later item pays (counted in, a first ETA read ten times the truth). postfix: a function
    giving text shown after the counts."""

    def __init__(self, total: int, unit: str, desc: str, *, stream=None, eta=None, postfix=None, note_first=False):
        self.stream = stream or sys.stderr
        self.total, self.unit, self.desc = total, unit, desc
        self.done = 0
        self.start = time.monotonic()
        self._eta, self._postfix = eta or self._eta_after_first, postfix
        self._note_first = note_first
        self._first_done_s: float | None = None
        self._last_line = self.start
        self._lines = 0
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._bar = None
        if self.tty:
            self._bar = tqdm(
                total=total,
                unit=f" {unit}",
                desc=desc,
                file=self.stream,
                dynamic_ncols=True,
                bar_format="{desc}: {percentage:3.0f}%|{bar}| {n_fmt}/{total_fmt}{unit} [{elapsed}{postfix}]",
            )
        # a terminal only: in a log the first line (after LOG_INTERVAL_S) says as much
        self._note = threading.Timer(COMPILE_NOTE_AFTER_S, self._compile_note) if note_first and self.tty else None
        if self._note is not None:
            self._note.daemon = True
            self._note.start()

    def _eta_after_first(self, done: int, elapsed: float) -> float | None:
        if self._first_done_s is None or done < 2:
            return None
        return (elapsed - self._first_done_s) / (done - 1) * (self.total - done)

    def _compile_note(self) -> None:
        if self.done == 0:
            self.write(COMPILE_NOTE)

    def write(self, text: str) -> None:
        if self._bar is not None:
            self._bar.write(text, file=self.stream)
        else:
            print(text, file=self.stream, flush=True)

    def _extra(self) -> str:
        parts = [self._postfix()] if self._postfix else []
        if self.done < self.total:
            left = self._eta(self.done, time.monotonic() - self.start)
            parts.append("ETA " + (tqdm.format_interval(max(left, 0.0)) if left is not None else "…"))
        return ", ".join(p for p in parts if p)

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        if self._first_done_s is None and self.done:
            self._first_done_s = now - self.start
            if self._note is not None:
                self._note.cancel()
        if self._bar is not None:
            extra = self._extra()
            self._bar.set_postfix_str(extra, refresh=False)
            self._bar.update(n)
        elif now - self._last_line >= LOG_INTERVAL_S or (self.done >= self.total and self._lines):
            self._last_line = now
            self._log_line(now)

    def _log_line(self, now: float) -> None:
        elapsed = now - self.start
        line = f"{self.desc}: {self.done}/{self.total} {self.unit}, {tqdm.format_interval(elapsed)} elapsed"
        if self._lines == 0 and self.done <= 1 and self._note_first:
            line += " (the first frame compiles numba's kernels on a first run)"
        extra = self._extra()
        print(line + (f", {extra}" if extra else ""), file=self.stream, flush=True)
        self._lines += 1

    def close(self) -> None:
        if self._note is not None:
            self._note.cancel()
        if self._bar is not None:
            self._bar.close()
        elif self.done < self.total and self._lines:  # ended early (damage, interrupt): how far it got
            self._log_line(time.monotonic())


class FrameProgress:
    """replay's observe callback as a Progress bar of the frames read: made at the first call, when
    the number of frames the recording holds is known."""

    def __init__(self, desc: str = "reconstruct", stream=None) -> None:
        self.desc, self.stream = desc, stream
        self.bar: Progress | None = None

    def __call__(self, done: int, total: int, *_frame_and_aggregator) -> None:
        if self.bar is None:
            self.bar = Progress(total, "frames", self.desc, stream=self.stream, note_first=True)
        if done > self.bar.done:
            self.bar.update(done - self.bar.done)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
