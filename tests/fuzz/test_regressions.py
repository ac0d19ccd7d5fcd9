"""The inputs fuzzing found (or that review found while writing the fuzzer), each now
refused with its parser's documented error instead of crashing or hanging."""

import json
import math
import struct
import time
import zlib

import numpy as np
import pytest

from rayfarm import blob
from rayfarm.bvh_cache.builders import FlatBVH
from rayfarm.bvh_cache.entry import decode_entry
from rayfarm.errors import CacheIntegrityError, JobSpecError
from rayfarm.kernels.commands import load_camera_entry
from rayfarm.scene.jobspec import load_job
from rayfarm.scene.mesh import BLOB_KIND, Mesh
from rayfarm.tileformat import decode_tile, encode_tile

from extremes import fuzz

DEEP = 3000  # past the recursion limit of tomllib and json


def _job(tmp_path, text: str):
    (tmp_path / "m.obj").write_bytes(fuzz.OBJ_SEEDS[0])
    spec = tmp_path / "job.toml"
    spec.write_text(text)
    return load_job(spec, out_root=tmp_path / "out")


JOB = ('[job]\nname = "j"\nframes = "1"\n[scene]\nmesh = {mesh}\n[camera]\nfov = {fov}\n'
       'keys = [{{ frame = 1, position = [0.0, 0.0, 5.0], look_at = [0.0, 0.0, 0.0] }}]\n')


# ---------------------------------------------------------------- job spec


def test_job_spec_nested_too_deeply_is_a_spec_error(tmp_path):
    """Was RecursionError out of tomllib (found by the fuzzer: ``_nest``)."""
    with pytest.raises(JobSpecError, match="nested too deeply"):
        _job(tmp_path, "[render]\nsampler = " + "[" * DEEP + "]" * DEEP + "\n")
    with pytest.raises(JobSpecError, match="nested too deeply"):
        _job(tmp_path, "x = " + "{a=" * DEEP + "1" + "}" * DEEP + "\n")


def test_job_spec_integer_with_too_many_digits(tmp_path):
    """Was ValueError (not a TOMLDecodeError) from tomllib's int() past 4300 digits (fuzzer)."""
    with pytest.raises(JobSpecError, match="not valid TOML"):
        _job(tmp_path, JOB.format(mesh='"m.obj"', fov="1" + "0" * 5000))


def test_job_spec_integer_too_large_for_a_float(tmp_path):
    """Was OverflowError from float(10**400) in the number check (TOML integers are unbounded)."""
    with pytest.raises(JobSpecError, match=r"\[camera\].fov = .* is too large"):
        _job(tmp_path, JOB.format(mesh='"m.obj"', fov="1" + "0" * 400))


def test_job_spec_mesh_name_too_long(tmp_path):
    """Was OSError ENAMETOOLONG out of Path.is_file (found by the fuzzer)."""
    with pytest.raises(JobSpecError, match="file not found"):
        _job(tmp_path, JOB.format(mesh='"' + "m" * 300 + '.obj"', fov="40.0"))
    objects = ('[job]\nname = "j"\nframes = "1"\n[[object]]\nname = "a"\nmesh = "' + "m" * 300 + '_{frame}.obj"\n'
               '[camera]\nkeys = [{ frame = 1, position = [0.0, 0.0, 5.0], look_at = [0.0, 0.0, 0.0] }]\n')
    with pytest.raises(JobSpecError, match="has no file"):
        _job(tmp_path, objects)


def test_camera_keys_too_far_apart_name_the_distance(tmp_path):
    """Keys at 1e308 interpolate past float64: said so, not "position equals look_at"."""
    text = ('[job]\nname = "j"\nframes = "1"\n[scene]\nmesh = "m.obj"\n[camera]\n'
            'keys = [{ frame = 1, position = [1e308, 0.0, 0.0], look_at = [-1e308, 0.0, 0.0] }]\n')
    with pytest.raises(JobSpecError, match="not a finite distance"):
        _job(tmp_path, text)


