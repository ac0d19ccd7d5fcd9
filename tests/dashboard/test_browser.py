"""The dashboard in a real browser (headless Chromium driven by Playwright) while a real
job renders: ``rayfarm dashboard``, ``rayfarm scheduler`` and ``rayfarm worker`` run as
subprocesses on one Redis. Every wait is on a condition in the page, with a deadline.

Skipped when Debian's chromium (``apt-get install -y chromium``) or the ``playwright``
package is missing; never downloads a browser. With ``RAYFARM_DASHBOARD_SCREENSHOT=PATH``
it saves its screenshot there (docs/dashboard.png was made so), else under tmp_path.
"""

import os
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from rayfarm import queue as q
from rayfarm.redisconn import connect
from tests.conftest import REPO
from tests.dashboard.helpers import TOKEN, submit_job

CHROMIUM = Path("/usr/bin/chromium")
WAIT_MS = 60_000  # the deadline of each wait in the page
START_S = 30.0  # the deadline for the dashboard to answer

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason=f"no {CHROMIUM}: apt-get install -y chromium"),
]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _wait_until_up(url: str, proc) -> None:
    """Poll ``url`` until it answers (the dashboard is listening), failing at START_S."""
    deadline = time.monotonic() + START_S
    while time.monotonic() < deadline:
        assert proc.poll() is None, "rayfarm dashboard exited"
        try:
            with urllib.request.urlopen(url, timeout=1):
                return
        except OSError:
            time.sleep(0.05)  # between two connection attempts, not a wait for an outcome
    pytest.fail(f"rayfarm dashboard did not answer {url} within {START_S}s")


@pytest.fixture
def farm(redis_url, tmp_path):
    """A dashboard, a scheduler and a worker on ``redis_url``: (base url, log folder, worker process)."""
    env = dict(os.environ, RAYFARM_REDIS=redis_url, RAYFARM_DASHBOARD_TOKEN=TOKEN,
               POCL_MAX_PTHREAD_COUNT="2", POCL_CPU_MAX_CU_COUNT="2")
    port = _free_port()
    commands = {"dashboard": ["dashboard", "--port", str(port)],
                "scheduler": ["scheduler", "--out-root", str(tmp_path)],
                "worker": ["worker", "--id", "browser-w0", "--cache-dir", str(tmp_path / "cache")]}
    procs = []
    for name, args in commands.items():
        log = open(tmp_path / f"{name}.log", "wb")
        procs.append((subprocess.Popen([sys.executable, "-m", "rayfarm.cli", *args], cwd=REPO, env=env,
                                       stdout=log, stderr=subprocess.STDOUT), log))
    try:
        _wait_until_up(f"http://127.0.0.1:{port}/api/jobs", procs[0][0])
        yield f"http://127.0.0.1:{port}", tmp_path, procs[2][0]
    finally:
        for proc, _ in procs:
            proc.send_signal(signal.SIGCONT)  # a stopped worker would hold SIGTERM pending
            proc.terminate()
        for proc, log in procs:
            try:
                proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
            log.close()


def test_a_running_job_in_the_browser(farm, redis_url, tmp_path):
    sync_api = pytest.importorskip("playwright.sync_api", reason="pip install playwright (no browser download)")
    base, out, worker = farm
    # 60 frames of 24 tiles, about 40 s of one worker: it is stopped once frame 1 is written
    # and a tile is leased, so the cancel below always meets a running job
    job_id = submit_job(redis_url, tmp_path, "watched", frames="1-60", width=96, height=64, samples=1024)
    queue = q.FarmQueue(connect(redis_url))

    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=["--no-sandbox"])
        page = browser.new_page(viewport={"width": 1280, "height": 900})
        page.goto(f"{base}/")
        page.wait_for_selector(f'#jobs tr[data-job="{job_id}"]', timeout=WAIT_MS)

        page.goto(f"{base}/jobs/{job_id}")
        done_now = "() => parseInt(document.getElementById('tiles').textContent)"
        page.wait_for_function(f"{done_now} >= 1", timeout=WAIT_MS)
        first = page.evaluate(done_now)
        page.wait_for_function(f"{done_now} > {first}", timeout=WAIT_MS)  # progress advances
        page.wait_for_selector('.tile[data-state="done"]', timeout=WAIT_MS)
        # frame 1 written: its thumbnail is the PNG the scheduler wrote, loaded in full
        page.wait_for_function("() => { const i = document.querySelector('img.thumb[data-frame=\"1\"]');"
                               " return i && i.complete && i.naturalWidth === 96 && i.naturalHeight === 64; }",
                               timeout=WAIT_MS)
        href = page.get_attribute('img.thumb[data-frame="1"]', "src")
        png = (out / "out" / "watched" / "frame_0001.png").read_bytes()
        assert urllib.request.urlopen(base + href).read() == png
        page.wait_for_selector('.tile[data-state="leased"]', timeout=WAIT_MS)  # a worker is on one now
        worker.send_signal(signal.SIGSTOP)  # the job can no longer finish before it is cancelled
        shot = Path(os.environ.get("RAYFARM_DASHBOARD_SCREENSHOT") or tmp_path / "dashboard.png")
        page.screenshot(path=str(shot), full_page=False)

        page.click("#cancel")  # no token entered yet
        page.wait_for_selector('#message[data-status="403"]', timeout=WAIT_MS)
        assert queue.state(job_id) == q.QUEUED
        page.fill("#token", "not-the-token")
        page.click("#cancel")
        page.wait_for_selector('#message[data-status="403"]', timeout=WAIT_MS)
        assert queue.state(job_id) == q.QUEUED

        page.fill("#token", TOKEN)
        page.click("#cancel")
        page.wait_for_selector('#message[data-status="200"]', timeout=WAIT_MS)
        page.wait_for_function("() => document.getElementById('state').textContent === 'cancelled'", timeout=WAIT_MS)
        assert queue.state(job_id) == q.CANCELLED
        assert queue.progress(job_id)["tiles_done"] < 60 * 24  # it was cancelled while rendering
        browser.close()
    assert shot.stat().st_size > 10_000
