"""Progress bars for the command line."""
from __future__ import annotations

import sys


class Bar:
    """Progress callbacks (stage, fraction, message) shown as a tqdm bar on a terminal, or in a log (a repainted
    bar would flood it) as a line when a stage starts and one each further tenth of it."""

    def __init__(self, desc: str):
        from tqdm import tqdm

        self._tty = sys.stderr.isatty()
        self._bar = tqdm(total=1000, desc=desc, disable=not self._tty,
                         bar_format="{desc} {percentage:3.0f}%|{bar}| {remaining} left · {postfix}")
        self._stage = None
        self._tenth = -1  # the last tenth of the stage a log line was written for

    def __call__(self, stage: str, fraction: float, message: str) -> None:
        done = min(max(fraction, 0.0), 1.0)
        if stage != self._stage:
            self._stage, self._tenth = stage, -1
            self._bar.set_description(stage)
        if not self._tty and int(10 * done) > self._tenth:
            print(f"[{100 * fraction:3.0f}%] {stage}: {message}", file=sys.stderr, flush=True)
            self._tenth = int(10 * done)
        self._bar.n = int(1000 * done)
        self._bar.set_postfix_str(message[:60])
        self._bar.refresh()

    def close(self):
        self._bar.close()
