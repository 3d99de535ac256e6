"""Progress of long work on one line of the terminal: shown only on a terminal and never under --quiet."""

import sys
import time
from typing import TextIO


class Progress:
    """A self-overwriting line ``label [done/total] message (elapsed s)`` on ``stream``.

    Silent (every call does nothing) when ``quiet`` or when ``stream`` is not a terminal, so logs and pipes
    get only the commands' own lines. Lines printed with :meth:`say` appear above the progress line.

    Args:
        label: what is counted ("bursts", "steps").
        total: how many there are, or None where it is not known (the line then shows the count alone).
        quiet: print nothing.
        stream: where to print (default: stderr).
    """

    def __init__(self, label: str, total: int | None = None, quiet: bool = False, stream: TextIO | None = None):
        self._stream = sys.stderr if stream is None else stream
        self._shown = not quiet and self._stream.isatty()
        self._label, self._total, self._done = label, total, 0
        self._start = time.perf_counter()
        self._message = ""

    def advance(self, steps: int = 1, message: str = "") -> None:
        """Count ``steps`` more done and show ``message`` beside the count."""
        self.update(self._done + steps, message)

    def update(self, done: int, message: str = "") -> None:
        """Count ``done`` done in all and show ``message`` beside the count."""
        self._done = done
        self.show(message)

    def show(self, message: str) -> None:
        """Show ``message`` beside the count, the count unchanged."""
        self._message = message
        if self._shown:
            count = f"{self._done}/{self._total}" if self._total is not None else f"{self._done}"
            line = f"{self._label} [{count}] {message} ({time.perf_counter() - self._start:.0f} s)"
            self._stream.write(f"\r\x1b[K{line}")
            self._stream.flush()

    def say(self, line: str) -> None:
        """Print ``line`` on its own (always, even when the progress line is silent), above the progress line."""
        if self._shown:
            self._stream.write("\r\x1b[K")
        print(line, file=self._stream, flush=True)
        if self._shown:
            self.show(self._message)

    def close(self) -> None:
        """End the progress line (the terminal's next output starts on a fresh line)."""
        if self._shown:
            self._stream.write("\r\x1b[K")
            self._stream.flush()
            self._shown = False

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()
