"""NaN and ±inf in every number the renderer takes are refused with one clear message
and exit code 2 (3 for a mesh file), never a traceback or a NaN image; ``ao_radius = inf``
and ``--radius inf`` (sky light) are still allowed.

The same families as the bench's NaN/inf rows (``bench/extremes/fuzz.py``).
"""

import math

import pytest

from rayfarm.cli import main
from rayfarm.scene.jobspec import load_job

from extremes import fuzz


@pytest.fixture
def folder(tmp_path):
    (tmp_path / "m.obj").write_bytes(fuzz.OBJ_SEEDS[0])
    return tmp_path


def _all_refused(result):
    assert result.checked > 0
    assert result.failures == [] and result.refused == result.checked, result.failures
    assert result.allowed_ok == result.allowed


def test_job_spec_families(folder):
    """[camera] keys/up/fov, [scene].transform and [[object]] keys, [render] numbers."""
    results = fuzz._job_families(folder)
    assert len(results) == 3
    for result in results:
        _all_refused(result)
    assert sum(r.allowed for r in results) == 2  # ao_radius = inf and "inf"


@pytest.mark.parametrize("family", [fuzz._cameras_family, fuzz._render_still_family, fuzz._farm_family,
                                    fuzz._mesh_family])
def test_option_and_file_families(folder, family):
    _all_refused(family(folder))


def test_messages_name_the_value(folder, capsys):
    out = str(folder / "o.png")
    view = [str(folder / "m.obj"), "--position", "0", "0", "5", "--look-at", "0", "0", "0", "-o", out]
    assert main(["render-still", *view, "--fov", "nan"]) == 2
    assert "--fov nan: must be finite" in capsys.readouterr().err
    assert main(["render-still", *view, "--up", "0", "inf", "0"]) == 2
    assert "--up 0.0 inf 0.0: must be finite" in capsys.readouterr().err
    assert main(["render-still", *view, "--target-error", "inf"]) == 2
    assert "--target-error must be a finite number, not inf" in capsys.readouterr().err
    assert main(["worker", "--lease", "nan", "--redis", "redis://127.0.0.1:9"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("rayfarm: error: worker options") and "--lease must be a finite number, not nan" in err
    assert main(["gc", "--older-than-days=-inf", "--redis", "redis://127.0.0.1:9"]) == 2
    assert "--older-than-days must be a finite number" in capsys.readouterr().err


def test_lease_must_be_positive(folder, capsys):
    assert main(["scheduler", "--lease", "0", "--redis", "redis://127.0.0.1:9"]) == 2
    assert "--lease = 0 is out of range" in capsys.readouterr().err


def test_sky_light_stays_allowed(folder):
    spec = folder / "job.toml"
    for value in ("inf", '"inf"'):
        spec.write_text('[job]\nname = "j"\nframes = "1"\n[scene]\nmesh = "m.obj"\n'
                        f"[render]\nao_radius = {value}\n"
                        "[camera]\nkeys = [{ frame = 1, position = [0.0, 0.0, 5.0], look_at = [0.0, 0.0, 0.0] }]\n")
        assert load_job(spec, out_root=folder).render.ao_radius == math.inf
