"""The C reader of plain OBJ files (rayfarm.scene.native.obj_plain, through
obj._read_plain) against the reference reader: the same positions, corners and counts,
bit for bit, on every file it reads, and None (the numpy readers read it) on every file
outside its layout, valid or not; on hand-written, random and shared files."""

import glob
import pathlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rayfarm.errors import SceneError
from rayfarm.scene import native, obj
from tests.conftest import SCENES, requires_shared
from tests.scene.test_obj_bulk import _LINE, _SEPARATOR, BAD, VALID, assert_same_faces, write


@pytest.fixture(autouse=True)
def lib():
    if native.library() is None:
        pytest.skip("rayfarm.scene._native is not built here (no C compiler at install); the numpy readers run")


def plain_or_none(path):
    """The C reader's result, checked against the reference's where it gives one: the
    same bits, but for its corners' int32 (the reference's are int64)."""
    data = pathlib.Path(path).read_bytes()
    plain = obj._read_plain(path, data)
    if plain is not None:
        reference = obj._read_reference(path, data)  # never a file the reference refuses
        assert plain.index.dtype == np.int32
        np.testing.assert_array_equal(plain.index, reference.index)
        reference.index = plain.index
        assert_same_faces(plain, reference)
    return plain


PLAIN = ["crlf", "fixed point", "no final newline", "fixed point, last line unterminated", "spaces and tabs",
         "positive index to a later vertex"]  # "f +1 002 0003": no signs in its faces


@pytest.mark.parametrize("name", sorted(VALID))
def test_valid_files_are_the_reference_or_none(tmp_path, name):
    plain = plain_or_none(write(tmp_path, VALID[name]))
    assert (plain is not None) == (name in PLAIN)


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_files_are_left_to_the_numpy_readers(tmp_path, name):
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\n" + BAD[name])
    assert obj._read_plain(path, path.read_bytes()) is None
    with pytest.raises(SceneError) as expected:
        obj._read_reference(path, path.read_bytes())
    with pytest.raises(SceneError) as got:
        obj.read_obj(path)
    assert str(got.value) == str(expected.value)


def test_over_the_limit_the_bulk_reader_speaks(tmp_path, monkeypatch):
    """Past MAX_SCENE_TRIANGLES the C reader steps aside, so the message (and which check
    comes first) is the bulk reader's."""
    monkeypatch.setattr(obj.limits, "MAX_SCENE_TRIANGLES", 1)
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 3 2 1\n")
    assert obj._read_plain(path, path.read_bytes()) is None
    with pytest.raises(SceneError, match="MAX_SCENE_TRIANGLES"):
        obj.read_obj(path)


# Each on its own is out of the plain layout, valid OBJ or not.
OUT = ["v 1e-3 0 0", "v 1 0 0 1", "v 1.0.0 0 0", "v 0 0 0 # c", "  v 0 0 0", "v 1_0 0 0", "v 0x1p3 0 0",
       "v inf 0 0", "v nan 0 0", "v 12345678901234567 0 0", "v 0.00000000000000000000001 0 0", "vn 0 0 1",
       "vt 0 0", "usemtl a", "o x", "f 1 2 3 4", "f -1 -2 -3", "f 1/1 2/1 3/1", "f 1 2 0", "f 1 2 99",
       "f 1 2 3 # c", "f 1 2", "v 0\r0 0", "# caf\xe9", "v 0 0 \x0b0", "\tv 0 0 0", "v- 0 0 0"]


@pytest.mark.parametrize("line", OUT)
def test_lines_out_of_the_layout_leave_the_file_to_the_numpy_readers(tmp_path, line):
    path = write(tmp_path, f"v 0 0 0\nv 1 0 0\nv 0 1 0\n{line}\nf 1 2 3\n")
    assert obj._read_plain(path, path.read_bytes()) is None
    plain_free = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "b.obj")
    assert obj._read_plain(plain_free, plain_free.read_bytes()) is not None  # the line, not the rest


