"""Dispatch in an operator host: the one place that calls the operator's handlers.

A single worker thread takes queued inputs in arrival order over all ports, and runs the
operator's timers when due, until the streams end. A fast handler may instead run right in
the Zenoh callback when nothing waits (:meth:`Dispatcher.deliver_now`); a lock keeps it one call
at a time either way, so operator code needs no locks. A :class:`Source` runs beside, on its
own thread (:class:`SourceThread`).
"""

from __future__ import annotations

import heapq
import itertools
import threading
import time
import traceback
from collections.abc import Callable
from typing import NamedTuple

from runtime.host_inputs import InputQueue, Inputs, Item
from runtime.host_outputs import Outputs
from runtime.operator import Operator, Source

INLINE_MAX_S = 0.002  # handlers faster than this (on average) may run in the Zenoh callback


class _Timer(NamedTuple):
    due: float  # time.monotonic()
    n: int  # order of creation: ties never compare callbacks
    period_s: float
    callback: Callable[[], None]


class Timers:
    """The operator's periodic callbacks, in due order; the dispatcher runs them on its thread."""

    def __init__(self, cond: threading.Condition):
        self._cond = cond
        self._heap: list[_Timer] = []
        self._count = itertools.count()

    def add(self, period_s: float, callback: Callable[[], None]) -> None:
        with self._cond:
            heapq.heappush(self._heap, _Timer(time.monotonic() + period_s, next(self._count), period_s, callback))
            self._cond.notify_all()

    def due_in(self, now: float) -> float | None:
        """Seconds until the next timer is due (<= 0: due now), None without timers (caller holds the condition)."""
        return self._heap[0].due - now if self._heap else None

    def pop_due(self, now: float) -> _Timer | None:
        """The next timer if it is due (caller holds the condition)."""
        return heapq.heappop(self._heap) if self._heap and self._heap[0].due <= now else None

    def rearm(self, timer: _Timer) -> None:
        """Put a timer that has run back for its next period (never in the past)."""
        with self._cond:
            heapq.heappush(self._heap, timer._replace(due=max(timer.due + timer.period_s, time.monotonic())))


class SourceThread:
    """A :class:`Source`'s ``run`` on its own thread; if it fails, the host stops."""

    def __init__(self, source: Source, cond: threading.Condition, stopping: threading.Event):
        self._source = source
        self._cond = cond
        self._stopping = stopping
        self.done = threading.Event()
        self.failed = False

    def start(self) -> None:
        threading.Thread(target=self._run, daemon=True, name="source").start()

    def _run(self) -> None:
        try:
            self._source.run()
        except Exception:
            traceback.print_exc()
            self.failed = True
            self._stopping.set()
        finally:
            self.done.set()
            with self._cond:
                self._cond.notify_all()

    def stop(self, timeout_s: float = 5.0) -> None:
        """Ask ``run`` to return, and give it ``timeout_s`` to do so."""
        self._source.stop()
        self.done.wait(timeout_s)


class Dispatcher:
    """Calls the operator, one call at a time: inputs in arrival order, timers when due.

    ``cond`` is the condition the inputs and timers notify; ``ended`` is set when no more input
    should be waited for (the operator ended its stream, or a stop was asked): what is queued is
    still handled, then :meth:`run` returns.
    """

    def __init__(
        self,
        op: Operator,
        inputs: Inputs,
        outputs: Outputs,
        timers: Timers,
        source: SourceThread | None,
        *,
        cond: threading.Condition,
        stopping: threading.Event,
        ended: threading.Event,
    ):
        self._op = op
        self._inputs = inputs
        self._outputs = outputs
        self._timers = timers
        self._source = source
        self._cond = cond
        self._stopping = stopping
        self._ended = ended
        self._lock = threading.Lock()  # one call into the operator at a time
        self._failure: BaseException | None = None  # of a handler run in a Zenoh callback
        self._closed = False  # run has returned: no handler is called any more (feedback may still arrive)

    def run(self) -> None:
        """The worker loop: queued inputs in arrival order, timers when due, until the streams end."""
        while not self._stopping.is_set():
            with self._cond:
                if not self._inputs.pending():
                    if self._finished():
                        break
                    due_in = self._timers.due_in(time.monotonic())
                    if due_in is None or due_in > 0:
                        self._cond.wait(due_in)
                        continue
            with self._lock:
                with self._cond:
                    item = self._inputs.pop()
                    timer = self._timers.pop_due(time.monotonic()) if item is None else None
                if item is not None:
                    self._deliver(item)
                elif timer is not None:
                    timer.callback()
                    self._timers.rearm(timer)
        with self._lock:
            self._closed = True
        if self._failure is not None:
            raise RuntimeError("an input handler failed") from self._failure

    def _finished(self) -> bool:
        if self._ended.is_set():
            return True
        if self._source is not None and not self._source.done.is_set():
            return False
        return self._inputs.all_ended() and not self._inputs.pending()

    def deliver_now(self, queue: InputQueue, items: list[Item]) -> int:
        """Run a fast handler right here in the Zenoh callback when nothing is waiting: how many of
        ``items`` (one sample's, in order) it handled; the caller queues the rest.

        Handing each message to the worker thread costs a thread wake-up (hundreds of µs on a
        loaded 2-core machine), more than Zenoh's own latency. When the operator is idle, no
        message is queued ahead and its handler has been fast, calling it here is equivalent and
        keeps arrival order (the worker pops under the same lock). Slow handlers keep the queue,
        so drop/block policies still apply to them; so does an end of stream.
        """
        outputs = self._outputs
        if queue.handler_ewma_s > INLINE_MAX_S or self._stopping.is_set() or outputs.may_wait():
            return 0  # sending may have to wait: that is the worker's job
        if not self._lock.acquire(blocking=False):
            return 0
        done = 0
        try:
            if self._closed or self._inputs.pending():  # the worker pops only under the lock held here
                return 0
            outputs.in_callback(True)
            try:
                for item in items:
                    if item.msg is None or (done and (queue.handler_ewma_s > INLINE_MAX_S or outputs.may_wait())):
                        break
                    self._deliver(item)
                    done += 1
            except BaseException as exc:  # the operator failed: stop the host like the worker would
                self._failure = exc
                traceback.print_exc()
                self._stopping.set()
                with self._cond:
                    self._cond.notify_all()
                return len(items)
            finally:
                outputs.in_callback(False)
            return done
        finally:
            self._lock.release()

    def _deliver(self, item: Item) -> None:
        """Hand one item to the operator (caller holds the lock)."""
        queue = self._inputs.queues[item.port]
        msg = item.msg
        if msg is None:
            if not queue.ended:  # a repeat (the launcher re-sends a dead producer's end to a restarted consumer)
                self._inputs.end(queue)
                self._op.on_end(item.port)
            return
        queue.taking(item, msg)
        self._outputs.follow(msg.header.stamp_ns, item.replay)
        started = time.perf_counter()
        try:
            self._op.on_input(item.port, msg)
        finally:
            self._outputs.unfollow()
            queue.handler_ewma_s += 0.1 * (time.perf_counter() - started - queue.handler_ewma_s)
        queue.handled(item, msg)
