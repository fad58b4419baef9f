"""``viik serve`` as a child process on loopback: start it, wait until it is ready, stop it.

Tests, benchmarks and the planner example all need a real server; this is the one way
they start one. Its output goes to a temporary log file (a pipe nobody reads would fill and
block the server), whose tail is in the error when the server does not come up.

Example:
    >>> port = free_port()
    >>> 1024 <= port < 65536
    True
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Sequence
from pathlib import Path

__all__ = ["free_port", "ServerProcess"]


def free_port() -> int:
    """A TCP port free on 127.0.0.1 right now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class ServerProcess:
    """A ``viik serve`` child process; a context manager that yields itself once ``/v1/readyz`` is 200.

    ``command`` replaces ``[python, -m, viik.cli]`` (e.g. the ``viik`` script of another
    virtualenv); ``env`` adds variables (a value of None removes one); ``cwd`` is where it runs.
    """

    def __init__(self, model_dir: str | Path | None = None, env: dict[str, str | None] | None = None,
                 command: Sequence[str] | None = None, port: int | None = None, cwd: str | Path | None = None,
                 timeout_s: float = 120.0) -> None:
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.timeout_s = timeout_s
        base = list(command) if command else [sys.executable, "-m", "viik.cli"]
        self.args = base + ["serve", "--host", "127.0.0.1", "--port", str(self.port)] + \
            (["--model", str(model_dir)] if model_dir else [])
        self.env = {k: v for k, v in {**os.environ, **(env or {})}.items() if v is not None}
        self.cwd = cwd
        self.proc: subprocess.Popen | None = None
        self._log = None

    def log(self) -> str:
        """Everything the server wrote so far."""
        if self._log is None:
            return ""
        self._log.flush()
        return Path(self._log.name).read_text(errors="replace")

    def start(self) -> ServerProcess:
        self._log = tempfile.NamedTemporaryFile("w+", prefix="viik-serve-", suffix=".log", delete=False)
        self.proc = subprocess.Popen(self.args, env=self.env, cwd=self.cwd, stdout=self._log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + self.timeout_s
        while True:
            try:
                with urllib.request.urlopen(f"{self.url}/v1/readyz", timeout=2) as r:
                    if r.status == 200:
                        return self
            except (urllib.error.URLError, OSError):
                pass
            if self.proc.poll() is not None or time.monotonic() > deadline:
                tail = self.log()[-3000:]
                self.stop()
                raise RuntimeError(f"`{' '.join(self.args)}` did not become ready:\n{tail}")
            time.sleep(0.2)

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait()
        if self._log is not None:
            self._log.close()
            Path(self._log.name).unlink(missing_ok=True)
            self._log = None

    def __enter__(self) -> ServerProcess:
        return self.start()

    def __exit__(self, *exc) -> None:
        self.stop()
