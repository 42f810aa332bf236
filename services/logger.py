"""Logger: every stream of the rig into MCAP, payloads untouched (DESIGN §6).

The Zenoh callback only enqueues (with the receive time); the log writer's thread writes,
flushes each drain and fsyncs about once a second. It runs until SIGTERM, so that it records
the other services' shutdown.

A test whose data cannot be kept is not worth running on: when the writer meets an error (a
full disk, an I/O error), the logger logs the cause and exits 1 within ``CHECK_PERIOD``; the
launcher then e-stops the test (the rig made safe) and reports the data logged up to then,
marked incomplete.
"""

from __future__ import annotations

import logging
import time
from pathlib import Path
from typing import Any

from rthm.config import to_toml
from rthm.logs.writer import LogWriter, run_metadata
from rthm.transport.bus import Service, main_for

log = logging.getLogger("rthm.logger")


class LoggerService(Service):
    name = "logger"

    def setup(self) -> None:
        out = Path(self.settings.out)
        self.writer = LogWriter(
            out / "log" / "run",
            metadata=run_metadata(config_toml=to_toml(self.config.to_dict()),
                                  extra={"rig": self.settings.rig, "service": "logger",
                                         "run": self.settings.run}),
        )
        writer = self.writer

        def store(sample: Any) -> None:
            writer.enqueue(str(sample.key_expr), sample.payload.to_bytes(), time.time_ns())

        self._subs.append(self.session.declare_subscriber(f"rthm/{self.settings.rig}/**", store))
        self.state = "running"

    CHECK_PERIOD = 0.1  # s between looks at the writer's health

    def loop_once(self) -> bool:
        self.stop.wait(self.CHECK_PERIOD)
        error = self.writer.error
        if error is not None:
            self.crashed = True  # exit 1: the launcher stops the test and names this cause
            self.state = "failed"
            files = self.writer.files
            log.error("logger: cannot write the log to %s: %s",
                      files[-1] if files else self.settings.out, _describe(error))
            return False
        return not self.stop.is_set()

    def close(self) -> None:
        if hasattr(self, "writer"):
            try:
                self.writer.close()
            except Exception as exc:  # already reported if the loop saw it; else say it here
                if not self.crashed:
                    log.error("logger: the log could not be finished: %s", _describe(exc))
                self.crashed = True

    def status(self) -> dict[str, object]:
        writer = getattr(self, "writer", None)
        return {"log": writer.stats() if writer else {}}


def _describe(exc: BaseException) -> str:
    """``No space left on device`` rather than ``OSError(28, ...)``."""
    if isinstance(exc, OSError) and exc.strerror:
        return exc.strerror if exc.filename is None else f"{exc.strerror}: {exc.filename}"
    return f"{type(exc).__name__}: {exc}"


def main(argv: list[str] | None = None) -> int:
    return main_for(LoggerService, argv)


if __name__ == "__main__":
    raise SystemExit(main())
