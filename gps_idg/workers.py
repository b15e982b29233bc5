"""Local worker processes that die with their parent, and a pool of them that survives a task's
failure.

`die_with_parent(parent)` arms Linux's PR_SET_PDEATHSIG in a spawned worker, so a parent killed
with SIGKILL takes its workers with it (and, once they are gone, multiprocessing's resource
tracker, which exits when the last process holding its pipe does); every `Pool` worker arms it
first thing.

`Pool` runs a picklable function over payloads in long-lived spawn workers and reports each
task's `Outcome` separately: a result, the exception the task raised, or the death of the worker
process that ran it (which names the task it was running). A failing or dying task costs only
itself; the pool replaces a dead worker on demand. `InProcess` has the same interface without
processes (`workers = 1`): exceptions are reported the same way, but a task that kills the
process kills the caller too.
"""

from __future__ import annotations

import multiprocessing
import os
import pickle
import signal
import sys
import traceback
from dataclasses import dataclass
from multiprocessing.connection import wait
from typing import Any, Callable, Iterator, Sequence

from gps_idg.errors import describe_error

__all__ = ["die_with_parent", "Outcome", "Pool", "InProcess", "executor"]


def die_with_parent(parent: int) -> None:
    """Have the kernel SIGKILL this process when its parent dies (Linux: PR_SET_PDEATHSIG).

    Call it first thing in a worker; ``parent`` is the parent's pid as the parent saw it, so a
    parent that died before the signal was armed is caught too (the worker exits at once).
    The signal follows the thread that started the worker: start workers from a thread that
    lives as long as they should.
    """
    if sys.platform.startswith("linux"):
        import ctypes

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG
    if os.getppid() != parent:  # the parent died before the signal was armed
        os._exit(1)


@dataclass(frozen=True)
class Outcome:
    """What became of one task."""

    status: str
    """`ok` (`value` holds the result), `error` (the task raised) or `died` (the worker process
    running it ended without a result)."""
    value: Any = None
    """The task's result (status `ok`)."""
    error: str | None = None
    """One line: the exception (`Type: message`) or how the worker ended (its exit code or signal)."""
    traceback: str | None = None
    """The task's traceback (status `error`)."""

    @property
    def ok(self) -> bool:
        return self.status == "ok"


