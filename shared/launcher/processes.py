"""Child processes ended by their PIDs: the launcher's services and the latency benchmark's
children (one supervisor for both)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import IO, Any


class Processes:
    """Named ``python ARGV`` children, each writing its stdout and stderr to its own log file.

    :meth:`terminate` ends a set of them together: SIGTERM and SIGCONT to each still running (a
    service makes its output safe and closes its session; a stopped one is continued to do so),
    then SIGKILL to any still there when the time is up. Only these PIDs are signalled, never a
    process group or a name.
    """

    def __init__(self) -> None:
        self.procs: dict[str, subprocess.Popen[bytes]] = {}
        self._logs: dict[str, IO[bytes]] = {}

    def spawn(self, name: str, argv: list[str], log: Path, *,
              env: Mapping[str, str] | None = None, **popen: Any) -> subprocess.Popen[bytes]:
        """Start ``sys.executable ARGV`` as ``name``; its output goes to ``log``."""
        handle = log.open("wb")
        self._logs[name] = handle
        self.procs[name] = subprocess.Popen([sys.executable, *argv], stdout=handle,
                                            stderr=subprocess.STDOUT, env=env, **popen)
        return self.procs[name]

    def running(self, names: Iterable[str]) -> list[str]:
        return [n for n in names if n in self.procs and self.procs[n].poll() is None]

    def terminate(self, names: Iterable[str], timeout: float, *, patience: float = 0.0) -> None:
        """End ``names``: up to ``patience`` s for them to end by themselves, then SIGTERM,
        then SIGKILL for those still running ``timeout`` s after it."""
        names = [n for n in names if n in self.procs]
        deadline = time.monotonic() + patience
        for name in names:
            p = self.procs[name]
            if p.poll() is None and patience > 0:
                try:
                    p.wait(max(deadline - time.monotonic(), 0.0))
                except subprocess.TimeoutExpired:
                    pass
        for name in self.running(names):
            self.procs[name].send_signal(signal.SIGTERM)
            # as systemd does: a stopped process (SIGSTOP, a debugger's halt) would hold its
            # SIGTERM pending until the SIGKILL; continued, it ends as a running one does
            self.procs[name].send_signal(signal.SIGCONT)
        deadline = time.monotonic() + timeout
        for name in names:
            p = self.procs[name]
            try:
                p.wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()

    def close(self) -> None:
        """Close the log files (the processes are ended by :meth:`terminate`)."""
        for handle in self._logs.values():
            handle.close()
        self._logs.clear()
