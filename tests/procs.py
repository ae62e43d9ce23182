"""Start hexapod processes for multi-process tests and wait for them to be ready.

Tests wait on events (a "ready" line on stdout, a message on a key), not sleeps.
"""

from __future__ import annotations

import contextlib
import os
import queue
import select
import signal
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Proc:
    """A child process whose output lines are collected on a thread."""

    def __init__(self, args: list[str], env: dict[str, str] | None = None,
                 cwd: Path | None = None, stdin: bool = False) -> None:
        full_env = dict(os.environ)
        full_env.setdefault("PYTHONUNBUFFERED", "1")
        if env:
            full_env.update(env)
        self.args = args
        self.popen = subprocess.Popen(
            args, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True,
            env=full_env, cwd=str(cwd or REPO), start_new_session=True,
            stdin=subprocess.PIPE if stdin else None,
        )
        self.lines: list[str] = []
        self._q: queue.Queue[str] = queue.Queue()
        self._t = threading.Thread(target=self._pump, daemon=True)
        self._t.start()

    def _pump(self) -> None:
        assert self.popen.stdout is not None
        for line in self.popen.stdout:
            self.lines.append(line.rstrip("\n"))
            self._q.put(line)

    def wait_for(self, text: str, timeout: float = 30.0) -> str:
        """Block until a line containing ``text`` appears (or fail with the output so far)."""
        deadline = time.monotonic() + timeout
        for line in list(self.lines):
            if text in line:
                return line
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            try:
                line = self._q.get(timeout=min(remaining, 0.5))
            except queue.Empty:
                if self.popen.poll() is not None and self._q.empty():
                    break
                continue
            if text in line:
                return line
        raise AssertionError(
            f"{' '.join(self.args)}: no line with {text!r} within {timeout}s "
            f"(exit code {self.popen.poll()}); output:\n" + "\n".join(self.lines[-60:])
        )

    def wait_for_count(self, text: str, count: int, timeout: float = 30.0) -> None:
        """Block until ``count`` lines containing ``text`` have appeared."""
        deadline = time.monotonic() + timeout
        while sum(text in line for line in self.lines) < count:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise AssertionError(f"{' '.join(self.args)}: fewer than {count} lines with "
                                     f"{text!r} within {timeout}s; output:\n"
                                     + "\n".join(self.lines[-60:]))
            try:
                self._q.get(timeout=min(remaining, 0.5))
            except queue.Empty:
                if self.popen.poll() is not None and self._q.empty():
                    timeout = 0.0

    def output(self) -> str:
        return "\n".join(self.lines)

    def alive(self) -> bool:
        return self.popen.poll() is None

    def stop(self, timeout: float = 10.0) -> int | None:
        if self.popen.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.killpg(self.popen.pid, signal.SIGTERM)
            try:
                self.popen.wait(timeout=timeout)
            except subprocess.TimeoutExpired:
                os.killpg(self.popen.pid, signal.SIGKILL)
                self.popen.wait(timeout=5)
        return self.popen.returncode

    def kill9(self) -> None:
        if self.popen.poll() is None:
            os.killpg(self.popen.pid, signal.SIGKILL)
            self.popen.wait(timeout=5)


def hexapod(*args: str, env: dict[str, str] | None = None) -> Proc:
    """Run ``hexapod ARGS`` with the interpreter running the tests."""
    return Proc([sys.executable, "-m", "tools.cli", *args], env=env)


class Teleop(Proc):
    """``hexapod teleop ARGS`` with its stdin a pipe the test types into."""

    def __init__(self, *args: str, env: dict[str, str] | None = None) -> None:
        super().__init__([sys.executable, "-m", "tools.cli", "teleop", *args], env=env,
                         stdin=True)

    def type(self, keys: str) -> None:
        assert self.popen.stdin is not None
        self.popen.stdin.write(keys)
        self.popen.stdin.flush()


# --- process trees (Linux /proc) -------------------------------------------------------


def _stat(pid: int) -> tuple[str, int, int] | None:
    """(state, ppid, pgrp) of a process, or None if it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except (FileNotFoundError, ProcessLookupError):
        return None
    fields = text[text.rindex(")") + 2:].split()  # after "pid (comm) "
    return fields[0], int(fields[1]), int(fields[2])


def _all_pids() -> list[int]:
    return [int(d) for d in os.listdir("/proc") if d.isdigit()]


def children(pid: int) -> list[int]:
    """The live (non-zombie) direct children of ``pid``."""
    found = []
    for p in _all_pids():
        st = _stat(p)
        if st is not None and st[1] == pid and st[0] != "Z":
            found.append(p)
    return sorted(found)


def group_members(pgids: set[int]) -> list[int]:
    """Live (non-zombie) processes in any of the process groups ``pgids``."""
    found = []
    for p in _all_pids():
        st = _stat(p)
        if st is not None and st[2] in pgids and st[0] != "Z":
            found.append(p)
    return sorted(found)


class ExitWatch:
    """Waits for processes (not only our children) to exit, on pidfds: an event."""

    def __init__(self, pids: list[int]) -> None:
        self.fds: dict[int, int] = {}
        for pid in pids:
            with contextlib.suppress(ProcessLookupError):
                self.fds[pid] = os.pidfd_open(pid)

    def wait(self, timeout: float) -> list[int]:
        """Block until all have exited or ``timeout``; returns those still running."""
        deadline = time.monotonic() + timeout
        pending = dict(self.fds)
        poller = select.poll()
        for fd in pending.values():
            poller.register(fd, select.POLLIN)
        while pending:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                break
            for fd, _ev in poller.poll(remaining * 1000):
                pid = next(p for p, f in pending.items() if f == fd)
                poller.unregister(fd)
                del pending[pid]
        return sorted(pending)

    def close(self) -> None:
        for fd in self.fds.values():
            os.close(fd)
        self.fds.clear()
