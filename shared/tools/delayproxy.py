"""A user-space delay injector: a TCP proxy that holds every chunk for a set delay.

The kernel here has no ``netem``, so network delay between two Zenoh endpoints is injected in
user space: the proxy accepts connections on ``listen``, opens one connection to ``target`` for
each, and forwards bytes both ways, delivering each chunk read from one side at

    t_deliver,k = max(t_deliver,k−1, t_arrival,k + max(0, d + n_k)),   n_k ~ N(0, σ²)

with ``d`` the delay and ``σ`` the jitter of one direction [s] (``σ = 0``: no noise). The max
with the previous delivery keeps bytes in order within a direction: jitter stretches gaps,
never reorders. A delay changed at run time applies to chunks that arrive afterwards. The
noise comes from one ``random.Random(seed)`` per proxy, drawn in arrival order.

When one side closes (or resets) its connection, the proxy delivers what that side sent, then
closes the other side (after the same delay: an end of stream travels like data) and drops
anything still queued towards the side that left.

The event loop runs in a background thread on a ``select()`` selector: its timeouts have
microsecond resolution, where ``epoll``'s are rounded up to the next millisecond, which would
add up to 1 ms to every chunk. One connection costs two file descriptors; ``select()`` stops at
descriptor 1024, plenty for the few links of a test::

    with DelayProxy(("127.0.0.1", 0), ("127.0.0.1", 7447), delay=0.010) as proxy:
        ...  # clients connect to proxy.port
        proxy.delay = 0.025

``rthm proxy --listen HOST:PORT --target HOST:PORT --delay S [--jitter S]`` runs one in the
foreground until SIGINT/SIGTERM (``python -m rthm.tools.delayproxy`` takes the same options).
"""

from __future__ import annotations

import argparse
import asyncio
import collections
import math
import random
import selectors
import signal
import socket
import sys
import threading
from types import FrameType, TracebackType
from typing import Any

from rthm.config import ConfigError

Address = tuple[str, int]


def delivery_time(previous: float, arrival: float, delay: float, noise: float = 0.0) -> float:
    """When to deliver a chunk [s]: ``max(previous, arrival + max(0, delay + noise))``.

    Never before the chunk arrived, never before the chunk ahead of it (order within a
    direction is kept).
    """
    return max(previous, arrival + max(0.0, delay + noise))


def _check_seconds(name: str, value: float) -> float:
    value = float(value)
    if not (math.isfinite(value) and value >= 0.0):
        raise ValueError(f"{name} must be a finite number of seconds >= 0 (got {value})")
    return value


class _Direction:
    """One direction of a link: a queue of (delivery time, bytes or None for end of stream)."""

    def __init__(self, proxy: DelayProxy, link: _Link, *, upstream: bool) -> None:
        self.proxy = proxy
        self.link = link
        self.upstream = upstream  # client -> target
        self.queue: collections.deque[tuple[float, bytes | None]] = collections.deque()
        self.last = -math.inf  # delivery time of the previous chunk
        self.timer: asyncio.TimerHandle | None = None
        self.ended = False  # end of stream queued

    def destination(self) -> asyncio.Transport | None:
        return self.link.target if self.upstream else self.link.client

    def push(self, data: bytes | None) -> None:
        if self.ended or self.link.closed:
            return
        loop = self.proxy.loop
        noise = self.proxy.rng.gauss(0.0, self.proxy.jitter) if self.proxy.jitter > 0 else 0.0
        self.last = delivery_time(self.last, loop.time(), self.proxy.delay, noise)
        self.queue.append((self.last, data))
        self.ended = data is None
        if self.timer is None:
            self.timer = loop.call_at(self.queue[0][0], self.flush)

    def flush(self) -> None:
        """Deliver every chunk that is due; re-arm the timer for the next one."""
        self.timer = None
        loop = self.proxy.loop
        dest = self.destination()
        if dest is None:  # the target connection is not open yet: flushed on connect
            return
        now = loop.time()
        while self.queue and self.queue[0][0] <= now:
            due, data = self.queue.popleft()
            if data is None:
                self.link.close()
                return
            if not dest.is_closing():
                self.proxy._count(self.upstream, len(data), now - due)
                dest.write(data)
        if self.queue:
            self.timer = loop.call_at(self.queue[0][0], self.flush)

    def cancel(self) -> None:
        if self.timer is not None:
            self.timer.cancel()
            self.timer = None
        self.queue.clear()