def test_decimals_are_the_nearest_doubles(tmp_path):
    """Every decimal form it reads (signs, no digit before or after the dot, leading zeros,
    15 significant digits, 22 places, -0) is float() of its text."""
    rng = np.random.default_rng(8)
    tokens = ["-0", "+0.0", "-0.000000", "1.", ".5", "-.25", "+3", "007.50", "0.1", "0.3", "123456789012345",
              "0.000000000000000000001", "9007199254740991", "-900719925474099.1"]  # 2^53 - 1: the last exact
    tokens += [f"{x:.{p}f}" for x, p in zip(rng.uniform(-1e4, 1e4, 300), rng.integers(0, 11, 300))]  # <= 15 digits
    tokens += [f"{x:.15f}" for x in rng.uniform(-1, 1, 300)]  # 15 places: the most below 2^53
    while len(tokens) % 3:
        tokens.append("1")
    lines = [f"v {a} {b} {c}" for a, b, c in zip(tokens[0::3], tokens[1::3], tokens[2::3])]
    path = write(tmp_path, "\n".join(lines + ["f 1 2 3"]) + "\n")
    plain = plain_or_none(path)
    assert plain is not None
    expected = np.array([[float(t) for t in line.split()[1:]] for line in lines])
    assert plain.positions.tobytes() == expected.tobytes()  # -0.0 kept, to the bit
    assert np.signbit(plain.positions).sum() == np.signbit(expected).sum() > 3


# What the big files look like: fixed-point or shortest-repr decimals, f a b c, comments.
_DIGITS = "0123456789"
_DECIMAL = st.one_of(
    st.floats(-1e6, 1e6, allow_nan=False).map(lambda x: f"{x:.6f}"),
    st.floats(-10, 10, allow_nan=False).map(lambda x: repr(round(x, 8))).filter(lambda s: "e" not in s),
    st.builds(lambda sign, whole, frac: f"{sign}{whole}.{frac}", st.sampled_from(["", "-", "+"]),
              st.text(_DIGITS, min_size=1, max_size=7), st.text(_DIGITS, max_size=8)),
    st.integers(-10**6, 10**6).map(str),
)
_BLANK = st.sampled_from([" ", "\t", "  ", " \t"])


@st.composite
def _plain_line(draw, n_v):
    kind = draw(st.sampled_from(["v", "v", "v", "f", "f", "#", ""]))
    gap = draw(_BLANK)
    if kind == "v":
        return "v" + gap + gap.join(draw(st.lists(_DECIMAL, min_size=3, max_size=3))) + draw(st.sampled_from(["", " "]))
    if kind == "f":
        return "f" + gap + gap.join(str(i) for i in draw(st.lists(st.integers(1, n_v), min_size=3, max_size=3)))
    if kind == "#":
        return "#" + draw(st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=12))
    return draw(st.sampled_from(["", " ", "\t"]))


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), newline=_SEPARATOR)
def test_random_plain_files_are_read_as_the_reference_reads_them(tmp_path, data, newline):
    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0"] + data.draw(st.lists(_plain_line(3), min_size=1, max_size=20))
    lines.append("f 1 2 3")
    path = write(tmp_path, newline.join(lines) + data.draw(st.sampled_from([newline, ""])))
    assert plain_or_none(path) is not None


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(_LINE, min_size=1, max_size=14), newline=_SEPARATOR)
def test_random_files_are_the_reference_or_none(tmp_path, lines, newline):
    """The bulk reader's random files (every statement, bad ones too)."""
    plain_or_none(write(tmp_path, newline.join(["v 0 0 0", "v 1 0 0", "v 0 1 0"] + lines) + newline))


@requires_shared
@pytest.mark.parametrize("path", sorted(glob.glob(str(SCENES / "*" / "*.obj"))), ids=lambda p: p.split("/")[-1])
def test_shared_scenes_are_the_reference_or_none(path):
    plain_or_none(pathlib.Path(path))
