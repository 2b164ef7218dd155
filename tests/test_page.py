"""The grower's page: ``ghcli control --http`` serves it at ``GET /`` and a real headless Chromium (Debian's
``chromium``, driven by Playwright) loads it with no console error and no request off the machine, shows the
last step's time, and updates after the next measurement without a reload; ``--report RUN --html FILE``
writes the same page for the finished run."""

from __future__ import annotations

import datetime as dt
import os
import shutil
import signal
import subprocess
import sys
from urllib.parse import urlparse

import pytest

from stages.plant_sim import HttpClient, free_port, wait_for_server

DATE = "2001-07-11"


def _request(minute: int, T: float = 20.0) -> dict:
    at = dt.datetime.fromisoformat(f"{DATE}T00:00:00") + dt.timedelta(minutes=minute)
    return {"time": at.isoformat(), "x": {"T": T, "C": 600.0, "RH": 75.0},
            "d": {"T_out": 15.0, "C_out": 415.0, "RH_out": 80.0, "Q_rad": 0.0}}


@pytest.mark.slow
def test_the_live_page_loads_offline_and_follows_each_step(small_toml, shared_store, tmp_path):
    from playwright.sync_api import sync_playwright

    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    assert chromium, "Debian's chromium package is needed (apt-get install chromium; .ci/run installs it)"
    port = free_port()
    common = ["--config", str(small_toml), "--cache-dir", str(shared_store.root)]
    server = subprocess.Popen([sys.executable, "-m", "stages.cli", "control", "--controller", "rules", "--date", DATE,
                               "--run", "page-test", "--http", f"127.0.0.1:{port}", *common],
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                              env={**os.environ, "GHCLI_CONTROL_CHUNK_STEPS": "1"})
    try:
        wait_for_server(port, server)
        client = HttpClient(f"http://127.0.0.1:{port}")
        first = client.send(_request(0))
        assert "error" not in first, first
        errors, hosts, navigations = [], set(), []
        with sync_playwright() as pw:
            browser = pw.chromium.launch(executable_path=chromium, args=["--no-sandbox"])
            page = browser.new_page(viewport={"width": 390, "height": 844})  # a phone
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("request", lambda r: hosts.add(urlparse(r.url).hostname or urlparse(r.url).scheme))
            page.on("framenavigated", lambda f: navigations.append(f.url))
            page.goto(f"http://127.0.0.1:{port}/")
            assert page.text_content("#last-time") == first["time"]
            assert page.locator("svg").count() >= 5  # T, CO2, RH, commands, sources
            second = client.send(_request(1, T=20.3))
            assert "error" not in second, second
            page.wait_for_function(f"document.getElementById('last-time').textContent === '{second['time']}'",
                                   timeout=15000)
            assert "steps</b> 2" in page.inner_html("#live")
            browser.close()
        assert not errors, errors
        assert hosts == {"127.0.0.1"}, hosts  # nothing off the machine
        assert len(navigations) == 1, navigations  # updated in place, never reloaded
    finally:
        server.send_signal(signal.SIGINT)
        server.wait(timeout=60)
    out = tmp_path / "page.html"
    res = subprocess.run([sys.executable, "-m", "stages.cli", "control", "--report", "page-test", "--html", str(out),
                          *common], capture_output=True, text=True)
    assert res.returncode == 0, res.stderr
    text = out.read_text()
    assert second["time"] in text and "<script" not in text and "http" not in text.split("<body>", 1)[1]


def test_html_without_report_is_refused(tmp_path):
    res = subprocess.run([sys.executable, "-m", "stages.cli", "control", "--controller", "rules", "--html",
                          str(tmp_path / "p.html"), "--cache-dir", str(tmp_path / "c")], capture_output=True, text=True)
    assert res.returncode == 2 and "--html" in res.stderr and len(res.stderr.strip().splitlines()) == 1
