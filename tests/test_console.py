"""The operator console (rthm.launcher.console): its HTTP API against a stand-in launcher, and
the page driven in the distribution's headless Chromium over a real launch: six services alive,
the plots advancing, Arm and Start taking the test, E-STOP putting the actuation in its safe
state, the report opening with its verdict. Screenshots go to ``artifacts/screenshots``.

In CI (``CI`` set) a missing Chromium fails the browser tests instead of skipping them:
``.ci/run`` installs it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import urllib.error
import urllib.request
from pathlib import Path
from typing import Any

import msgpack
import pytest

from rthm.config import ConfigError
from rthm.launcher.console import Console, parse_address
from rthm.results.output import strict_json

ROOT = Path(__file__).resolve().parents[1]
ARTIFACTS = Path(os.environ.get("RTHM_ARTIFACTS", ROOT / "artifacts")) / "screenshots"
CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMEDRIVER = shutil.which("chromedriver") or "/usr/bin/chromedriver"


# -- the API, against a stand-in launcher ----------------------------------------------------
class FakeLauncher:
    def __init__(self) -> None:
        self.asked: list[tuple[str, str]] = []
        self.phase = "ready"

    def console_state(self) -> dict[str, Any]:
        return {"phase": self.phase, "t": float("nan"), "can": ["estop", "arm"]}

    def request(self, command: str, who: str) -> str:
        self.asked.append((command, who))
        return f"{command}: taken" if command in ("arm", "estop") else \
            f"refused: {command} is not possible while {self.phase}"

    def service_status(self) -> dict[str, dict[str, Any]]:
        return {"rig": {"state": "running"}}


def call(url: str, *, method: str = "GET", token: str | None = None) -> tuple[int, Any]:
    req = urllib.request.Request(url, method=method, data=b"" if method == "POST" else None)
    if token is not None:
        req.add_header("X-Rthm-Token", token)
    try:
        with urllib.request.urlopen(req, timeout=5) as answer:
            body = answer.read()
            code = answer.status
    except urllib.error.HTTPError as err:
        body, code = err.read(), err.code
    kind = "json" if body[:1] in (b"{", b"[") else "text"
    return code, json.loads(body) if kind == "json" else body.decode()


@pytest.fixture
def console(tmp_path: Path) -> Any:
    (tmp_path / "report.html").write_text("<h1>report</h1>")
    (tmp_path / "config.toml").write_text("secret = 1")
    fake = FakeLauncher()
    c = Console(fake, host="127.0.0.1", port=0, out=tmp_path, token="t0ken-of-16-chars")
    c.start()
    yield c, fake
    c.close()


def test_the_api_needs_the_token_and_commands_need_it_in_a_header(console: Any) -> None:
    c, fake = console
    base = f"http://127.0.0.1:{c.port}"
    code, page = call(base + "/")
    assert code == 200 and "E-STOP" in page  # the page holds no data: it carries no secret
    assert call(base + "/api/state")[0] == 403
    assert call(base + "/api/state?token=wrong")[0] == 403
    code, state = call(base + "/api/state?token=t0ken-of-16-chars")
    assert code == 200 and state["phase"] == "ready" and state["t"] is None  # NaN → null
    assert state["status"] == {"rig": {"state": "running"}}
    # a command with the token only in the address (a link, another site's form) is refused
    assert call(base + "/api/estop?token=t0ken-of-16-chars", method="POST")[0] == 403
    assert fake.asked == []
    code, answer = call(base + "/api/estop", method="POST", token="t0ken-of-16-chars")
    assert code == 200 and answer["ok"] and fake.asked == [("estop", "console@127.0.0.1")]
    code, answer = call(base + "/api/start", method="POST", token="t0ken-of-16-chars")
    assert code == 409 and not answer["ok"] and "not possible" in answer["message"]
    assert call(base + "/api/launch-missiles", method="POST", token="t0ken-of-16-chars")[0] == 404


def test_the_report_route_serves_report_files_only(console: Any) -> None:
    c, _ = console
    base = f"http://127.0.0.1:{c.port}/report/"
    assert call(base + "report.html?token=t0ken-of-16-chars") == (200, "<h1>report</h1>")
    for name in ("config.toml", "..%2Fconfig.toml", "../report.html", ".rthm-run",
                 "missing.png"):
        code, _ = call(base + name + "?token=t0ken-of-16-chars")
        assert code == 404, name
    assert call(base + "report.html")[0] == 403


def test_the_series_refuse_a_bad_cursor(console: Any) -> None:
    c, _ = console
    code, body = call(f"http://127.0.0.1:{c.port}/api/series?since=x&token=t0ken-of-16-chars")
    assert code == 400 and "whole number" in body["error"]
    code, body = call(f"http://127.0.0.1:{c.port}/api/series?since=0&token=t0ken-of-16-chars")
    assert code == 200 and body["points"] == [] and body["columns"][:2] == ["seq", "t"]


@pytest.mark.parametrize(("text", "expected"), [
    ("8471", ("127.0.0.1", 8471)), ("0.0.0.0:9000", ("0.0.0.0", 9000)),
    ("[::1]:8000", ("::1", 8000)), ("localhost", ("localhost", 8470)), ("::1", ("::1", 8470)),
])
def test_console_addresses(text: str, expected: tuple[str, int]) -> None:
    assert parse_address(text) == expected


@pytest.mark.parametrize("text", ["host:port", "127.0.0.1:70000", ":-1"])
def test_bad_console_addresses_are_refused(text: str) -> None:
    with pytest.raises(ConfigError, match="--console"):
        parse_address(text)


def test_a_taken_port_is_one_clear_error(console: Any, tmp_path: Path) -> None:
    c, fake = console
    with pytest.raises(ConfigError, match=r"cannot listen on 127\.0\.0\.1"):
        Console(fake, host="127.0.0.1", port=c.port, out=tmp_path)


def test_non_finite_values_become_null() -> None:
    assert strict_json({"a": [1.0, float("inf"), {"b": float("nan")}], "c": "x"}) == \
        {"a": [1.0, None, {"b": None}], "c": "x"}


# -- the page in a real browser over a real launch -------------------------------------------
def browser(tmp: Path) -> Any:
    """Headless Chromium under chromedriver (both from the distribution)."""
    if not (Path(CHROMIUM).exists() and Path(CHROMEDRIVER).exists()):
        if os.environ.get("CI"):
            pytest.fail(f"no Chromium/chromedriver ({CHROMIUM}, {CHROMEDRIVER}): .ci/run "
                        "installs the distribution's chromium and chromium-driver")
        pytest.skip("no Chromium here (apt-get install chromium chromium-driver)")
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic",
                "--no-first-run", "--disable-background-networking",
                "--disable-component-update", "--disable-sync", "--window-size=1280,900",
                f"--user-data-dir={tmp / 'chromium'}"):
        options.add_argument(arg)
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)


def wait_for(what: str, check: Any, timeout: float) -> Any:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = check()
        if value:
            return value
        time.sleep(0.1)
    raise AssertionError(f"timed out after {timeout:g} s waiting for {what}")


def text_of(driver: Any, element_id: str) -> str:
    """An element's text, read in one script: the page rebuilds its status every poll, so a
    reference found a moment ago may be gone (selenium's stale element)."""
    return str(driver.execute_script(
        "const e = document.getElementById(arguments[0]); return e ? e.textContent : '';",
        element_id))


def data_of(driver: Any, name: str) -> str:
    """``document.body.dataset[name]`` ('' if unset)."""
    return str(driver.execute_script("return document.body.dataset[arguments[0]] || '';", name))


def above_the_fold(driver: Any, selector: str) -> bool:
    return bool(driver.execute_script(
        "const e = document.querySelector(arguments[0]);"
        "return e !== null && e.getBoundingClientRect().bottom <= window.innerHeight;",
        selector))


def first_safe_command_ns(out: Path) -> int:
    """Receive time (wall clock, ns) of the first motor command in the safe state."""
    from mcap.reader import make_reader

    times = []
    for path in sorted((out / "log").glob("run_*.mcap")):
        with path.open("rb") as f:
            for _, channel, message in make_reader(f).iter_messages():
                if channel.topic.endswith("/motor_cmd"):
                    body = msgpack.unpackb(message.data, raw=False)
                    if body.get("state") == "safe":
                        times.append(message.log_time)
    assert times, "no motor command in the safe state was logged"
    return min(times)


def console_launch(tmp: Path, name: str, duration: float, *extra: str
                   ) -> tuple[subprocess.Popen[str], Path, Path, str]:
    """``rthm launch --console 127.0.0.1:0`` of Case I on loopback: the process, its --out,
    its standard error's file and the console's address (with its token)."""
    from test_distributed import RTHM, deployment, free_port

    out, err_path = tmp / name, tmp / f"{name}.err"
    with err_path.open("w") as err:
        proc = subprocess.Popen(
            [*RTHM, "launch", str(deployment(tmp, free_port())), "--case", "hybrid_case1",
             "--duration", f"{duration:g}", "--startup", "30", "--out", str(out), "--console",
             "127.0.0.1:0", *extra], stdout=subprocess.PIPE, stderr=err, text=True)
    url = wait_for("the console's address", lambda: next(
        (w for line in err_path.read_text().splitlines() if "operator console at" in line
         for w in line.split() if w.startswith("http://")), None), 30)
    return proc, out, err_path, url


def report_in_a_tab(driver: Any, link: str, screenshot: str) -> str:
    """Open the report in a second tab (the console's keeps polling), check that its verdict
    is above the fold, save the screenshot; back to the console. The report's text."""
    console_tab = driver.current_window_handle
    driver.switch_to.new_window("tab")
    driver.get(link)
    assert driver.find_element("css selector", ".verdict").text.strip()
    assert above_the_fold(driver, ".verdict")
    text = str(driver.find_element("tag name", "body").text)
    driver.save_screenshot(str(ARTIFACTS / screenshot))
    driver.close()
    driver.switch_to.window(console_tab)
    return text


def close_console(driver: Any, proc: subprocess.Popen[str]) -> None:
    """The page's Close button, then the launcher's end."""
    wait_for("the Close button", lambda: driver.find_element("id", "close").is_displayed(), 10)
    driver.find_element("id", "close").click()
    proc.wait(30)


def end(proc: subprocess.Popen[str]) -> None:
    """The launch ended, killed if a failed test left it running."""
    if proc.poll() is None:
        proc.kill()
        proc.wait()


def stop_all(driver: Any, proc: subprocess.Popen[str]) -> None:
    driver.quit()
    end(proc)


@pytest.mark.zenoh
@pytest.mark.alone  # a browser beside other launches takes the CPU their loops judge by
def test_the_console_runs_a_test_from_the_browser(tmp_path: Path) -> None:
    driver = browser(tmp_path)
    proc, out, err_path, url = console_launch(tmp_path, "run", 60)
    try:
        driver.get(url)
        wait_for("six services alive and the Arm button", lambda: data_of(
            driver, "alive") == "6" and driver.find_element("id", "arm").is_enabled(), 40)
        rows = driver.execute_script(
            "return [...document.querySelectorAll('#services tr[data-service]')]"
            ".map(r => [r.dataset.service, r.dataset.alive]);")
        assert sorted(rows) == sorted([name, "yes"] for name in (
            "rig", "sensing", "estimation", "substructure", "actuation", "logger"))
        assert not driver.find_element("id", "start").is_enabled()  # not before the arm

        def points() -> int:
            return int(data_of(driver, "points") or 0)

        before = wait_for("the first live points", points, 10)
        wait_for("the plots to advance", lambda: points() > before + 20, 10)

        driver.find_element("id", "arm").click()
        wait_for("the armed actuation", lambda: text_of(
            driver, "actuation-state") == "armed", 10)
        wait_for("the Start button", lambda: driver.find_element("id", "start").is_enabled(),
                 10)
        driver.find_element("id", "start").click()
        wait_for("the running test", lambda: data_of(driver, "phase") == "running"
                 and text_of(driver, "actuation-state") == "running", 10)
        running = points()
        wait_for("the plots to advance while running", lambda: points() > running + 100, 15)
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(ARTIFACTS / "console_running.png"))

        driver.find_element("id", "estop").click()
        clicked_ms = driver.execute_script("return window.rthmEstopAt;")
        wait_for("the safe state on the page", lambda: text_of(
            driver, "actuation-state") == "safe", 10)
        link = wait_for("the report link", lambda: driver.find_element(
            "id", "report-link").get_attribute("href") if driver.find_element(
            "id", "report-box").is_displayed() else None, 90)
        driver.save_screenshot(str(ARTIFACTS / "console_ended.png"))
        safe_ms = first_safe_command_ns(out) / 1e6
        print(f"E-STOP: click to the first safe motor command {safe_ms - clicked_ms:.1f} ms")
        assert 0 < safe_ms - clicked_ms < 1000

        # the report the run ended with: marked incomplete, its verdict on top
        assert "E-STOP at the console" in report_in_a_tab(driver, link, "report_estop.png")
        close_console(driver, proc)
    finally:
        stop_all(driver, proc)
    err_text = err_path.read_text()
    assert proc.returncode == 1, err_text  # an E-STOP ended it: not a clean run
    assert "E-STOP at the console (console@127.0.0.1" in err_text
    kpis = json.loads((out / "kpis.json").read_text())
    assert kpis["ended"]["cause"].startswith("E-STOP at the console")
    # test time from the operator's start (about 2 s of running), not the rig time (which
    # includes the set-up, the wait for Arm and the second before Start)
    assert 1.5 < kpis["ended"]["t"] < 10.0


