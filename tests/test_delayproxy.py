"""The user-space delay injector (rthm.tools.delayproxy) with an echo server on loopback."""

from __future__ import annotations

import itertools
import random
import socket
import statistics
import subprocess
import sys
import threading
import time
from collections.abc import Iterator

import pytest

from rthm.tools.delayproxy import DelayProxy, delivery_time, parse_address

# wall-clock timing: run with the other real-time tests, alone after the rest (make test)
pytestmark = [pytest.mark.zenoh, pytest.mark.alone]


class EchoServer:
    """A threaded TCP echo server on a free loopback port."""

    def __init__(self) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.port = self.sock.getsockname()[1]
        self.threads: list[threading.Thread] = []
        self.accepted = threading.Thread(target=self._accept, daemon=True)
        self.accepted.start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            t = threading.Thread(target=self._serve, args=(conn,), daemon=True)
            t.start()
            self.threads.append(t)

    @staticmethod
    def _serve(conn: socket.socket) -> None:
        conn.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        with conn:
            while data := conn.recv(65536):
                conn.sendall(data)

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def echo() -> Iterator[EchoServer]:
    server = EchoServer()
    yield server
    server.close()


def connect(port: int) -> socket.socket:
    s = socket.create_connection(("127.0.0.1", port), timeout=5.0)
    s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
    return s


def round_trips(s: socket.socket, n: int = 15) -> list[float]:
    times = []
    for i in range(n):
        msg = f"ping {i:04d}".encode()
        t0 = time.perf_counter()
        s.sendall(msg)
        got = b""
        while len(got) < len(msg):
            got += s.recv(64)
        times.append(time.perf_counter() - t0)
        assert got == msg
    return times


@pytest.mark.parametrize("delay", [0.0, 0.010, 0.025])
def test_round_trip_is_twice_the_delay(echo: EchoServer, delay: float) -> None:
    with DelayProxy(("127.0.0.1", 0), ("127.0.0.1", echo.port), delay=delay) as proxy:
        with connect(proxy.port) as s:
            rtt = statistics.median(round_trips(s))
        print(f"delay {1e3 * delay:4.1f} ms each way: round trip {1e3 * rtt:6.2f} ms")
        assert rtt == pytest.approx(2 * delay, abs=2e-3)
        assert proxy.bytes_up == proxy.bytes_down == 15 * len(b"ping 0000")
        assert proxy.counters["connections"] == 1


def test_delay_changes_at_run_time(echo: EchoServer) -> None:
    with DelayProxy(("127.0.0.1", 0), ("127.0.0.1", echo.port), delay=0.002) as proxy:
        with connect(proxy.port) as s:
            before = statistics.median(round_trips(s, 5))
            proxy.delay = 0.015
            after = statistics.median(round_trips(s, 5))
    assert before == pytest.approx(0.004, abs=2e-3)
    assert after == pytest.approx(0.030, abs=2e-3)


def test_byte_order_is_kept_under_jitter(echo: EchoServer) -> None:
    sent = b"".join(f"{i:06d};".encode() for i in range(6000))
    with DelayProxy(("127.0.0.1", 0), ("127.0.0.1", echo.port), delay=0.003, jitter=0.004,
                    seed=7) as proxy:
        with connect(proxy.port) as s:
            got = bytearray()

            def reader() -> None:
                while len(got) < len(sent):
                    data = s.recv(65536)
                    if not data:
                        return
                    got.extend(data)

            t = threading.Thread(target=reader)
            t.start()
            for k in range(0, len(sent), 70):  # many small chunks, a few µs apart
                s.sendall(sent[k:k + 70])
            t.join(10.0)
    assert bytes(got) == sent
    assert proxy.bytes_up == proxy.bytes_down == len(sent)


def pair(proxy_target: int) -> tuple[DelayProxy, socket.socket]:
    proxy = DelayProxy(("127.0.0.1", 0), ("127.0.0.1", proxy_target), delay=0.005).start()
    return proxy, connect(proxy.port)


