"""The sweep's progress on stderr: points done of all, failed (every point whose run did not
end `done`), rate and time left. On a terminal one line redrawn in place; otherwise a line at
most every `every_s` seconds and at the end."""

import sys
import time

BAR_WIDTH = 24


class Progress:
    def __init__(self, total: int, already: int, stream=None, every_s: float = 5.0):
        self.total, self.done, self.failed = total, already, 0
        self.already = already
        self.stream = sys.stderr if stream is None else stream
        self.tty = self.stream.isatty()
        self.every_s = every_s
        self.t0 = time.monotonic()
        self._shown = -float("inf")

    def start(self):
        """The rate counts from here: when the points go out."""
        self.t0 = time.monotonic()

    def add(self, failed: bool):
        self.done += 1
        self.failed += bool(failed)
        self.show()

    def text(self) -> str:
        elapsed = time.monotonic() - self.t0
        ran = self.done - self.already
        rate = ran / elapsed if elapsed > 0 else 0.0
        left = (self.total - self.done) / rate if rate > 0 else None
        filled = round(BAR_WIDTH * self.done / self.total) if self.total else BAR_WIDTH
        bar = "#" * filled + "." * (BAR_WIDTH - filled)
        eta = "?" if left is None else _duration(left)
        return (f"[{bar}] {self.done}/{self.total} points, {self.failed} failed, "
                f"{rate:.2f} points/s, {eta} left")

    def show(self, final: bool = False):
        now = time.monotonic()
        if self.tty:
            self.stream.write("\r" + self.text() + ("\n" if final else ""))
        elif final or now - self._shown >= self.every_s:
            self.stream.write(self.text() + "\n")
        else:
            return
        self._shown = now
        self.stream.flush()


def _duration(s: float) -> str:
    s = int(round(s))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else \
        f"{s // 60}m{s % 60:02d}s" if s >= 60 else f"{s}s"