def _serve(conn: Any, parent: int, fn: Callable[[Any], Any]) -> None:
    """A worker's loop: receive (index, payload), send (index, Outcome); None stops it."""
    die_with_parent(parent)
    while True:
        try:
            item = pickle.loads(conn.recv_bytes())
        except (EOFError, OSError):
            return
        if item is None:  # stop: skip the interpreter's teardown (torch's takes a while), but
            # run multiprocessing's finalizers, which release the process's named semaphores
            # (tqdm's lock is one): skipped, the resource tracker warns of leaked semaphores
            from multiprocessing import util

            util._exit_function()
            sys.stdout.flush()
            sys.stderr.flush()
            os._exit(0)
        index, payload = item
        try:
            outcome = Outcome("ok", fn(payload))
            data = pickle.dumps((index, outcome), protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as err:  # the task failed (or its result does not pickle): report it
            outcome = Outcome("error", error=describe_error(err, 400), traceback=traceback.format_exc())
            data = pickle.dumps((index, outcome), protocol=pickle.HIGHEST_PROTOCOL)
        conn.send_bytes(data)


def _ended(exitcode: int | None) -> str:
    if exitcode is None:
        return "the worker process closed its pipe without a result"
    if exitcode < 0:
        try:
            name = signal.Signals(-exitcode).name
        except ValueError:
            name = f"signal {-exitcode}"
        return f"the worker process was killed by {name}"
    return f"the worker process exited with code {exitcode} without a result"


class _Worker:
    def __init__(self, ctx: Any, fn: Callable[[Any], Any]):
        self.conn, child = ctx.Pipe(duplex=True)
        self.proc = ctx.Process(target=_serve, args=(child, os.getpid(), fn), daemon=True)
        self.proc.start()
        child.close()
        self.task: int | None = None

    def send(self, item: Any) -> None:
        self.conn.send_bytes(pickle.dumps(item, protocol=pickle.HIGHEST_PROTOCOL))

    def kill(self) -> None:
        if self.proc.is_alive():
            self.proc.kill()
        self.proc.join(timeout=10)
        self.conn.close()


class Pool:
    """``workers`` spawn processes running ``fn`` (a picklable, module-level function) on payloads.

    `map(payloads)` yields (index, `Outcome`) as tasks end, in completion order. Workers start
    on demand, are kept between `map` calls and are replaced when one dies. `close` (or leaving
    the ``with`` block, or an exception in the caller) kills the workers still running. Payloads
    and results travel pickled (plain pickle, no shared memory).
    """

    def __init__(self, fn: Callable[[Any], Any], workers: int):
        if workers < 1:
            raise ValueError(f"workers must be >= 1, got {workers}")
        self.fn, self.workers = fn, workers
        self._ctx = multiprocessing.get_context("spawn")
        self._idle: list[_Worker] = []
        self._busy: list[_Worker] = []

    def __enter__(self) -> "Pool":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()

    def close(self) -> None:
        """Kill the workers still running a task and stop the idle ones."""
        for w in self._busy:
            w.kill()
        self._busy.clear()
        for w in self._idle:  # all at once: each worker's exit overlaps the others'
            try:
                w.send(None)
            except OSError:
                pass
        for w in self._idle:
            w.proc.join(timeout=10)
            w.kill()
        self._idle = []

    def pids(self) -> list[int]:
        """The process ids of the pool's live workers."""
        return [w.proc.pid for w in self._busy + self._idle]

    def map(self, payloads: Sequence[Any], poll_s: float | None = None,
            on_wait: Callable[[], None] | None = None) -> Iterator[tuple[int, Outcome]]:
        """Run `fn` on every payload; yield (index, Outcome) as tasks end. With `poll_s`,
        `on_wait()` is called every `poll_s` seconds in which no task ended (a progress display)."""
        todo = list(enumerate(payloads))[::-1]
        busy = self._busy

        def assign(w: _Worker) -> None:
            w.task, payload = todo.pop()
            try:
                w.send((w.task, payload))
            except OSError:  # it died while idle: the task goes back, another worker takes it
                todo.append((w.task, payload))
                w.task = None
                w.kill()
                return
            busy.append(w)

        try:
            while todo or busy:
                while todo and (self._idle or len(busy) < self.workers):
                    assign(self._idle.pop() if self._idle else _Worker(self._ctx, self.fn))
                ready = set(wait([w.conn for w in busy] + [w.proc.sentinel for w in busy], timeout=poll_s))
                if not ready:
                    if on_wait is not None:
                        on_wait()
                    continue
                for w in [w for w in busy if w.conn in ready or w.proc.sentinel in ready]:
                    message = None
                    try:
                        if w.conn.poll():
                            message = pickle.loads(w.conn.recv_bytes())
                    except (EOFError, OSError):
                        message = None
                    if message is None and w.proc.is_alive() and w.proc.sentinel not in ready:
                        continue  # a spurious wake-up: nothing to read, still running
                    busy.remove(w)
                    task, w.task = w.task, None
                    if message is None:  # the process ended without sending the result
                        w.proc.join(timeout=10)
                        outcome = Outcome("died", error=_ended(w.proc.exitcode))
                        w.kill()
                    else:
                        task, outcome = message
                        self._idle.append(w)
                    yield task, outcome
        except BaseException:
            for w in busy:
                w.kill()
            busy.clear()
            raise


class InProcess:
    """`Pool`'s interface in this process (``workers = 1``): tasks run one after another; an
    exception becomes an `error` outcome (a task that ends the process ends the caller)."""

    def __init__(self, fn: Callable[[Any], Any]):
        self.fn = fn

    def __enter__(self) -> "InProcess":
        return self

    def __exit__(self, *exc: Any) -> None:
        pass

    def close(self) -> None:
        pass

    def map(self, payloads: Sequence[Any]) -> Iterator[tuple[int, Outcome]]:
        for i, payload in enumerate(payloads):
            try:
                outcome = Outcome("ok", self.fn(payload))
            except Exception as err:
                outcome = Outcome("error", error=describe_error(err, 400), traceback=traceback.format_exc())
            yield i, outcome


def executor(fn: Callable[[Any], Any], workers: int) -> Pool | InProcess:
    """`Pool(fn, workers)` for ``workers > 1``, else `InProcess(fn)`."""
    return Pool(fn, workers) if workers > 1 else InProcess(fn)
