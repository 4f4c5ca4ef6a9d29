"""The operator's terminal during a flight: transitions as lines, the ~2 Hz status line overwriting
itself on a TTY (one line per status otherwise, so a log of the terminal stays readable)."""

from __future__ import annotations

import sys


class Console:
    """Terminal output: transitions as lines, the ~2 Hz status overwriting itself on a TTY."""

    def __init__(self, stream=None, quiet: bool = False):
        self.stream = stream or sys.stdout
        self.quiet = quiet
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._status_shown = False

    def line(self, text: str) -> None:
        if self.quiet:
            return
        if self._status_shown and self.tty:
            self.stream.write("\r\x1b[K")
        self._status_shown = False
        self.stream.write(text + "\n")
        self.stream.flush()

    def status(self, text: str) -> None:
        if self.quiet:
            return
        if self.tty:
            self.stream.write("\r\x1b[K" + text)
            self._status_shown = True
        else:
            self.stream.write(text + "\n")
        self.stream.flush()