class _Link:
    """One proxied connection: the accepted client side and the side opened to the target."""

    def __init__(self, proxy: DelayProxy) -> None:
        self.proxy = proxy
        self.client: asyncio.Transport | None = None
        self.target: asyncio.Transport | None = None
        self.up = _Direction(proxy, self, upstream=True)
        self.down = _Direction(proxy, self, upstream=False)
        self.closed = False
        self.connecting: asyncio.Task[Any] | None = None

    def close(self) -> None:
        """Close both sides (each flushes what the kernel has not yet taken)."""
        if self.closed:
            return
        self.closed = True
        self.up.cancel()
        self.down.cancel()
        if self.connecting is not None and not self.connecting.done():
            self.connecting.cancel()
        for transport in (self.client, self.target):
            if transport is not None:
                transport.close()
        self.proxy._links.discard(self)

    def abort(self) -> None:
        for transport in (self.client, self.target):
            if transport is not None:
                transport.abort()
        self.close()


class _End(asyncio.Protocol):
    """The protocol of either side of a link; ``upstream`` is the direction it feeds."""

    def __init__(self, link: _Link, *, upstream: bool) -> None:
        self.link = link
        self.feeds = link.up if upstream else link.down
        self.transport: asyncio.Transport | None = None

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        assert isinstance(transport, asyncio.Transport)
        self.transport = transport
        sock = transport.get_extra_info("socket")
        if sock is not None:
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)

    def data_received(self, data: bytes) -> None:
        self.feeds.push(data)

    def eof_received(self) -> bool:
        self.feeds.push(None)
        return True  # keep the transport open until the end of stream is delivered

    def connection_lost(self, exc: Exception | None) -> None:
        self.feeds.push(None)

    # back-pressure: when the other side's kernel buffer is full, stop reading this side
    def pause_writing(self) -> None:
        source = self.link.target if self.feeds.upstream else self.link.client
        if source is not None and not source.is_closing():
            source.pause_reading()

    def resume_writing(self) -> None:
        source = self.link.target if self.feeds.upstream else self.link.client
        if source is not None and not source.is_closing():
            source.resume_reading()


class _ClientEnd(_End):
    def __init__(self, proxy: DelayProxy) -> None:
        link = _Link(proxy)
        super().__init__(link, upstream=True)
        proxy._links.add(link)

    def connection_made(self, transport: asyncio.BaseTransport) -> None:
        super().connection_made(transport)
        self.link.client = self.transport
        self.link.proxy.counters["connections"] += 1
        self.link.connecting = self.link.proxy.loop.create_task(self._connect())

    async def _connect(self) -> None:
        link = self.link
        proxy = link.proxy
        host, port = proxy.target
        try:
            transport, _ = await proxy.loop.create_connection(
                lambda: _End(link, upstream=False), host, port)
        except OSError:
            proxy.counters["refused"] += 1
            link.close()
            return
        assert isinstance(transport, asyncio.Transport)
        link.target = transport
        if link.closed:
            transport.close()
            return
        link.up.flush()  # chunks that came due while connecting