def test_reports_open_with_their_verdict_in_a_browser(tmp_path: Path) -> None:
    """``rthm run hybrid_case2``'s report: the verdict above the fold of a 1280 × 900
    window (the screenshot is an artifact)."""
    out = tmp_path / "case2"
    subprocess.run([sys.executable, "-m", "rthm.cli", "run", "hybrid_case2", "--out", str(out)],
                   check=True, capture_output=True, timeout=300)
    driver = browser(tmp_path)
    try:
        driver.get((out / "report.html").as_uri())
        assert "not valid" in driver.find_element("css selector", ".verdict").text.lower()
        assert above_the_fold(driver, ".verdict")
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(ARTIFACTS / "report_hybrid_case2.png"))
    finally:
        driver.quit()


@pytest.mark.zenoh
@pytest.mark.alone
def test_a_watched_auto_start_run_ends_with_its_verdict_and_report(tmp_path: Path) -> None:
    """``--console --auto-start``: the launcher's own timeline, the page watching; at the end
    the console shows the verdict and links the report, whose verdict is above the fold (the
    screenshots of a distributed run's report are artifacts)."""
    driver = browser(tmp_path)
    proc, out, err_path, url = console_launch(tmp_path, "run", 8, "--auto-start")
    try:
        driver.get(url)
        wait_for("the running test", lambda: data_of(driver, "phase") == "running", 40)
        assert data_of(driver, "operator") == "no"  # the launcher's own timeline
        assert not driver.find_element("id", "arm").is_enabled()
        link = wait_for("the report link", lambda: driver.find_element(
            "id", "report-link").get_attribute("href") if driver.find_element(
            "id", "report-box").is_displayed() else None, 90)
        verdict = driver.find_element("id", "verdict")
        assert verdict.is_displayed() and "verdict" in verdict.text
        ARTIFACTS.mkdir(parents=True, exist_ok=True)
        driver.save_screenshot(str(ARTIFACTS / "console_verdict.png"))
        assert "distributed over Zenoh" in report_in_a_tab(driver, link, "report_launch.png")
        close_console(driver, proc)
    finally:
        stop_all(driver, proc)
    assert proc.returncode == 0, err_path.read_text()
    assert (out / "loop.png").is_file() and (out / "anomalies.json").is_file()


