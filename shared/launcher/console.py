"""The operator console: a web page the orchestrating launcher serves while it runs a test.

What it shows: every service's liveliness, host and lifecycle state with the counters that
matter (overruns, malformed and stale messages, safe-state entries); live plots of the force
reference in use against the measured force, x_P with its prediction and x_N, and the loop
latency with the horizons; the launcher's phases and messages; the verdict and a link to the
report when the run has ended. What it does: arm, start and stop the test when the launcher
runs in operator mode (``rthm launch --console``), and an E-STOP that is always on the page
and bound to the space bar and the Escape key.

How it stays out of the loop's way: the launcher's session is the deployment's router, and a
Python callback there holds up the routing of its message. The console takes its samples from
Zenoh ring channels of one message each (kept in Rust, no Python callback), read by one thread
:data:`SAMPLE_RATE` times a second; the browser asks for what is new a few times a second.
Everything comes from the standard library and the page is one file of the package: it needs
no internet.

Access: every request but the page itself carries the console's token (printed with its
address); commands are POSTs with the token in a header, which another site's page cannot send.
The address is loopback unless ``--console ADDRESS:PORT`` says otherwise.
"""

from __future__ import annotations

import hmac
import http.server
import json
import logging
import math
import secrets
import socket
import threading
import time
from collections import deque
from importlib import resources
from pathlib import Path
from typing import Any, Protocol
from urllib.parse import parse_qs, quote, urlparse

import zenoh

from rthm.config import ConfigError
from rthm.results.output import strict_json
from rthm.transport import messages
from rthm.transport.bus import take

log = logging.getLogger("rthm.console")

SAMPLE_RATE = 50.0  # Hz: points a second in the live plots
KEEP = 60.0  # s of points kept for a page that opens late
STATUS_EVERY = 2.0  # s between the status queries of the services
COMMANDS = ("arm", "start", "stop", "estop")
REPORT_FILES = (".html", ".png", ".json", ".csv")  # what /report/ serves from the run folder


class Operated(Protocol):
    """What the console needs of its launcher."""

    def console_state(self) -> dict[str, Any]: ...

    def request(self, command: str, who: str) -> str: ...

    def service_status(self) -> dict[str, dict[str, Any]]: ...


def parse_address(text: str) -> tuple[str, int]:
    """``PORT``, ``HOST:PORT`` or ``HOST`` (port 8470) → (host, port); ConfigError otherwise."""
    if text.count(":") > 1 and not text.startswith("["):  # a bare IPv6 address
        return text, 8470
    host, sep, port = text.rpartition(":")
    if not sep:
        host, port = (text, "8470") if not text.isdigit() else ("127.0.0.1", text)
    host = host.strip("[]") or "127.0.0.1"
    try:
        number = int(port)
    except ValueError:
        raise ConfigError(f"--console {text!r}: the port must be a number") from None
    if not 0 <= number <= 65535:
        raise ConfigError(f"--console {text!r}: the port must be 0–65535")
    return host, number


def is_loopback(host: str) -> bool:
    return host in ("localhost", "::1") or host.startswith("127.")


