"""A uvicorn server that drains on SIGTERM: not ready first, still serving, then uvicorn's stop.

A balancer (HAProxy's health check, a Kubernetes readiness probe) takes a replica out of
rotation only after it sees ``/v1/readyz`` fail. Were the port closed at once, requests sent
in that interval would meet a refused connection; so the first SIGTERM only flips readiness
to 503 ``draining`` and keeps serving for ``VIIK_DRAIN_S`` seconds, after which uvicorn's own
graceful shutdown runs (in-flight requests get ``VIIK_SHUTDOWN_TIMEOUT_S``). A second signal,
or Ctrl+C, stops at once as plain uvicorn does.
"""

from __future__ import annotations

import signal
import threading
from types import FrameType

import uvicorn

__all__ = ["DrainingServer"]


class DrainingServer(uvicorn.Server):
    """``uvicorn.Server`` whose SIGTERM first sets ``state.draining`` for ``drain_s`` seconds."""

    def __init__(self, config: uvicorn.Config, state, drain_s: float) -> None:
        super().__init__(config)
        self.state, self.drain_s = state, drain_s

    def handle_exit(self, sig: int, frame: FrameType | None) -> None:
        if self.drain_s <= 0 or sig != signal.SIGTERM or self.state.draining:
            return super().handle_exit(sig, frame)
        self.state.draining = True
        # uvicorn's main loop polls should_exit; setting it from a timer thread is what its own
        # signal handler does from the signal context.
        timer = threading.Timer(self.drain_s, super().handle_exit, (sig, None))
        timer.daemon = True
        timer.start()
