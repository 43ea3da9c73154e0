"""Ctrl-C and SIGTERM during training: noted while a step and the checkpoint after it run,
acted on between steps."""

from __future__ import annotations

import signal
import threading
from collections.abc import Iterator
from contextlib import contextmanager


class StopRequest:
    """SIGINT and SIGTERM, while a step or a checkpoint write runs, only note the request: a
    step cut off half-way would leave weights, Adam's moments and the EMA out of step with
    each other, and a checkpoint cut off would be lost.

    :param enabled: catch the signals at all; they are caught only on the main thread
        (Python delivers signals there; elsewhere ``signal.signal`` is refused).
    :ivar requested: a signal came during a deferred block.
    """

    def __init__(self, enabled: bool) -> None:
        self.enabled = enabled and threading.current_thread() is threading.main_thread()
        self.requested = False

    def _note(self, signum, frame) -> None:
        self.requested = True

    @contextmanager
    def deferred(self) -> Iterator[None]:
        """The block with SIGINT and SIGTERM noted instead of handled; the handlers before it
        come back after it."""
        if not self.enabled:
            yield
            return
        previous = {sig: signal.signal(sig, self._note) for sig in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for sig, handler in previous.items():
                signal.signal(sig, handler)