class Sampler:
    """The live series: one point every 1/:data:`SAMPLE_RATE` s from the newest ``predicted``,
    ``force_ref``, ``motor_cmd`` and ``latency`` messages (ring channels of one message)."""

    STREAMS = ("predicted", "force_ref", "motor_cmd", "latency")

    def __init__(self, session: Any, rig: str) -> None:
        self.subs = {s: session.declare_subscriber(messages.STREAMS[s].key(rig),
                                                   zenoh.handlers.RingChannel(1))
                     for s in self.STREAMS}
        self.newest: dict[str, dict[str, Any]] = {}
        self.points: deque[list[float]] = deque(maxlen=int(KEEP * SAMPLE_RATE))
        self.seq = 0
        self.lock = threading.Lock()
        self._stop = threading.Event()
        self.thread = threading.Thread(target=self._run, name="console-sampler", daemon=True)

    def start(self) -> None:
        self.thread.start()

    def close(self) -> None:
        self._stop.set()
        if self.thread.is_alive():
            self.thread.join(timeout=2.0)
        for sub in self.subs.values():
            try:
                sub.undeclare()
            except Exception:  # the session may be closed already
                pass

    def _run(self) -> None:
        last_t = -math.inf
        while not self._stop.wait(1.0 / SAMPLE_RATE):
            for stream, sub in self.subs.items():
                samples = take(sub, 1)  # a ring of one: the newest
                if samples is None:
                    return
                try:
                    for sample in samples:
                        self.newest[stream] = messages.decode(stream,
                                                              sample.payload.to_bytes())
                except messages.DecodeError:
                    continue  # the services count it; a plot just skips it
            pred = self.newest.get("predicted")
            if pred is None or pred["t"] <= last_t:
                continue
            last_t = pred["t"]
            ref = self.newest.get("force_ref", {})
            cmd = self.newest.get("motor_cmd", {})
            lat = self.newest.get("latency", {})
            nan = math.nan
            point = [pred["t"], cmd.get("force_ref", nan), pred["force_meas"], pred["x_P_hat"],
                     pred["x_pred"], pred["t"] + pred["horizon_sub"], ref.get("x_N", nan),
                     1e3 * lat.get("latency", nan), 1e3 * pred["horizon"],
                     1e3 * pred["horizon_sub"]]
            with self.lock:
                self.seq += 1
                self.points.append([self.seq, *point])

    def since(self, seq: int, limit: int = 4000) -> list[list[float]]:
        with self.lock:
            newer = [p for p in self.points if p[0] > seq]
        return newer[-limit:]


SERIES = ("seq", "t", "force_ref", "force_meas", "x_P", "x_pred", "t_pred", "x_N",
          "latency_ms", "horizon_ms", "horizon_sub_ms")
"""The columns of a point of /api/series."""


