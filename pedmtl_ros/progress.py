"""A dependency-free progress bar on stderr."""

import sys
import time


class Progress:
    """Print ``label [#####     ] 12/40 3.1/s`` on one line, redrawn at most 10 times a second."""

    def __init__(self, label, total, stream=None):
        """
        Start the bar.

        :param label: what is being counted
        :param total: the expected count (0 when unknown)
        :param stream: where to draw (default ``sys.stderr``)
        """
        self.label, self.total = label, total
        self.stream = stream or sys.stderr
        self.count = 0
        self.start = self.last = time.monotonic()

    def update(self, step=1):
        """
        Advance the bar.

        :param step: how many items were done
        """
        self.count += step
        now = time.monotonic()
        if now - self.last >= 0.1 or self.count == self.total:
            self.last = now
            self._draw(now)

    def _draw(self, now):
        rate = self.count / max(now - self.start, 1e-9)
        if self.total:
            filled = int(30 * self.count / self.total)
            bar = '#' * filled + ' ' * (30 - filled)
            text = f'\r{self.label} [{bar}] {self.count}/{self.total} {rate:.1f}/s'
        else:
            text = f'\r{self.label} {self.count} {rate:.1f}/s'
        self.stream.write(text)
        self.stream.flush()

    def close(self):
        """Finish the line."""
        self._draw(time.monotonic())
        self.stream.write('\n')
        self.stream.flush()