def test_client_close_closes_the_target_side() -> None:
    with socket.create_server(("127.0.0.1", 0)) as server:
        proxy, client = pair(server.getsockname()[1])
        with proxy:
            server.settimeout(5.0)
            conn, _ = server.accept()
            conn.settimeout(5.0)
            with conn:
                client.sendall(b"last words")
                client.close()
                got = b""
                while data := conn.recv(64):
                    got += data
                assert got == b"last words"  # delivered, then end of stream


def test_target_close_closes_the_client_side() -> None:
    with socket.create_server(("127.0.0.1", 0)) as server:
        proxy, client = pair(server.getsockname()[1])
        with proxy, client:
            server.settimeout(5.0)
            conn, _ = server.accept()
            conn.sendall(b"bye")
            conn.close()
            got = b""
            while data := client.recv(64):
                got += data
            assert got == b"bye"


def test_refused_target_closes_the_client() -> None:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        dead_port = probe.getsockname()[1]  # closed when the block ends: nobody listens
    with DelayProxy(("127.0.0.1", 0), ("127.0.0.1", dead_port), delay=0.0) as proxy:
        with connect(proxy.port) as s:
            assert s.recv(64) == b""
        assert proxy.counters["refused"] == 1


def test_delivery_never_reorders_and_never_precedes_arrival() -> None:
    rng = random.Random(3)
    last = -float("inf")
    arrivals = list(itertools.accumulate(rng.expovariate(500.0) for _ in range(2000)))
    for arrival in arrivals:
        noise = rng.gauss(0.0, 0.01)
        t = delivery_time(last, arrival, 0.005, noise)
        assert t >= last and t >= arrival
        assert t == max(last, arrival + max(0.0, 0.005 + noise))
        last = t
    assert delivery_time(-float("inf"), 1.0, 0.010) == pytest.approx(1.010)


def test_invalid_settings_and_port_before_start() -> None:
    with pytest.raises(ValueError, match="delay"):
        DelayProxy(("127.0.0.1", 0), ("127.0.0.1", 1), delay=-0.001)
    with pytest.raises(ValueError, match="jitter"):
        DelayProxy(("127.0.0.1", 0), ("127.0.0.1", 1), jitter=float("nan"))
    proxy = DelayProxy(("127.0.0.1", 0), ("127.0.0.1", 1))
    with pytest.raises(RuntimeError):
        _ = proxy.port
    with pytest.raises(ValueError):
        proxy.delay = float("inf")


def test_listen_on_a_busy_port_raises() -> None:
    with socket.create_server(("127.0.0.1", 0)) as busy:
        port = busy.getsockname()[1]
        with pytest.raises(OSError):
            DelayProxy(("127.0.0.1", port), ("127.0.0.1", 1)).start()


@pytest.mark.parametrize("text, expected", [
    ("127.0.0.1:7448", ("127.0.0.1", 7448)),
    ("tcp/10.231.0.1:7447", ("10.231.0.1", 7447)),
    ("[::1]:80", ("::1", 80)),
])
def test_parse_address(text: str, expected: tuple[str, int]) -> None:
    assert parse_address(text) == expected


def test_command_line_forwards_and_stops_on_sigterm(echo: EchoServer) -> None:
    with socket.create_server(("127.0.0.1", 0)) as probe:
        port = probe.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "rthm.tools.delayproxy", "--listen", f"127.0.0.1:{port}",
         "--target", f"127.0.0.1:{echo.port}", "--delay", "0.004"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        assert proc.stdout is not None
        banner = proc.stdout.readline()  # printed once it listens
        assert f"127.0.0.1:{port} -> 127.0.0.1:{echo.port}" in banner
        with connect(port) as s:
            rtt = statistics.median(round_trips(s, 5))
        assert rtt == pytest.approx(0.008, abs=2e-3)
        proc.terminate()
        out, err = proc.communicate(timeout=10.0)
        assert proc.returncode == 0, err
        assert "1 connection(s), 45 bytes up, 45 bytes down" in out
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def test_command_line_rejects_a_negative_delay() -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "rthm.tools.delayproxy", "--listen", "127.0.0.1:0",
         "--target", "127.0.0.1:1", "--delay", "-1"], capture_output=True, text=True,
        timeout=30.0)
    assert proc.returncode == 2
    assert "delay must be" in proc.stderr