class Console:
    """The HTTP server of the page and its API, for one launcher."""

    def __init__(self, launcher: Operated, *, host: str = "127.0.0.1", port: int = 8470,
                 out: Path, token: str | None = None) -> None:
        self.launcher = launcher
        self.out = out
        self.token = token or secrets.token_urlsafe(16)
        self.sampler: Sampler | None = None
        self.closed = threading.Event()  # the page's Close button, after the run
        self.last_poll = time.monotonic()  # a page asked for the state (the armed dead man)
        self.polled = False  # a page has asked at all
        if token is not None and len(token) < 16:
            raise ConfigError("--console-token must be at least 16 characters")
        self.status: dict[str, dict[str, Any]] = {}
        self._status_at = -math.inf
        self._status_lock = threading.Lock()
        self.page = resources.files("rthm.launcher").joinpath("console.html").read_bytes()
        console = self

        class Handler(http.server.BaseHTTPRequestHandler):
            server_version = "rthm-console"
            timeout = 10  # s: an idle connection does not hold a thread for ever

            def log_message(self, format: str, *args: Any) -> None:
                log.debug("%s %s", self.address_string(), format % args)

            def do_GET(self) -> None:
                console._get(self)

            def do_POST(self) -> None:
                console._post(self)

        server_class = http.server.ThreadingHTTPServer
        if ":" in host:  # IPv6
            class Server6(http.server.ThreadingHTTPServer):
                address_family = socket.AF_INET6
            server_class = Server6
        try:
            self.server = server_class((host, port), Handler)
        except OSError as exc:
            raise ConfigError(f"the console cannot listen on {host}:{port}: {exc.strerror} "
                              "(another console or program has it: --console HOST:PORT)"
                              ) from None
        self.server.daemon_threads = True
        self.host, self.port = host, self.server.server_address[1]
        self.thread = threading.Thread(target=self.server.serve_forever, name="console-http",
                                       daemon=True)

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/?token={quote(self.token, safe='')}"

    def start(self) -> None:
        self.thread.start()

    def attach(self, session: Any, rig: str) -> None:
        """Start the live series on the launcher's session."""
        self.sampler = Sampler(session, rig)
        self.sampler.start()

    def detach(self) -> None:
        """The session is closing: the live series end (the page and the report stay)."""
        if self.sampler is not None:
            self.sampler.close()

    def close(self) -> None:
        self.detach()
        self.server.shutdown()
        self.server.server_close()

    # -- requests --------------------------------------------------------------------------
    def _authorized(self, handler: Any, query: dict[str, list[str]]) -> bool:
        given = handler.headers.get("X-Rthm-Token") or (query.get("token") or [""])[0]
        return hmac.compare_digest(given.encode(), self.token.encode())

    def _send(self, handler: Any, code: int, body: bytes, kind: str) -> None:
        try:
            handler.send_response(code)
            handler.send_header("Content-Type", kind)
            handler.send_header("Content-Length", str(len(body)))
            handler.send_header("Cache-Control", "no-store")
            handler.send_header("X-Content-Type-Options", "nosniff")
            handler.send_header("Referrer-Policy", "no-referrer")
            handler.end_headers()
            handler.wfile.write(body)
        except OSError:  # the browser went away
            pass

    def _json(self, handler: Any, code: int, data: Any) -> None:
        self._send(handler, code, json.dumps(data, allow_nan=False,
                                             default=str).encode(), "application/json")

    def _get(self, handler: Any) -> None:
        url = urlparse(handler.path)
        query = parse_qs(url.query)
        if url.path in ("/", "/index.html"):
            # the page itself holds nothing: it reads the token from its own address
            self._send(handler, 200, self.page, "text/html; charset=utf-8")
            return
        if not self._authorized(handler, query):
            self._json(handler, 403, {"error": "this console needs its token (see the address "
                                               "the launcher printed)"})
            return
        if url.path == "/api/state":
            self._json(handler, 200, strict_json(self.state()))
        elif url.path == "/api/series":
            try:
                seq = int((query.get("since") or ["0"])[0])
            except ValueError:
                self._json(handler, 400, {"error": "since must be a whole number"})
                return
            points = self.sampler.since(seq) if self.sampler is not None else []
            self._json(handler, 200, {"columns": SERIES, "points": strict_json(points)})
        elif url.path.startswith("/report/"):
            self._report_file(handler, url.path[len("/report/"):])
        else:
            self._json(handler, 404, {"error": f"no such page: {url.path}"})

    def _report_file(self, handler: Any, name: str) -> None:
        """A file the run's report wrote (report.html, its PNGs), nothing else."""
        path = self.out / name
        if "/" in name or name.startswith(".") or path.suffix not in REPORT_FILES \
                or not path.is_file():
            self._json(handler, 404, {"error": f"no report file {name!r} (yet)"})
            return
        kind = {".html": "text/html; charset=utf-8", ".png": "image/png",
                ".json": "application/json", ".csv": "text/csv"}[path.suffix]
        self._send(handler, 200, path.read_bytes(), kind)

    def _post(self, handler: Any) -> None:
        url = urlparse(handler.path)
        if not self._authorized(handler, {}):  # a header only: no form of another site
            self._json(handler, 403, {"error": "commands need the console's token header"})
            return
        if url.path == "/api/close":
            # the answer first: the launcher shuts the server down once it sees the event
            self._json(handler, 200, {"ok": True, "message": "console closing"})
            self.closed.set()
            return
        command = url.path.removeprefix("/api/")
        if command not in COMMANDS:
            self._json(handler, 404, {"error": f"no command {command!r}"})
            return
        who = f"console@{handler.client_address[0]}"
        answer = self.launcher.request(command, who)
        ok = not answer.startswith("refused")
        self._json(handler, 200 if ok else 409, {"ok": ok, "message": answer})

    def state(self) -> dict[str, Any]:
        now = time.monotonic()
        self.last_poll, self.polled = now, True
        if now - self._status_at >= STATUS_EVERY and self._status_lock.acquire(blocking=False):
            try:  # one page's request asks the services; the others take the last answers
                self._status_at = now
                self.status = self.launcher.service_status()
            finally:
                self._status_lock.release()
        return {**self.launcher.console_state(), "status": self.status}