class DelayProxy:
    """A TCP proxy from ``listen`` to ``target`` that delays each direction (see module doc).

    Parameters
    ----------
    listen : (host, port) to accept on; port 0 picks a free one (read it from :attr:`port`)
    target : (host, port) every accepted connection is forwarded to
    delay : delay added in each direction [s]
    jitter : standard deviation of the Gaussian noise on the delay [s]
    seed : seed of the noise generator
    """

    def __init__(self, listen: Address, target: Address, *, delay: float = 0.010,
                 jitter: float = 0.0, seed: int = 0) -> None:
        self.listen = (str(listen[0]), int(listen[1]))
        self.target = (str(target[0]), int(target[1]))
        self._delay = _check_seconds("delay", delay)
        self._jitter = _check_seconds("jitter", jitter)
        self.seed = int(seed)
        self.rng = random.Random(self.seed)
        self.counters = {"connections": 0, "refused": 0, "bytes_up": 0, "bytes_down": 0}
        self._links: set[_Link] = set()
        self._lateness: collections.deque[float] = collections.deque(maxlen=10000)
        self._lock = threading.Lock()
        self._thread: threading.Thread | None = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self._port = 0
        self.loop: asyncio.AbstractEventLoop  # made by start(), used only by its thread
        self._server: asyncio.Server | None = None

    # -- settings (safe to change from any thread) -----------------------------------------
    @property
    def delay(self) -> float:
        """Delay added in each direction [s]; applies to chunks arriving after a change."""
        return self._delay

    @delay.setter
    def delay(self, value: float) -> None:
        self._delay = _check_seconds("delay", value)

    @property
    def jitter(self) -> float:
        """Standard deviation of the delay's Gaussian noise [s]."""
        return self._jitter

    @jitter.setter
    def jitter(self, value: float) -> None:
        self._jitter = _check_seconds("jitter", value)

    @property
    def port(self) -> int:
        """The port the proxy listens on (the chosen one when ``listen`` asked for 0)."""
        if not self._ready.is_set() or self._error is not None:
            raise RuntimeError("the proxy is not listening (call start())")
        return self._port

    @property
    def bytes_up(self) -> int:
        """Bytes delivered client → target."""
        return self.counters["bytes_up"]

    @property
    def bytes_down(self) -> int:
        """Bytes delivered target → client."""
        return self.counters["bytes_down"]

    def lateness(self) -> dict[str, float]:
        """How much later than scheduled the latest chunks went out [s]: median, p99, max
        over the last 10 000 (the proxy's own error on top of the delay; nan before any)."""
        with self._lock:
            late = sorted(self._lateness)
        if not late:
            return {"median": math.nan, "p99": math.nan, "max": math.nan}
        return {"median": late[len(late) // 2], "p99": late[min(len(late) - 1,
                                                                 int(0.99 * len(late)))],
                "max": late[-1]}

    def _count(self, upstream: bool, n: int, late: float) -> None:
        with self._lock:
            self.counters["bytes_up" if upstream else "bytes_down"] += n
            self._lateness.append(late)

    # -- lifecycle -------------------------------------------------------------------------
    def start(self) -> DelayProxy:
        """Listen and serve from a background thread; raises OSError if it cannot listen."""
        if self._thread is not None:
            raise RuntimeError("the proxy was already started")
        self.loop = asyncio.SelectorEventLoop(selectors.SelectSelector())
        self._thread = threading.Thread(target=self._run, name="rthm-delayproxy", daemon=True)
        self._thread.start()
        self._ready.wait()
        if self._error is not None:
            self._thread.join()
            raise self._error
        return self

    def stop(self, timeout: float = 5.0) -> None:
        """Close the listener and every link, end the thread (within ``timeout`` [s])."""
        thread = self._thread
        if thread is None or not thread.is_alive():
            return
        self.loop.call_soon_threadsafe(self.loop.stop)
        thread.join(timeout)

    def __enter__(self) -> DelayProxy:
        return self if self._thread is not None else self.start()

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.stop()

    def _run(self) -> None:
        loop = self.loop
        asyncio.set_event_loop(loop)
        host, port = self.listen
        try:
            self._server = loop.run_until_complete(
                loop.create_server(lambda: _ClientEnd(self), host, port))
            self._port = int(self._server.sockets[0].getsockname()[1])
        except OSError as exc:
            self._error = exc
            self._ready.set()
            loop.close()
            return
        self._ready.set()
        try:
            loop.run_forever()
        finally:
            self._server.close()
            for link in list(self._links):
                link.abort()
            pending = [t for t in asyncio.all_tasks(loop) if not t.done()]
            for task in pending:
                task.cancel()
            loop.run_until_complete(asyncio.gather(*pending, return_exceptions=True))
            loop.run_until_complete(self._server.wait_closed())
            loop.close()


