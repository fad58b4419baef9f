"""One check worker process seen from the serving process: its pipe, the tasks waiting for
it, and restarts (:class:`viik.inference.check_pool.CheckPool` holds one per worker).

Each worker is one process with one pipe, written and read by the threads that submit and
wait (no manager or feeder thread between them, as ``ProcessPoolExecutor`` has): a round trip
wakes two threads instead of five, which after an idle spell is what a round trip costs (two
parts to two workers after 0.5 s idle: 1.0 ms against 1.8 ms with the executor). A worker
holds at most one task; the others wait here, in order, so neither end of a pipe ever blocks
writing while the other writes. A worker that dies is started again and its task sent once
more.
"""

from __future__ import annotations

import logging
import threading
from collections import deque

import numpy as np

from viik.inference.check_worker import _worker_main

__all__ = ["Pending", "Task", "WorkerProcess"]


class Task:
    """One function call sent to a worker; ``tries``: how many times it was sent."""

    __slots__ = ("function", "args", "done", "status", "value", "tries")

    def __init__(self, function, args: tuple) -> None:
        self.function, self.args = function, args
        self.done, self.status, self.value, self.tries = False, None, None, 0

    def finish(self, status: str, value) -> None:
        self.status, self.value, self.done = status, value, True

    def outcome(self):
        if self.status == "ok":
            return self.value
        raise self.value


class WorkerProcess:
    """One check process and its pipe. At most one task is in the process at a time; the
    others wait in ``waiting``, in order. The thread that wants a result reads the pipe for
    whichever task is in the process (another thread's, or its own), keeps that result on
    its task, and sends the next waiting one: no thread of this process only relays."""

    #: A task whose worker died this many times is given up (the task itself kills it).
    MAX_TRIES = 2

    def __init__(self, context, cpu: int | None) -> None:
        self._context = context
        self.cpu = cpu          # the CPU it is pinned to, or None
        self.lock = threading.Lock()
        self.busy: Task | None = None
        self.waiting: deque[Task] = deque()
        self.closed = False
        self._start()

    def _start(self) -> None:
        self.conn, child = self._context.Pipe()
        self.proc = self._context.Process(target=_worker_main, args=(child, self.cpu), daemon=True,
                                          name="viik-check-worker")
        self.proc.start()
        child.close()

    def submit(self, function, args: tuple) -> Task:
        task = Task(function, args)
        with self.lock:
            if self.closed:
                task.finish("error", RuntimeError("the check pool is closed"))
            elif self.busy is None:
                self._send(task)
            else:
                self.waiting.append(task)
        return task

    def _send(self, task: Task) -> None:
        # Under self.lock, with no task in the process (it is reading its pipe).
        task.tries += 1
        self.busy = task
        try:
            self.conn.send((task.function, task.args))
        except (EOFError, OSError):
            pass    # the process is gone: the next read sees it and restarts it
        except Exception as exc:   # arguments that do not pickle: the caller's error
            self.busy = None
            task.finish("error", exc)

    def wait(self, task: Task):
        """``task``'s result (its exception raised), reading the pipe as long as it takes."""
        while True:
            with self.lock:
                if task.done:
                    break
                if self.busy is None:    # a task failed to send above: start the next one
                    if not self.waiting:
                        raise RuntimeError("check task lost")   # a bug, not bad input
                    self._send(self.waiting.popleft())
                    continue
                busy = self.busy
                try:
                    status, value = self.conn.recv()
                except (EOFError, OSError):
                    status, value = self._died(busy)
                if status is not None:
                    busy.finish(status, value)
                    self.busy = None
                    if self.waiting and not self.closed:
                        self._send(self.waiting.popleft())
        return task.outcome()

    def _died(self, busy: Task) -> tuple[str | None, object]:
        """The process died with ``busy`` in it: start a new one and send ``busy`` again, or
        give it up after MAX_TRIES (then the next waiting task goes to the new process)."""
        if self.closed:
            return "error", RuntimeError("the check pool is closed")
        self.proc.join(timeout=1.0)
        code = self.proc.exitcode
        logging.getLogger("viik").warning("a check worker exited (code %s) with a task in it: starting another", code)
        self._start()
        if busy.tries >= self.MAX_TRIES:
            return "error", RuntimeError(f"a check worker died on this task {busy.tries} times (exit code {code})")
        self.busy = None
        self._send(busy)
        return None, None

    def close(self) -> None:
        with self.lock:
            self.closed = True
            for task in self.waiting:
                task.finish("error", RuntimeError("the check pool is closed"))
            self.waiting.clear()
        # The task in the process, if any, finishes first: the stop message waits behind it.
        try:
            with self.lock:
                if self.busy is not None and not self.busy.done:
                    try:
                        status, value = self.conn.recv()
                    except (EOFError, OSError):
                        status, value = "error", RuntimeError("the check pool is closed")
                    self.busy.finish(status, value)
                    self.busy = None
                self.conn.send(None)
        except (EOFError, OSError):
            pass
        self.proc.join(timeout=5.0)
        if self.proc.is_alive():
            self.proc.kill()
            self.proc.join(timeout=5.0)
        self.conn.close()


class Pending:
    """Checks under way in the workers (or already done inline): ``combine`` joins the parts'
    results; by default they are (self flags, env flags or None) pairs. ``retry(p)`` resubmits
    part p where it came back None."""

    def __init__(self, done=None, parts=None, env: bool = False, combine=None, retry=None) -> None:
        self._done, self._parts, self._env, self._combine, self._retry = done, parts, env, combine, retry

    def result(self):
        if self._done is None:
            results = [worker.wait(task) for worker, task in self._parts]
            # A part that came back None lacked something its worker had not kept: ``retry(p)``
            # sends it again in full.
            for p, r in enumerate(results):
                if r is None and self._retry is not None:
                    worker, task = self._retry(p)
                    results[p] = worker.wait(task)
            if self._combine is not None:
                self._done = self._combine(results)
            else:
                self._done = (np.concatenate([r[0] for r in results]),
                              np.concatenate([r[1] for r in results]) if self._env else None)
        return self._done
