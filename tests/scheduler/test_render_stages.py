"""``rayfarm render --json`` says where the time to the first tile went (issue 15, part 4).

Stage keys, not their values: a test never times anything. The unit test of
:func:`render_stages` pins how the job's events become the summary's ``stages``.
"""

import json

from rayfarm.scheduler.commands import WORKER_STAGES, render_stages
from tests.scheduler.test_farm_cli import _job_file, rayfarm

STAGES = ("load", "store", *WORKER_STAGES, "first_tile", "to_first_tile")


def test_render_json_reports_every_stage_with_positive_seconds(tmp_path):
    path = _job_file(tmp_path, name="stages", frames="1")
    proc = rayfarm("render", str(path), "--workers", "1", "--out-root", str(tmp_path), "--json",
                   "--cache-dir", str(tmp_path / "cache"), timeout=120)
    assert proc.returncode == 0, proc.stderr
    stages = json.loads(proc.stdout.strip().splitlines()[-1])["stages"]
    for name in STAGES:
        assert stages[name] > 0, (name, stages)
    assert stages["bvh_source"] == "built"  # a fresh cache: the one worker built it


def test_render_stages_take_the_first_prepared_and_rendered_events():
    events = [
        {"event": "claimed", "at": 100.5},
        {"event": "prepared", "at": 101.0, "fetch_seconds": "0.25", "verify_seconds": "0.125",
         "bvh_seconds": "0.5", "upload_seconds": "0.0625", "bvh_source": "disk"},
        {"event": "rendered", "at": 102.0, "seconds": 0.75},
        {"event": "prepared", "at": 103.0, "fetch_seconds": "9", "bvh_source": "built"},
        {"event": "rendered", "at": 104.0, "seconds": 9.0},
    ]
    stages = render_stages({"load": 1.5, "store": 0.5}, events, started=100.0)
    assert stages == {"load": 1.5, "store": 0.5, "fetch": 0.25, "verify": 0.125, "bvh": 0.5, "upload": 0.0625,
                      "bvh_source": "disk", "first_tile": 0.75, "to_first_tile": 2.0}


def test_render_stages_without_worker_events_are_the_submitters_only():
    assert render_stages({"load": 1.0, "store": 2.0}, [], started=0.0) == {"load": 1.0, "store": 2.0}
