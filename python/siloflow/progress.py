"""Progress of long loops: a bar with rate and ETA on a terminal, plain log lines otherwise."""

from __future__ import annotations

import os
import sys
import time
from typing import TextIO


class Progress:
    """Report progress through ``total`` units (e.g. tau of simulated time).

    On a terminal it draws a tqdm bar on stderr; elsewhere (CI, a pipe, a log file) it writes one
    line every ``every`` seconds and a final line, so logs stay short and readable.

    >>> with Progress(100.0, "void-silo", unit="tau", enabled=False) as p:
    ...     p.update(50.0)
    """

    def __init__(self, total: float, desc: str, *, unit: str = "it", stream: TextIO | None = None,
                 every: float = 10.0, enabled: bool = True):
        self.total, self.desc, self.unit, self.every = total, desc, unit, every
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.done = 0.0
        self.start = self.last = time.perf_counter()
        self.bar = None
        if enabled and _is_terminal(self.stream):
            from tqdm import tqdm
            self.bar = tqdm(total=total, desc=desc, unit=unit, file=self.stream, dynamic_ncols=True,
                            bar_format="{l_bar}{bar}| {n:.4g}/{total:.4g} {unit} [{elapsed}<{remaining}, {rate_fmt}{postfix}]")

    def update(self, amount: float, **info) -> None:
        self.done += amount
        if not self.enabled:
            return
        if self.bar is not None:
            self.bar.update(amount)
            if info:
                self.bar.set_postfix(info, refresh=False)
            return
        now = time.perf_counter()
        if now - self.last >= self.every:
            self.last = now
            self._line(now, info)

    def _line(self, now: float, info: dict) -> None:
        elapsed = now - self.start
        rate = self.done / elapsed if elapsed > 0 else 0.0
        # no rate yet (nothing done, or no time passed): no estimate, not "eta nan s"
        eta = f", eta {max(self.total - self.done, 0.0) / rate:.0f} s" if rate > 0 else ""
        extra = "".join(f" {k}={v}" for k, v in info.items())
        pct = 100.0 * self.done / self.total if self.total else 100.0
        print(f"{self.desc}: {pct:5.1f}% {self.done:.4g}/{self.total:.4g} {self.unit}, "
              f"{rate:.3g} {self.unit}/s{eta}{extra}", file=self.stream, flush=True)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
        elif self.enabled:
            self._line(time.perf_counter(), {})

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def _is_terminal(stream) -> bool:
    if os.environ.get("CI"):
        return False
    try:
        return stream.isatty()
    except (AttributeError, ValueError):
        return False
