"""``rayfarm --log-format json``: every log line one JSON object (time, level, logger,
message, and the job / tile / worker / scheduler fields where the code knows them)."""

import datetime
import json
import logging
import os
import signal
import subprocess
import sys
import time

from rayfarm import logformat
from rayfarm import queue as q
from rayfarm.redisconn import connect
from rayfarm.scheduler.submit import submit_job
from tests.conftest import REPO
from tests.scheduler.farm_helpers import make_job


def _parse(line: str) -> dict:
    rec = json.loads(line)
    assert {"time", "level", "logger", "message"} <= set(rec), rec
    datetime.datetime.fromisoformat(rec["time"].replace("Z", "+00:00"))
    return rec


def _run_scheduler_until_expanded(redis_url, tmp_path, args, env=None, name="t"):
    """Start ``rayfarm [args] scheduler``, wait (deadline) until it queued a submitted job,
    stop it; (job id, its stderr lines)."""
    farm = q.FarmQueue(connect(redis_url))
    job_id = submit_job(farm, make_job(tmp_path, name=name, frames="1"))
    proc = subprocess.Popen([sys.executable, "-m", "rayfarm.cli", *args, "scheduler", "--redis", redis_url,
                             "--out-root", str(tmp_path / "frames")], cwd=REPO, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, **(env or {})})
    try:
        deadline = time.monotonic() + 60
        while farm.state(job_id) != q.QUEUED and time.monotonic() < deadline:
            time.sleep(0.02)
        assert farm.state(job_id) == q.QUEUED
    finally:
        proc.send_signal(signal.SIGTERM)
        _, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    return job_id, [line for line in err.splitlines() if line.strip()]


def test_json_log_lines_of_a_scheduler_parse_and_carry_job_and_scheduler(redis_url, tmp_path):
    job_id, lines = _run_scheduler_until_expanded(redis_url, tmp_path, ["--log-format", "json"])
    records = [_parse(line) for line in lines]  # every line, not only ours
    [expanded] = [r for r in records if r["message"].startswith(f"expanded {job_id}")]
    assert (expanded["level"], expanded["logger"], expanded["job"]) == ("INFO", "rayfarm.scheduler", job_id)
    assert expanded["scheduler"].startswith("sched-")  # the process's context


def test_the_environment_sets_the_format_and_text_stays_the_default(redis_url, tmp_path):
    _, lines = _run_scheduler_until_expanded(redis_url, tmp_path, [], env={logformat.ENV: "json"})
    assert lines and all(_parse(line) for line in lines)
    _, text_lines = _run_scheduler_until_expanded(redis_url, tmp_path, [], env={logformat.ENV: ""}, name="again")
    assert any(" rayfarm.scheduler INFO expanded " in line for line in text_lines)
    assert all(logformat.level_of(line) for line in text_lines)
    bad = subprocess.run([sys.executable, "-m", "rayfarm.cli", "status"], cwd=REPO, capture_output=True, text=True,
                         env={**os.environ, logformat.ENV: "yaml"}, timeout=60)
    assert bad.returncode == 2 and "log format must be one of text, json, not 'yaml'" in bad.stderr


def test_json_formatter_keeps_extra_fields_and_the_traceback():
    logger = logging.getLogger("rayfarm.test.logformat")
    try:
        raise ValueError("bad tile")
    except ValueError:
        record = logger.makeRecord(logger.name, logging.WARNING, __file__, 1, "tile %s failed", ("1:2",),
                                   sys.exc_info(), extra={"job": "j-1-abcd", "tile": "1:2"})
    rec = _parse(logformat.JsonFormatter().format(record))
    assert (rec["level"], rec["logger"], rec["message"]) == ("WARNING", "rayfarm.test.logformat", "tile 1:2 failed")
    assert (rec["job"], rec["tile"]) == ("j-1-abcd", "1:2")
    assert "Traceback" in rec["exc"] and "ValueError: bad tile" in rec["exc"]


def test_level_of_reads_both_formats():
    assert logformat.level_of("2026-05-01 12:00:00,123 rayfarm.worker WARNING tile 1:2 failed") == "WARNING"
    assert logformat.level_of('{"level": "WARNING", "message": "x"}') == "WARNING"
    assert logformat.level_of("rayfarm: job x: 2 frame(s)") is None
    assert logformat.level_of("{not json") is None