class _Poller:
    """A plain client polling the console as the page does (state and series, twice a
    second)."""

    def __init__(self, url: str) -> None:
        import threading

        self.stop = threading.Event()
        token, base = url.split("token=")[1], url.split("/?")[0]

        def poll() -> None:
            since = 0
            while not self.stop.wait(0.5):
                try:
                    call(base + "/api/state", token=token)
                    _, body = call(f"{base}/api/series?since={since}", token=token)
                    if body["points"]:
                        since = body["points"][-1][0]
                except (OSError, KeyError, TypeError):
                    pass

        threading.Thread(target=poll, daemon=True).start()

    def quit(self) -> None:
        self.stop.set()


@pytest.mark.bench
@pytest.mark.parametrize(("layout", "sets"), [
    ("deploy/local.toml", ["loop.period=0.004", "loop.computation_delay=0.001"]),
    ("deploy/local-rigside.toml", ["loop.period=0.001", "loop.computation_delay=0.0005"]),
], ids=["250Hz-distributed", "1kHz-rigside"])
def test_bench_the_console_costs_the_loop_little(tmp_path: Path, layout: str,
                                                 sets: list[str]) -> None:
    """Round-trip latency of the same launch without a console, with the console served and
    polled, and with it open in headless Chromium on the same host (interleaved; target:
    p99 within 10 % of the run without it)."""
    from test_distributed import RTHM, loop_priority

    rounds, figures = 2, {}
    for r in range(rounds):
        for mode in ("none", "served", "chromium"):
            out = tmp_path / f"{mode}{r}"
            err_path = tmp_path / f"{mode}{r}.err"
            extra = [] if mode == "none" else ["--console", "127.0.0.1:0", "--auto-start"]
            with err_path.open("w") as err:
                proc = subprocess.Popen(
                    [*RTHM, "launch", str(ROOT / layout), "--case", "hybrid_case1",
                     "--duration", "30", "--out", str(out), "--no-report", *loop_priority(),
                     *extra, *(a for s in sets for a in ("--set", s))],
                    stdout=subprocess.DEVNULL, stderr=err, text=True)
            client: Any = None
            try:
                if mode != "none":
                    url = wait_for("the console's address", lambda p=err_path: next(
                        (w for line in p.read_text().splitlines()
                         if "operator console at" in line
                         for w in line.split() if w.startswith("http://")), None), 30)
                    client = _Poller(url) if mode == "served" else browser(tmp_path)
                    if mode == "chromium":
                        client.get(url)
                    # the page leaves when the run has ended (else the console stays up)
                    wait_for("the end of the run", lambda p=err_path, q=proc: "the run has "
                             "ended" in p.read_text() or q.poll() is not None, 120)
                    client.quit()
                    client = None
                proc.wait(120)
            finally:
                if client is not None:
                    client.quit()
                end(proc)
            latency = json.loads((out / "kpis.json").read_text())["latency"]
            figures.setdefault(mode, []).append((latency["median"], latency["p99"]))
    base = sum(p99 for _, p99 in figures["none"]) / rounds
    for mode, values in figures.items():
        p50 = sum(a for a, _ in values) / rounds
        p99 = sum(b for _, b in values) / rounds
        print(f"{layout} {mode:>8}: latency p50 {1e3 * p50:.2f} ms, p99 {1e3 * p99:.2f} ms, "
              f"p99 / without the console {p99 / base:.3f} (target <= 1.10)")
    assert set(figures) == {"none", "served", "chromium"}


