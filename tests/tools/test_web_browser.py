"""`cell web` as an operator meets it: the real server (uvicorn, a token) beside a daemon on the instant cell, and
headless Chromium (Debian's package, driven by Playwright) on the page. The screenshot it takes is kept as a
test artefact (its path is printed; DBP_WEB_SCREENSHOT=FILE copies it there too, as docs/web.png was made)."""

import json
import os
import re
import select
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import httpx
import pytest

from cell.control import ControlError, request
from conftest import ROOT, instant_dict, wait_for, write_config

CHROMIUM = "/usr/bin/chromium"
TOKEN = "browser-test-token-0123456789abcdef"
# Skipped on a machine without the browser, but never in CI, where scripts/install.sh must have installed it.
pytestmark = pytest.mark.skipif(not Path(CHROMIUM).exists() and not os.environ.get("CI"),
                                reason="no /usr/bin/chromium (scripts/install.sh installs it)")


def _stop(p: subprocess.Popen) -> None:
    if p.poll() is None:
        p.send_signal(signal.SIGINT)
        try:
            p.wait(15)
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _served_url(p: subprocess.Popen, timeout: float = 60.0) -> str:
    """The address `cell web` says it serves (its first stderr line)."""
    end, buf = time.monotonic() + timeout, b""
    while time.monotonic() < end and p.poll() is None:
        ready, _, _ = select.select([p.stderr], [], [], 0.2)
        if ready:
            buf += os.read(p.stderr.fileno(), 4096)
            m = re.search(rb"serving (http://\S+/)", buf)
            if m:
                return m.group(1).decode()
    raise AssertionError(f"cell web did not start: {buf.decode(errors='replace')}")


