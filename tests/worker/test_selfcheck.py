"""The worker's start-up self-check (rayfarm.worker.selfcheck), real OpenCL and processes."""

import subprocess
import sys

import pytest

from rayfarm.errors import DeviceError, SetupError
from rayfarm.kernels import device as devmod
from rayfarm.worker import selfcheck


def test_the_default_device_passes():
    selfcheck.check_device(devmod.get_queue(devmod.get_device()))


def test_a_device_that_renders_wrongly_is_refused(monkeypatch):
    """The check compares the rendered quad with its exact expected pixels: a kernel that
    returned the background everywhere (a wrong camera, a broken traversal) is caught."""
    from rayfarm.kernels import pipeline

    real = pipeline.PreparedScene.render

    def misses_everything(self, layout, camera, settings, tile, frame):
        rgba, stats = real(self, layout, camera, settings, tile, frame)
        rgba[..., :3] = selfcheck.BACKGROUND
        return rgba, stats

    monkeypatch.setattr(pipeline.PreparedScene, "render", misses_everything)
    with pytest.raises(DeviceError, match="rendered the test quad wrongly .32 of 64"):
        selfcheck.check_device(devmod.get_queue(devmod.get_device()))


def test_a_cache_dir_under_a_regular_file_is_refused(tmp_path):
    (tmp_path / "file").write_text("x")
    with pytest.raises(SetupError, match="Not a directory"):
        selfcheck.check_cache_dir(tmp_path / "file" / "cache")
    selfcheck.check_cache_dir(tmp_path / "ok")
    assert list((tmp_path / "ok").iterdir()) == [tmp_path / "ok" / "bvh"]  # where the tier writes
    assert list((tmp_path / "ok" / "bvh").iterdir()) == []  # the probe is cleaned up


def test_rayfarm_worker_refuses_to_start_with_an_unusable_cache_dir(redis_url, tmp_path):
    (tmp_path / "file").write_text("x")
    cmd = [sys.executable, "-m", "rayfarm.cli", "worker", "--redis", redis_url, "--cache-dir", str(tmp_path / "file")]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=120)
    assert done.returncode == SetupError.exit_code, done.stderr
    assert "BVH cache directory" in done.stderr and "--cache-dir" in done.stderr and "Traceback" not in done.stderr
