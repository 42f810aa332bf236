"""The one process supervisor (rthm.launcher.processes.Processes) of the launcher and the
latency benchmark: SIGTERM first, SIGKILL when the time is up, only the PIDs it started."""

from __future__ import annotations

import signal
import time
from pathlib import Path

from rthm.launcher.processes import Processes

STUBBORN = ("import signal, sys, time; signal.signal(signal.SIGTERM, signal.SIG_IGN); "
            "print('up', flush=True); time.sleep(60)")
POLITE = "import time; print('up', flush=True); time.sleep(60)"
QUICK = "import time; time.sleep(0.2)"


def _up(log: Path) -> None:
    until = time.monotonic() + 20.0
    while "up" not in (log.read_text() if log.exists() else "") and time.monotonic() < until:
        time.sleep(0.02)


def test_sigterm_first_then_sigkill_for_one_that_ignores_it(tmp_path: Path) -> None:
    kids = Processes()
    for name, code in (("polite", POLITE), ("stubborn", STUBBORN)):
        kids.spawn(name, ["-c", code], tmp_path / f"{name}.log")
    for name in ("polite", "stubborn"):
        _up(tmp_path / f"{name}.log")
    start = time.monotonic()
    kids.terminate(["polite", "stubborn"], timeout=1.0)
    took = time.monotonic() - start
    assert kids.procs["polite"].returncode == -signal.SIGTERM
    assert kids.procs["stubborn"].returncode == -signal.SIGKILL  # only after the timeout
    assert 0.9 <= took < 10.0
    assert kids.running(kids.procs) == []
    kids.close()
    assert (tmp_path / "polite.log").read_text().strip() == "up"


def test_patience_lets_a_process_end_by_itself(tmp_path: Path) -> None:
    kids = Processes()
    kids.spawn("quick", ["-c", QUICK], tmp_path / "quick.log")
    kids.terminate(["quick"], timeout=1.0, patience=10.0)
    assert kids.procs["quick"].returncode == 0  # it ended on its own, no signal sent
    kids.terminate(["quick", "unknown"], timeout=1.0)  # already gone, or never started: no-op
    kids.close()


def test_a_stopped_process_is_continued_and_ends_on_its_sigterm(tmp_path: Path) -> None:
    """SIGSTOPped (a hung service, a debugger's halt), SIGTERM alone stays pending until the
    SIGKILL; with SIGCONT after it the process ends by its own handler, before the timeout."""
    handler = ("import signal, sys, time\n"
               "def bye(*_):\n    print('terminated', flush=True); sys.exit(3)\n"
               "signal.signal(signal.SIGTERM, bye); print('up', flush=True); time.sleep(60)")
    kids = Processes()
    kids.spawn("stopped", ["-c", handler], tmp_path / "stopped.log")
    _up(tmp_path / "stopped.log")
    kids.procs["stopped"].send_signal(signal.SIGSTOP)
    start = time.monotonic()
    kids.terminate(["stopped"], timeout=20.0)
    assert kids.procs["stopped"].returncode == 3  # its handler ran: not the SIGKILL
    assert time.monotonic() - start < 10.0
    kids.close()
    assert (tmp_path / "stopped.log").read_text().split() == ["up", "terminated"]
