"""Drive a real ``trailflow run``/``up`` process from a test and watch it over Zenoh."""

from __future__ import annotations

import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import psutil
import zenoh

from runtime import codec, keys, zenohcfg
from runtime.messages import Stats

REPO = Path(__file__).resolve().parents[2]


def free_port() -> int:
    """A TCP port on loopback that nothing listens on now (tests never use fixed ports)."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def unique_namespace(prefix: str = "t") -> str:
    return f"{prefix}{uuid.uuid4().hex[:8]}"


def alive_pid(pid: int) -> bool:
    """True if ``pid`` is a live (not zombie) process."""
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False


class RunningGraph:
    """A launcher subprocess; its output is collected, its router joined as a Zenoh client.

    ``prefix`` runs it under another command (``ip netns exec NS``); ``join=False`` skips the
    client session, for a router this process cannot reach (in another network namespace).
    """

    def __init__(
        self,
        args: list[str],
        namespace: str,
        env: dict | None = None,
        cwd: Path = REPO,
        prefix: list[str] | None = None,
        join: bool = True,
    ):
        self.namespace = namespace
        self.lines: list[str] = []
        self._new_line = threading.Condition()
        full_env = dict(os.environ, PYTHONUNBUFFERED="1", **(env or {}))
        self.proc = subprocess.Popen(
            [*(prefix or []), sys.executable, "-m", "runtime.cli", *args, "--namespace", namespace],
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            cwd=cwd,
            env=full_env,
            start_new_session=True,
        )
        threading.Thread(target=self._read, daemon=True).start()
        self.session = None
        try:
            m = self.wait_line(r"router listening on .*?(tcp/127\.0\.0\.1:\d+)", timeout=30)
        except AssertionError:
            self.close()  # never leave a launcher behind when it did not come up
            raise
        self.endpoint = m.group(1)
        self.session = zenoh.open(zenohcfg.client([self.endpoint])) if join else None

    def _read(self) -> None:
        for line in self.proc.stdout:
            with self._new_line:
                self.lines.append(line.rstrip("\n"))
                self._new_line.notify_all()
        with self._new_line:
            self._new_line.notify_all()

    def output(self) -> str:
        return "\n".join(self.lines)

    def wait_line(self, pattern: str, timeout: float = 30, start: int = 0) -> re.Match:
        """The first output line (from index ``start``) matching ``pattern``; fail on timeout or exit."""
        rx = re.compile(pattern)
        deadline = time.monotonic() + timeout
        i = start
        with self._new_line:
            while True:
                while i < len(self.lines):
                    m = rx.search(self.lines[i])
                    if m:
                        return m
                    i += 1
                left = deadline - time.monotonic()
                if left <= 0 or (self.proc.poll() is not None and i >= len(self.lines)):
                    raise AssertionError(f"no line matching {pattern!r}; output:\n{self.output()}")
                self._new_line.wait(min(left, 0.5))

    def next_stats(self, operator: str, timeout: float = 10, where=lambda s: True) -> Stats:
        """The next stats report of ``operator`` that satisfies ``where``."""
        got: queue.Queue = queue.Queue()

        def on_sample(sample: zenoh.Sample) -> None:
            s = codec.decode(sample.payload.to_bytes(), Stats)
            if where(s):
                got.put(s)

        sub = self.session.declare_subscriber(keys.stats(self.namespace, operator), on_sample)
        try:
            return got.get(timeout=timeout)
        except queue.Empty:
            raise AssertionError(f"no matching stats from {operator} in {timeout} s:\n{self.output()}") from None
        finally:
            sub.undeclare()

    def wait(self, timeout: float = 60) -> int:
        try:
            return self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            raise AssertionError(f"still running after {timeout} s:\n{self.output()}") from None

    def signal(self, sig: int) -> None:
        self.proc.send_signal(sig)

    def close(self) -> None:
        try:
            if self.session is not None:
                self.session.close()
        finally:
            if self.proc.poll() is None:
                os.killpg(self.proc.pid, signal.SIGTERM)
                try:
                    self.proc.wait(timeout=20)
                except subprocess.TimeoutExpired:
                    os.killpg(self.proc.pid, signal.SIGKILL)
                    self.proc.wait()

    def __enter__(self) -> RunningGraph:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
