"""SIGINT and SIGTERM as a request to stop the loop cleanly, not an exception mid-step.

``tracker run`` installs :func:`stop_on_signals` around the run; the loop checks the
:class:`StopRequest` once a control step and ends there like a failed run (the table
keeps every step simulated, ``failure`` says which signal), and the command writes
the files and exits 128 + the signal's number (130 for SIGINT, 143 for SIGTERM). A
second signal, or one during :meth:`StopRequest.raising` (long sinks such as a
video), raises KeyboardInterrupt at once.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator

SIGNALS = (signal.SIGINT, signal.SIGTERM)


class StopRequest:
    """Set by the signal handler; ``reason`` is None until a signal arrives."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.reason: str | None = None
        self._raise = False

    def _handle(self, signum: int, frame) -> None:
        first = self.signum is None
        if first:
            self.signum = signum
            self.reason = f"interrupted by {signal.Signals(signum).name}"
        if self._raise or not first:
            raise KeyboardInterrupt

    @property
    def exit_code(self) -> int | None:
        """128 + the signal's number (130 SIGINT, 143 SIGTERM), or None."""
        return None if self.signum is None else 128 + int(self.signum)

    @contextlib.contextmanager
    def raising(self) -> Iterator[None]:
        """Within this block a signal raises KeyboardInterrupt (after being recorded)."""
        self._raise = True
        try:
            yield
        finally:
            self._raise = False


@contextlib.contextmanager
def stop_on_signals() -> Iterator[StopRequest]:
    """Handle SIGINT and SIGTERM by setting a StopRequest (main thread only; elsewhere
    the request is never set and the process's handlers stay)."""
    req = StopRequest()
    if threading.current_thread() is not threading.main_thread():
        yield req
        return
    old = {s: signal.signal(s, req._handle) for s in SIGNALS}
    try:
        yield req
    finally:
        for s, h in old.items():
            signal.signal(s, h)
