"""A batch progress bar with an ETA on stderr: redrawn in place on a terminal, one line per
finished scan otherwise (logs, CI)."""
from __future__ import annotations

import sys
import time


def _clock(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class ProgressBar:
    """``total`` scans, ``skipped`` of them already done; ``update(record)`` per finished scan.
    ETA = scans left x (wall time so far / scans run so far): it includes the parallelism."""

    def __init__(self, total: int, skipped: int, stream=None, width: int = 28):
        self.total, self.skipped, self.width = total, skipped, width
        self.ok = self.failed = 0
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.start = time.perf_counter()
        self.draw()

    @property
    def finished(self) -> int:
        return self.skipped + self.ok + self.failed

    def line(self) -> str:
        run = self.ok + self.failed
        left = self.total - self.finished
        elapsed = time.perf_counter() - self.start
        eta = "--:--" if run == 0 else _clock(left * elapsed / run)
        filled = int(self.width * self.finished / max(self.total, 1))
        return (f"[{'#' * filled}{'.' * (self.width - filled)}] {self.finished}/{self.total} "
                f"(ok {self.ok}, failed {self.failed}, skipped {self.skipped}) "
                f"elapsed {_clock(elapsed)} ETA {eta}")

    def draw(self) -> None:
        if self.tty:
            self.stream.write("\r" + self.line() + "\x1b[K")
        else:
            self.stream.write("shert batch " + self.line() + "\n")
        self.stream.flush()

    def update(self, record: dict) -> None:
        if record.get("status") == "failed":
            self.failed += 1
        else:
            self.ok += 1
        if record.get("status") == "failed":
            self.say(f"{record.get('id')}: failed: {record.get('error')}")
        self.draw()

    def say(self, message: str) -> None:
        """A message on its own line (the bar is redrawn below it)."""
        if self.tty:
            self.stream.write("\r\x1b[K")
        self.stream.write(f"shert batch: {message}\n")
        if self.tty:
            self.stream.write(self.line())
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
