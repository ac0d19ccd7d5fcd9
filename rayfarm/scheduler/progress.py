"""The progress bar on stderr: frames, tiles, rays/s and ETA, from a job's counters.

Plain text, no dependency. On a terminal it redraws one line with ``\\r``; into a
pipe or file it prints a line at most every ``every_s`` seconds, so logs stay short.
"""

import sys
import time

BAR_WIDTH = 24


def format_seconds(seconds) -> str:
    """``1h02m03s`` / ``4m05s`` / ``6s``; ``--`` when unknown."""
    if seconds is None or seconds != seconds or seconds == float("inf"):
        return "--"
    s = int(round(seconds))
    h, rem = divmod(s, 3600)
    m, s = divmod(rem, 60)
    if h:
        return f"{h}h{m:02d}m{s:02d}s"
    if m:
        return f"{m}m{s:02d}s"
    return f"{s}s"


def eta_seconds(done: int, total: int, elapsed: float):
    """Remaining seconds at the average rate so far; None before the first tile."""
    if done <= 0 or elapsed <= 0:
        return None
    return elapsed * (total - done) / done


def progress_line(p: dict, elapsed: float) -> str:
    """One line: bar, frames, tiles (queued/running/dead), rays/s, ETA."""
    total = max(p["tiles_total"], 1)
    done = p["tiles_done"]
    filled = int(BAR_WIDTH * done / total)
    bar = "#" * filled + "-" * (BAR_WIDTH - filled)
    rate = p["rays"] / elapsed / 1e6 if elapsed > 0 else 0.0
    dead = f" dead {p['dead']}" if p["dead"] else ""
    return (
        f"[{bar}] frames {p['frames_done']}/{p['frames_total']} "
        f"tiles {done}/{p['tiles_total']} (queued {p['queued']} running {p['running']}{dead}) "
        f"{rate:.2f} Mrays/s ETA {format_seconds(eta_seconds(done, p['tiles_total'], elapsed))}"
    )


class ProgressBar:
    """Draws :func:`progress_line` for one job, rate-limited."""

    def __init__(self, stream=None, clock=time.monotonic, every_s=2.0):
        self.stream = stream or sys.stderr
        self.clock = clock
        self.start = clock()
        self.every_s = every_s
        self.tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last = -1e18
        self._last_line = None

    def update(self, p: dict, force=False) -> None:
        """Show ``p`` (a FarmQueue.progress dict) if it changed and enough time passed."""
        now = self.clock()
        line = progress_line(p, now - self.start)
        if self.tty:
            if force or now - self._last >= 0.1:
                self.stream.write("\r" + line[: 200] + "\x1b[K")
                self.stream.flush()
                self._last = now
        elif force or (now - self._last >= self.every_s and line != self._last_line):
            self.stream.write(line + "\n")
            self.stream.flush()
            self._last = now
        self._last_line = line

    def close(self, p: dict) -> None:
        """Draw the final state and end the line."""
        self.update(p, force=True)
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