def test_obj_naming_one_library_many_times_reads_it_once(tmp_path, monkeypatch):
    """4000 ``mtllib m.mtl`` lines were 4000 reads of m.mtl (the fuzzer's slowest OBJ input)."""
    from rayfarm.scene import obj
    from rayfarm.scene.mesh import load_mesh

    reads = []
    real = obj.read_mtl
    monkeypatch.setattr(obj, "read_mtl", lambda path: reads.append(path) or real(path))
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 1 0 0\n")
    (tmp_path / "f.obj").write_text("mtllib m.mtl\n" * 4000 + "usemtl red\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    mesh = load_mesh(tmp_path / "f.obj")
    assert len(reads) == 1 and [m.kd for m in mesh.materials] == [(1.0, 0.0, 0.0)]


# ---------------------------------------------------------------- cameras TOML


def _cameras(tmp_path, data: bytes):
    (tmp_path / "scenes").mkdir(exist_ok=True)
    path = tmp_path / "scenes" / "cameras.toml"
    path.write_bytes(data)
    return load_camera_entry(path, "box")


BOX = b'[box]\nposition = [0.0, 1.0, 3.4]\nlook_at = [0.0, 1.0, 0.0]\n'


@pytest.mark.parametrize("data, words", [
    (BOX + b"# \xe3\x81 not UTF-8\n", "cannot read"),  # was UnicodeDecodeError (found by the fuzzer)
    (BOX + b"up = " + b"[" * DEEP + b"]" * DEEP + b"\n", "nested too deeply"),  # was RecursionError
    (BOX + b"fov = 1" + b"0" * 5000 + b"\n", "not valid TOML"),  # was ValueError from int() (fuzzer)
    (BOX + b"mesh = 5\n", "mesh must be a path"),  # was TypeError from Path / 5
    (BOX + b'mesh = "a\\u0000b.obj"\n', "not a usable path"),  # was ValueError (embedded NUL)
    (BOX + b"fov = 1" + b"0" * 400 + b"\n", "fov must be a number of degrees"),  # was OverflowError in float()
    (BOX + b"ao_radius = nan\n", "ao_radius must be a positive number"),  # was labelled --radius
    (BOX + b"ao_radius = -inf\n", "ao_radius must be a positive number"),
    (BOX + b'ao_radius = "far"\n', "ao_radius must be a positive number"),
    (BOX.replace(b"3.4", b"nan"), "position must be 3 finite numbers"),
    (BOX + b"up = [0.0, inf, 0.0]\n", "up must be 3 finite numbers"),
])
def test_cameras_file_problems_are_spec_errors(tmp_path, data, words):
    with pytest.raises(JobSpecError, match=words) as info:
        _cameras(tmp_path, data)
    assert "cameras.toml" in str(info.value)


def test_cameras_file_allows_sky_light(tmp_path):
    for radius in (b"inf", b'"inf"', b"0.5"):
        assert _cameras(tmp_path, BOX + b"ao_radius = " + radius + b"\n")["ao_radius"] in (math.inf, "inf", 0.5)


# ---------------------------------------------------------------- tile results


def _tile(header, payload=b"") -> bytes:
    text = header if isinstance(header, bytes) else json.dumps(header, allow_nan=True).encode()
    return b"RFT1" + struct.pack("<I", len(text)) + text + payload


def _header(**fields):
    good = {"v": 1, "h": 2, "w": 2, "channels": 4, "dtype": "<f4", "sha256": "0" * 64, "stats": {}}
    return {**good, **fields}


@pytest.mark.parametrize("header", [
    _header(h=4294967295, w="nan"),  # was 84 s and ~12 GB: "nan" * 4294967295 (found by the fuzzer)
    _header(h="", w=2**63),  # was OverflowError: "" * 2**63 (found by the fuzzer)
    _header(h="x"),  # was TypeError: str > int
    _header(h=math.nan),  # was TypeError: decompress(max_length=nan)
    {k: v for k, v in _header().items() if k != "sha256"},  # was KeyError
    b"[" * DEEP + b"]" * DEEP,  # was RecursionError
    # refused before too, kept as cases of the field checks
    _header(w=2**63), _header(h=-1, w=-1), _header(h=0), _header(h=True), _header(channels=[4]),
    _header(sha256=None), [1, 2, 3],
])
def test_tile_header_is_checked_before_use(header):
    t0 = time.perf_counter()
    with pytest.raises(CacheIntegrityError):
        decode_tile(_tile(header, zlib.compress(bytes(64))))
    assert time.perf_counter() - t0 < 1.0


def test_tile_round_trip_still_decodes():
    pixels = np.random.default_rng(0).random((3, 5, 5), dtype=np.float32)
    back, header = decode_tile(encode_tile(pixels, {"rays": 1}))
    assert np.array_equal(back, pixels) and header["stats"] == {"rays": 1}


# ---------------------------------------------------------------- blobs


def _forged(header, arrays: bytes = b"") -> bytes:
    """A blob with a valid digest over whatever header it is given (a writer's forgery)."""
    text = header if isinstance(header, bytes) else json.dumps(header, allow_nan=True).encode()
    body = struct.pack("<Q", len(text)) + text + arrays
    return blob.MAGIC + blob.digest(body) + body


def _array_entry(**fields):
    return {"name": "local", "dtype": "<f4", "shape": [0], "offset": 0, "nbytes": 0, **fields}


@pytest.mark.parametrize("header", [
    {"kind": BLOB_KIND, "meta": {}, "arrays": [_array_entry(offset=math.inf)]},  # was OverflowError (fuzzer)
    {"kind": BLOB_KIND, "meta": {}, "arrays": [_array_entry(nbytes=-math.inf)]},
    {"kind": BLOB_KIND, "meta": {}, "arrays": [_array_entry(offset=10**400)]},  # refused before too
    {"kind": BLOB_KIND, "meta": {}, "arrays": [_array_entry(dtype="(01,)<f4")]},  # was SyntaxError (atheris)
    {"kind": BLOB_KIND, "meta": {}, "arrays": [_array_entry(dtype="(1e9,)<f4")]},  # was SyntaxError
    b'{"kind": "rayfarm-mesh", "meta": ' + b"[" * DEEP + b"]" * DEEP + b', "arrays": []}',  # was RecursionError
])
def test_blob_header_numbers_and_nesting(header):
    with pytest.raises(CacheIntegrityError, match="malformed header"):
        blob.unpack(_forged(header), BLOB_KIND)


def _mesh_blob(local=None, index=None, **meta_changes):
    """A forged mesh blob: a real one's header with arrays and meta fields replaced."""
    mesh = Mesh.from_world(np.random.default_rng(1).random((2, 3, 3)))
    meta, arrays = blob.unpack(mesh.to_blob(), BLOB_KIND)
    meta = {**meta, **meta_changes}
    for key in [k for k, v in meta_changes.items() if v is None]:
        del meta[key]
    arrays = {"local": arrays["local"] if local is None else local,
              "material_index": arrays["material_index"] if index is None else index}
    return blob.pack(BLOB_KIND, meta, arrays)


@pytest.mark.parametrize("data, words", [
    (lambda: _mesh_blob(local=np.zeros((0, 3, 3), np.float32), index=np.zeros(0, np.int32)), "corners"),
    (lambda: _mesh_blob(local=np.full((2, 3, 3), np.nan, np.float32)), "NaN"),
    (lambda: _mesh_blob(local=np.zeros((2, 9), np.float32)), "corners"),
    (lambda: _mesh_blob(local=np.zeros((2, 3, 3), np.float64)), "corners"),
    (lambda: _mesh_blob(index=np.array([0, 7], np.int32)), "material indices"),
    (lambda: _mesh_blob(index=np.array([0], np.int32)), "material indices"),
    (lambda: _mesh_blob(materials=[{"name": "a", "kd": [math.nan, 0, 0]}]), "kd"),
    (lambda: _mesh_blob(materials=[{"name": "a", "kd": [1, 2]}]), "kd"),
    (lambda: _mesh_blob(materials="abc"), "malformed header"),  # was TypeError
    (lambda: _mesh_blob(stats=None), "malformed header"),  # was KeyError
    (lambda: _mesh_blob(stats={"source_triangles": -1, "zero_area_dropped": 0, "duplicates": 0}), "stats"),
    (lambda: _mesh_blob(centre=[0.0, math.inf, 0.0]), "centre"),
    (lambda: _mesh_blob(centre=[10**400, 0, 0]), "malformed header"),  # was OverflowError
    (lambda: _mesh_blob(sources="x.obj"), "sources"),
])
def test_forged_mesh_blob_is_refused(data, words):
    """A blob with a matching hash but no sound mesh inside: was accepted (NaN corners,
    an empty mesh, indices past the materials) or raised KeyError/TypeError (fuzzer)."""
    with pytest.raises(CacheIntegrityError, match=words):
        Mesh.from_blob(data())


def test_bvh_entry_with_a_forged_infinite_offset():
    """decode_entry caught KeyError/TypeError/ValueError from unpack, not OverflowError."""
    data, key, tris = fuzz._bvh_seeds()[2]
    header, arrays = fuzz._blob_parts(data)
    header["arrays"][0]["offset"] = math.inf
    with pytest.raises(CacheIntegrityError, match="malformed header"):
        decode_entry(_forged(header, arrays), key, len(tris), FlatBVH, triangles=tris)
