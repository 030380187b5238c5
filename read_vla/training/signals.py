"""Graceful stop on SIGTERM / Ctrl-C: finish the current step, checkpoint, exit cleanly.

Clusters send SIGTERM before pre-empting a job, and people press Ctrl-C. Either sets a
flag that the training loop reads after every optimizer step; the loop then saves a
checkpoint and returns. A second Ctrl-C while stopping aborts at once (KeyboardInterrupt),
for when even the save is not wanted.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType


class StopRequest:
    """Context manager that turns SIGTERM and SIGINT into a stop flag.

    Usage::

        with StopRequest() as stop:
            for step in ...:
                train_step(...)
                if stop.requested:
                    save_checkpoint(...); break

    Handlers are installed only in the main thread (Python allows no other) and the previous
    handlers are restored on exit.
    """

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, log=print) -> None:
        self.requested = False
        self.signal_name: str | None = None
        self._log = log
        self._previous: dict[int, object] = {}

    def _handle(self, signum: int, frame: FrameType | None) -> None:
        name = signal.Signals(signum).name
        if self.requested and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.requested = True
        self.signal_name = name
        self._log(f"received {name}: finishing this step, then saving a checkpoint (Ctrl-C again to abort)")

    def __enter__(self) -> StopRequest:
        if threading.current_thread() is threading.main_thread():
            for signum in self.SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        self._previous.clear()