@pytest.fixture(scope="module")
def served(tmp_path_factory):
    """(web URL, data dir): a daemon on the instant cell and `cell web` with a token, both real processes."""
    tmp = tmp_path_factory.mktemp("webb")
    data = tmp / "data"
    cfg = write_config(tmp, instant_dict(data))
    token = tmp / "token"
    token.write_text(TOKEN + "\n")
    daemon = subprocess.Popen([sys.executable, "-m", "cell.cli", "run", "--config", str(cfg)], cwd=ROOT,
                              stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    web = subprocess.Popen([sys.executable, "-m", "cell.cli", "web", "--config", str(cfg), "--port", "0",
                            "--token-file", str(token)], cwd=ROOT, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        url = _served_url(web)
        wait_for(lambda: request(data, "status")["picks"] >= 3, timeout=60, what="the daemon's first picks")
        yield url, data
    finally:
        _stop(web)
        _stop(daemon)
    assert web.returncode == 130, web.returncode  # Ctrl-C: interrupted, as every command


@pytest.fixture(scope="module")
def page(served):
    from playwright.sync_api import sync_playwright
    url, _ = served
    with sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=CHROMIUM, args=["--no-sandbox"])
        pg = browser.new_page(viewport={"width": 1280, "height": 900})
        pg.set_default_timeout(20_000)
        pg.errors = []  # the page's script errors and CSP violations, which the console reports
        pg.on("console", lambda m: pg.errors.append(m.text) if m.type == "error" else None)
        pg.on("pageerror", lambda e: pg.errors.append(str(e)))
        pg.goto(url)
        assert pg.is_visible("input#token")  # the login first
        pg.fill("input#token", TOKEN)
        pg.click("button[type=submit]")
        pg.wait_for_selector("#state")
        yield pg
        browser.close()


def number(pg, selector) -> int:
    return int(pg.inner_text(selector).replace(",", ""))


def confirm(pg, button: str, yes: bool = True) -> None:
    pg.click(f'button[data-cmd="{button}"]')
    pg.wait_for_selector("dialog#confirm[open]")
    pg.click("#confirm-yes" if yes else "#confirm-no")
    pg.wait_for_selector("dialog#confirm:not([open])", state="attached")


def test_the_real_server_refuses_every_request_without_the_token(served):
    url, _ = served
    with httpx.Client(base_url=url, timeout=10) as c:
        assert c.get("/").status_code == 303
        for path in ("/api/state", "/api/events", "/static/app.js", "/api/frame.png?id=1"):
            assert c.get(path).status_code == 401, path
        assert c.post("/api/command/stop", headers={"origin": url.rstrip("/")}).status_code == 401
        bearer = {"authorization": f"Bearer {TOKEN}"}
        assert c.get("/api/state", headers=bearer).json()["status"]["state"] == "running"
        assert c.post("/api/command/stop", headers={**bearer, "origin": url.rstrip("/")}).status_code == 403  # no session
        with c.stream("GET", "/api/events", headers=bearer) as events:  # live: the snapshots come pushed
            assert events.headers["content-type"].startswith("text/event-stream")
            lines = events.iter_lines()
            assert next(lines) == "event: snapshot"
            assert json.loads(next(lines).removeprefix("data: "))["status"]["state"] == "running"
        assert c.get("/api/state", headers={**bearer, "host": "evil.example"}).status_code == 400  # rebinding
    with httpx.Client(base_url=url, timeout=10) as c:  # logged in: a command still needs its CSRF token and Origin
        origin = {"origin": url.rstrip("/")}
        assert c.post("/login", data={"token": TOKEN}, headers=origin).status_code == 303  # on to the page
        csrf = re.search(r'name="csrf-token" content="([^"]+)"', c.get("/").text).group(1)
        assert c.get("/api/command/pause").status_code == 405
        assert c.post("/api/command/pause", headers=origin).status_code == 403
        assert c.post("/api/command/pause", headers={"x-csrf-token": csrf, "origin": "http://evil.example"}).status_code == 403
    assert request(served[1], "status")["state"] == "running"  # none of it reached the cell


def test_after_the_login_the_pages_numbers_change_live_as_pokes_land(page):
    page.wait_for_function("() => document.getElementById('state').textContent === 'RUNNING'")
    page.evaluate("window.loadedOnce = true")  # a full reload would forget it
    first = number(page, "#picks")
    page.wait_for_function(f"() => Number(document.getElementById('picks').textContent.replace(/,/g, '')) > {first}")
    page.wait_for_function("() => document.getElementById('frame').naturalWidth > 0")
    assert page.evaluate("window.loadedOnce") is True and page.errors == []
    assert page.locator("#pokes tbody tr").count() >= 1 and page.inner_text("#link-text") == "live"
    assert re.fullmatch(r"\d+ %", page.inner_text("#success"))


def test_each_pause_or_resume_from_the_page_is_confirmed_first(page, served):
    _, data = served
    confirm(page, "pause", yes=False)  # cancelled: nothing sent
    assert page.inner_text("#state") == "RUNNING" and request(data, "status")["state"] == "running"
    confirm(page, "pause")
    page.wait_for_function("() => document.getElementById('state').textContent === 'PAUSED'")
    assert "accepted" in page.inner_text("#result") and request(data, "status")["state"] == "paused"
    assert "paused by the operator" in page.inner_text("#reason")
    held = number(page, "#picks")
    time.sleep(1.5)
    assert number(page, "#picks") == held
    confirm(page, "resume")
    page.wait_for_function("() => document.getElementById('state').textContent === 'RUNNING'")
    page.wait_for_function(f"() => Number(document.getElementById('picks').textContent.replace(/,/g, '')) > {held}")


def test_a_refused_command_shows_the_daemons_reason(page, served):
    _, data = served
    with pytest.raises(ControlError) as direct:
        request(data, "confirm-reset")
    confirm(page, "confirm-reset")
    page.wait_for_selector("#result.refused")
    assert page.inner_text("#result") == str(direct.value)
    assert "no bin reset is pending" in str(direct.value)


def test_a_screenshot_of_the_page_is_kept(page, tmp_path_factory):
    page.wait_for_function("() => document.getElementById('frame').naturalWidth > 0")
    shot = tmp_path_factory.mktemp("artefacts") / "web.png"
    page.screenshot(path=str(shot), full_page=True)
    assert shot.stat().st_size > 20_000 and shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    print(f"screenshot: {shot}")
    page.set_viewport_size({"width": 768, "height": 1024})  # a tablet held upright: one column, big buttons
    try:
        boxes = [b.bounding_box() for b in page.locator("button.cmd[data-cmd]").all()]
        assert len(boxes) == 5 and all(b["height"] >= 48 and b["width"] >= 120 for b in boxes)
        assert all(b["x"] + b["width"] <= 768 for b in boxes)  # nothing off the screen's side
        page.screenshot(path=str(shot.with_name("web-portrait.png")), full_page=True)
    finally:
        page.set_viewport_size({"width": 1280, "height": 900})
    if os.environ.get("DBP_WEB_SCREENSHOT"):
        shutil.copyfile(shot, os.environ["DBP_WEB_SCREENSHOT"])


def test_a_bin_reset_from_the_page_then_its_refill_confirmed(page, served):
    _, data = served
    confirm(page, "reset-bins")
    page.wait_for_function("() => document.getElementById('state').textContent === 'AWAITING RESET'")
    assert "refill the pick bin" in page.inner_text("#reason")
    episode = request(data, "status")["episode"]
    confirm(page, "confirm-reset")
    page.wait_for_function("() => document.getElementById('state').textContent === 'RUNNING'")
    assert "accepted" in page.inner_text("#result") and request(data, "status")["episode"] == episode + 1


def test_a_stop_from_the_page_ends_the_daemon_as_the_page_says(page, served):
    _, data = served
    confirm(page, "stop")
    page.wait_for_function("() => document.getElementById('state').textContent === 'NO CELL' && "
                           "document.getElementById('reason').textContent.includes('no cell is running')", timeout=30_000)
    wait_for(lambda: not (data / "control.sock").exists(), timeout=30, what="the daemon gone")