@pytest.mark.zenoh
def test_operator_stops_before_and_after_the_start(tmp_path: Path) -> None:
    """Over the console's API, as the page sends them: a Stop after the start ends the test
    early and cleanly (exit 0, the report of the test up to then, naming who stopped it); a
    Stop before the start means the test never begins (exit 1, no report)."""
    def operator_launch(name: str) -> tuple[subprocess.Popen[str], Path, Path, str, str]:
        proc, out, err_path, url = console_launch(tmp_path, name, 60)
        return proc, out, err_path, url.split("/?")[0], url.split("token=")[1]

    def state(base: str, token: str) -> dict[str, Any]:
        return dict(call(base + "/api/state", token=token)[1])

    def send(base: str, token: str, command: str) -> dict[str, Any]:
        return dict(call(f"{base}/api/{command}", method="POST", token=token)[1])

    proc, out, err_path, base, token = operator_launch("after")
    try:
        wait_for("Arm", lambda: "arm" in state(base, token)["can"], 40)
        assert send(base, token, "start")["ok"] is False  # not before the arm
        assert send(base, token, "arm")["ok"]
        wait_for("Start", lambda: "start" in state(base, token)["can"], 10)
        assert send(base, token, "start")["ok"]
        wait_for("three seconds of test", lambda: (state(base, token)["test_time"] or 0) > 3.0
                 and state(base, token)["started"], 15)
        answer = send(base, token, "stop")
        assert answer["ok"] and "report" in answer["message"]
        wait_for("the end", lambda: state(base, token)["phase"] == "ended", 60)
        assert send(base, token, "close")["ok"]
        proc.wait(30)
    finally:
        end(proc)
    assert proc.returncode == 0, err_path.read_text()
    ended = json.loads((out / "kpis.json").read_text())["ended"]
    assert ended["cause"].startswith("stopped by the operator (console@127.0.0.1)")
    assert 3.0 < ended["t"] < 20.0 and (out / "report.html").is_file()

    proc, out, err_path, base, token = operator_launch("before")
    try:
        wait_for("Arm", lambda: "arm" in state(base, token)["can"], 40)
        assert send(base, token, "arm")["ok"]
        answer = send(base, token, "stop")
        assert answer["ok"] and "will not begin" in answer["message"]
        wait_for("the end", lambda: state(base, token)["phase"] == "ended", 60)
        assert state(base, token)["report"] == ""  # the page says why, with no report
        assert send(base, token, "close")["ok"]
        proc.wait(30)
    finally:
        end(proc)
    assert proc.returncode == 1
    assert "before the start" in err_path.read_text()
    assert not (out / "kpis.json").exists()