# -- command line --------------------------------------------------------------------------
def parse_address(text: str) -> Address:
    """``HOST:PORT`` (or a Zenoh locator ``tcp/HOST:PORT``; IPv6 as ``[::1]:PORT``)."""
    raw = text.removeprefix("tcp/")
    host, sep, port = raw.rpartition(":")
    host = host.strip("[]")
    if not sep or not host or not port.isdigit() or not 0 <= int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT (got {text!r})")
    return host, int(port)


def add_parser(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``proxy``: the delay injector in the foreground."""
    sp = subparsers.add_parser(
        "proxy", help="TCP delay injector between two Zenoh endpoints",
        description="Forward TCP connections from --listen to --target, delaying each direction "
                    "by --delay seconds (plus Gaussian --jitter, never reordering); stop on "
                    "Ctrl-C or SIGTERM.")
    sp.add_argument("--listen", required=True, type=parse_address, metavar="HOST:PORT",
                    help="address to accept on, e.g. 127.0.0.1:7448")
    sp.add_argument("--target", required=True, type=parse_address, metavar="HOST:PORT",
                    help="address to forward to, e.g. the router at 127.0.0.1:7447")
    sp.add_argument("--delay", required=True, type=float, metavar="S",
                    help="delay added in each direction [s]")
    sp.add_argument("--jitter", type=float, default=0.0, metavar="S",
                    help="standard deviation of the delay's Gaussian noise [s] (default 0)")
    sp.add_argument("--seed", type=int, default=0, help="seed of the noise (default 0)")
    sp.set_defaults(func=cmd_proxy)


def cmd_proxy(args: argparse.Namespace) -> int:
    """Run a proxy until SIGINT/SIGTERM; print the address, then the byte counts."""
    stop = threading.Event()

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if stop.is_set():
            raise SystemExit(128 + signum)  # second signal: leave now
        stop.set()

    try:
        proxy = DelayProxy(args.listen, args.target, delay=args.delay, jitter=args.jitter,
                           seed=args.seed)
    except ValueError as exc:
        raise ConfigError(f"proxy: {exc}") from None
    previous: dict[int, Any] = {
        s: signal.signal(s, on_signal) for s in (signal.SIGINT, signal.SIGTERM)}
    try:
        try:
            proxy.start()
        except OSError as exc:
            raise ConfigError(f"proxy: cannot listen on {args.listen[0]}:{args.listen[1]}: "
                              f"{exc.strerror or exc}") from None
        with proxy:
            print(f"rthm proxy: {proxy.listen[0]}:{proxy.port} -> {proxy.target[0]}:"
                  f"{proxy.target[1]}, delay {1e3 * proxy.delay:g} ms each way, jitter "
                  f"{1e3 * proxy.jitter:g} ms; Ctrl-C or SIGTERM to stop", flush=True)
            while not stop.wait(0.2):
                pass
        c, late = proxy.counters, proxy.lateness()
        print(f"rthm proxy: {c['connections']} connection(s), {c['bytes_up']} bytes up, "
              f"{c['bytes_down']} bytes down; late by {1e3 * late['median']:.2f} ms median, "
              f"{1e3 * late['max']:.2f} ms max", flush=True)
        return 0
    finally:
        for s, h in previous.items():
            signal.signal(s, h)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="rthm")
    add_parser(parser.add_subparsers(dest="command", required=True))
    args = parser.parse_args(["proxy", *(sys.argv[1:] if argv is None else argv)])
    try:
        return int(args.func(args))
    except ConfigError as exc:
        print(f"rthm: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    raise SystemExit(main())


__all__ = ["DelayProxy", "add_parser", "cmd_proxy", "delivery_time", "parse_address"]
