"""The C reader of OBJ files (rayfarm.scene.native.obj_read, through obj._read_native)
against the reference reader: the same positions, corners, face sizes, materials,
libraries and texture coordinates, bit for bit, on every file it reads, and None (the
numpy readers read it) on every file outside its layout, valid or not; on hand-written,
random and shared files."""

import glob
import pathlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rayfarm.errors import SceneError
from rayfarm.scene import native, obj
from tests.conftest import SCENES, requires_shared
from tests.scene.test_obj_bulk import _LINE, _SEPARATOR, BAD, EXAMPLE_OBJS, VALID, assert_same_faces, write


@pytest.fixture(autouse=True)
def lib():
    if native.library() is None:
        pytest.skip("rayfarm.scene._native is not built here (no C compiler at install); the numpy readers run")


class _DirtyNumpy:
    """numpy, but for ``empty``, whose arrays come filled with garbage (NaN, -7): fresh
    pages are zeros, which would hide an output the C reader forgot to write."""

    def __getattr__(self, name):
        return getattr(np, name)

    @staticmethod
    def empty(shape, dtype=float, **kwargs):
        dtype = np.dtype(dtype)
        return np.full(shape, np.nan if dtype.kind == "f" else -7, dtype)


@pytest.fixture(autouse=True)
def dirty_memory(monkeypatch):
    monkeypatch.setattr(native, "np", _DirtyNumpy())


def native_or_none(path):
    """The C reader's result, checked against the reference's where it gives one: the
    same bits, but for its corners' int32 (the reference's are int64)."""
    data = pathlib.Path(path).read_bytes()
    read = obj._read_native(path)
    if read is not None:
        reference = obj._read_reference(path, data)  # never a file the reference refuses
        assert read.index.dtype == np.int32
        np.testing.assert_array_equal(read.index, reference.index)
        reference.index = read.index
        assert_same_faces(read, reference)
    return read


# test_obj_bulk's valid files that are all in the C reader's layout.
IN_LAYOUT = ["crlf", "fixed point", "no final newline", "fixed point, last line unterminated", "spaces and tabs",
             "many places", "mixed decimals and exponents", "positive index to a later vertex", "w and vertex colours", "groups and comments",
             "quads of all forms", "faces before vt", "interleaved objects", "comment after a vertex",
             "junk after three coordinates"]


@pytest.mark.parametrize("name", sorted(VALID))
def test_valid_files_are_the_reference_or_none(tmp_path, name):
    read = native_or_none(write(tmp_path, VALID[name]))
    assert (read is not None) == (name in IN_LAYOUT)


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_files_are_left_to_the_numpy_readers(tmp_path, name):
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\n" + BAD[name])
    assert obj._read_native(path) is None
    with pytest.raises(SceneError) as expected:
        obj._read_reference(path, path.read_bytes())
    with pytest.raises(SceneError) as got:
        obj.read_obj(path)
    assert str(got.value) == str(expected.value)


@pytest.mark.parametrize("faces", ["f 1 2 3\nf 3 2 1\n", "f 1 2 3 1\n"])
def test_over_the_limit_the_bulk_reader_speaks(tmp_path, monkeypatch, faces):
    """Past MAX_SCENE_TRIANGLES (a polygon's every triangle counted) the C reader steps
    aside, so the message (and which check comes first) is the bulk reader's."""
    monkeypatch.setattr(obj.limits, "MAX_SCENE_TRIANGLES", 1)
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\n" + faces)
    assert obj._read_native(path) is None
    with pytest.raises(SceneError, match="MAX_SCENE_TRIANGLES"):
        obj.read_obj(path)


# Each on its own is out of the C reader's layout, valid OBJ or not.
OUT = ["v 1e99999 0 0", "v 1e400 0 0", "v -1e309 0 0", "vt 1e39 0", "vt 0 -1e300", "v 1e 0 0", "v 1e+ 0 0", "v .e5 0 0", "v 1e5.0 0 0", "v 1.0.0 0 0", "  v 0 0 0", "v 1_0 0 0", "v 0x1p3 0 0", "v inf 0 0", "v nan 0 0",
       "v 0.%s 0 0" % ("1" * 80), "v 0 0", "v", "v 0 0 0 caf\xe9",
       "f 1 2 0", "f 1 2 0\nv 1 1 1", "f 1 2 99", "f %s1 2 3" % ("0" * 18), "f 1/%s1 2 3" % ("0" * 18),
       "f 1/%s 2 3" % ("0" * 19), "f -4 -2 -1", "f 1 2 3 # c", "f 1 2", "f", "f +1 2 3", "f 1/1/1/1 2 3", "f 1/x 2 3",
       "f 1//x 2 3", "f 1/- 2 3", "f 1 2/1 3-", "f 1/1 2/1 3/2", "f 1/-2 2 3", "f 1/0x1 2 3",
       "vt", "vt x", "vt 0 1E", "vt 0 0 \x0c", "usemtl caf\xe9", "mtllib a\x1cb", "vn 0 0 \xe9", "g a\x1fb",
       "bogus 1", "curv 0 1", "v 0\r0 0", "# caf\xe9", "#\x85", "v 0 0 \x0b0", "\tv 0 0 0", "v- 0 0 0", "vt- 0 0"]


def test_an_index_of_more_digits_than_int_reads_is_left_to_the_numpy_readers(tmp_path):
    """int() refuses a string of over 4300 digits, leading zeros too (helper-41's fuzzing
    found the C reader taking one, where the reference refused it): the C reader reads at
    most 18 digits an index, and the reference strips leading zeros where int() refuses,
    so every reader gives an index its meaning whatever the interpreter's limit."""
    for corner in ("0" * 4300 + "1", "1/" + "0" * 4300 + "1", "-" + "0" * 4300 + "1"):
        path = write(tmp_path, f"v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0.5 0.5\nf {corner} 2 3\n")
        assert obj._read_native(path) is None
        data = path.read_bytes()
        reference = obj._read_reference(path, data)
        assert reference.index.tolist() == [2 if corner.startswith("-") else 0, 1, 2]
        assert_same_faces(obj._read_bulk(path, data), reference)
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf %s 2 3\n" % ("1" * 4301))
    with pytest.raises(SceneError, match=":4: bad face index"):
        obj.read_obj(path)


@pytest.mark.parametrize("line", OUT)
def test_lines_out_of_the_layout_leave_the_file_to_the_numpy_readers(tmp_path, line):
    head = "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\n"
    path = write(tmp_path, f"{head}{line}\nf 1 2 3\n")
    assert obj._read_native(path) is None
    without = write(tmp_path, f"{head}f 1 2 3\n", "b.obj")
    assert obj._read_native(without) is not None  # the line, not the rest


# Each on its own is in the layout: the file is the reference's reading of it.
IN = ["v 1e-23 1e23 -1e-400", "v 12345678901234567 0.00000000000000000000001 0.30000000000000004", "v 0.%s 1e-99999 0" % ("1" * 60), "vt 1e-30 3.4e38", "vt 0 1e23", "v 1 0 0 1", "v 1e-3 2.5E+2 -0", "v 1.e3 -1.5e-07 0e0", "vt 1e-5 .5e1", "v 0 0 0 # c", "v 0 0 0 0.5 0.2 0.3", "vn 0 0 1", "vp 0.5", "vt 0 0", "vt 0.5", "vt 0.1 0.2 0.3",
      "vt -0 +.5", "usemtl a", "usemtl  b   c ", "usemtl", "mtllib a.mtl b.mtl", "mtllib", "o x", "g", "g a b",
      "s off", "s 1", "l 1 2", "p 1", "#", "#f 1 2", "", " \t", "f 1 2 3 4", "f 1 2 3 4 1 2", "f -1 -2 -3",
      "f 1/1 2/1 3/1", "f 1//1 2//1 3//1", "f 1/1/1 2/1/1 3/1/1", "f 1/ 2/ 3/", "f 1// 2// 3//", "f 1/0 2/-0 3/-1",
      "f 003 2 1", "f %s3 2 1" % ("0" * 17), "f 1/%s1 2/0 3" % ("0" * 17), "f 1/1/-1 2 3", "f\t1\t2\t3", "f 1 2 3 ", "f 3 4 5"]


@pytest.mark.parametrize("line", IN)
def test_lines_in_the_layout_are_read_as_the_reference_reads_them(tmp_path, line):
    for head in ("v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\n", "v 0 0 0\nv 1 0 0\nv 0 1 0\n"):
        path = write(tmp_path, f"{head}{line}\nf 1 2 3\nv 1 1 1\nv 2 2 2\nf -1 -2 -3\n")
        assert native_or_none(path) is not None, head


def test_corners_as_the_reference_reads_them(tmp_path):
    """Polygons, negative and later indices, uv fields of every form, faces before the
    first vt line (their uv fields ignored: (0, 0)), materials used again and named
    with runs of blanks, libraries; every field checked, not only that both agree."""
    path = write(tmp_path, "mtllib a.mtl b.mtl\nmtllib c.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\n"
                           "f 1/7 2/9 3/0\nvt 0.25 0.5\nvt 0.75\nusemtl  red  one \nf 1/1 2/2/1 -1//1 -4/-1\n"
                           "usemtl blue\nf 4 3 2\nusemtl red one\nf 1/-2 2/ 3/0\nf 2 6 3\nv 0 0 1\nv 1 0 1\nv 1 1 1\n")
    read = native_or_none(path)
    assert read is not None
    assert read.index.tolist() == [0, 1, 2, 0, 1, 3, 0, 3, 2, 1, 0, 1, 2, 1, 5, 2]
    assert read.sizes.tolist() == [3, 4, 3, 3, 3]
    assert read.face_material.tolist() == [-1, 0, 1, 0, 0]
    assert read.material_names == ["red one", "blue"] and read.mtllibs == ["a.mtl", "b.mtl", "c.mtl"]
    uv = [[0, 0]] * 3 + [[0.25, 0.5], [0.75, 0], [0, 0], [0.75, 0]] + [[0, 0]] * 3 + [[0.25, 0.5], [0, 0], [0, 0]] \
        + [[0, 0]] * 3
    assert read.uv.dtype == np.float32 and read.uv.tolist() == uv


def test_a_vt_after_the_last_face_gives_no_uv(tmp_path):
    read = native_or_none(write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1/1 2/1 3/1\nvt 0 0\n"))
    assert read is not None and read.uv is None


def test_decimals_are_the_nearest_doubles(tmp_path):
    """Every decimal form it reads (signs, no digit before or after the dot, leading zeros,
    15 significant digits, 22 places, -0, exponents; past the exact path strtod's: 17 and
    40 digits, subnormals, the extremes) is float() of its text, in v and vt lines (vt: then
    rounded to float32, in a second file: the shortest reprs would overflow it)."""
    rng = np.random.default_rng(8)
    tokens = ["-0", "+0.0", "-0.000000", "1.", ".5", "-.25", "+3", "007.50", "0.1", "0.3", "123456789012345",
              "0.000000000000000000001", "9007199254740991", "-900719925474099.1",  # 2^53 - 1: the last exact
              "1e-3", "2.5E+2", "-1.5e-07", "1.e3", "123456789012345e-22", "9007199254740991e22", "0e0", "-0e5",
              "0.00000000000000000000001e5", "7E22", "-3e-22"]
    tokens += [f"{x:.6e}" for x in rng.uniform(-1, 1, 300) * 10.0 ** rng.integers(-15, 16, 300)]
    # past the exact path, strtod's: shortest reprs of 17 digits, 40 digits, subnormals, the extremes
    tokens += [repr(float(x)) for x in rng.standard_normal(300) * 10.0 ** rng.integers(-300, 300, 300)]
    tokens += [f"{x:.40f}" for x in rng.uniform(-1, 1, 30)] + [f"{x:.25e}" for x in rng.uniform(-1, 1, 30)]
    tokens += ["4.9e-324", "2e-324", "-2.2250738585072014e-308", "1.7976931348623157e308", "0.30000000000000004",
               "9007199254740993", "123456789012345678901234567890", "1e-9999", "-0e-9999"]
    tokens += [f"{x:.{p}f}" for x, p in zip(rng.uniform(-1e4, 1e4, 300), rng.integers(0, 11, 300))]  # <= 15 digits
    tokens += [f"{x:.15f}" for x in rng.uniform(-1, 1, 300)]  # 15 places: the most below 2^53
    while len(tokens) % 3:
        tokens.append("1")
    lines = [f"v {a} {b} {c}" for a, b, c in zip(tokens[0::3], tokens[1::3], tokens[2::3])]
    read = native_or_none(write(tmp_path, "\n".join(lines + ["f 1 2 3"]) + "\n"))
    assert read is not None
    expected = np.array([[float(t) for t in line.split()[1:]] for line in lines])
    assert read.positions.tobytes() == expected.tobytes()  # -0.0 kept, to the bit
    assert np.signbit(read.positions).sum() == np.signbit(expected).sum() > 3
    small = [t for t in tokens if abs(float(t)) <= float(np.finfo(np.float32).max)]
    uvs = [f"vt {u} {v}" for u, v in zip(small[0::2], small[1::2])]
    faces = [f"f 1 2 3/{k}" for k in range(1, len(uvs) + 1)]
    read = native_or_none(write(tmp_path, "\n".join(["v 0 0 0", "v 1 0 0", "v 0 1 0"] + uvs + faces) + "\n", "uv.obj"))
    assert read is not None
    uv = np.array([[float(t) for t in line.split()[1:]] for line in uvs], np.float32)  # rounded once, to float32
    assert read.uv[2::3].tobytes() == uv.tobytes() and len(uv) > 500


# What the big files look like: fixed-point or shortest-repr decimals, comments, and
# what exporters write besides: vt, vn, groups, materials, polygons, negative indices.
_DIGITS = "0123456789"
_DECIMAL = st.one_of(
    st.floats(-1e6, 1e6, allow_nan=False).map(lambda x: f"{x:.6f}"),
    st.floats(-10, 10, allow_nan=False).map(lambda x: repr(round(x, 8))).filter(lambda s: "e" not in s),
    st.builds(lambda sign, whole, frac: f"{sign}{whole}.{frac}", st.sampled_from(["", "-", "+"]),
              st.text(_DIGITS, min_size=1, max_size=7), st.text(_DIGITS, max_size=8)),
    st.integers(-10**6, 10**6).map(str),
)
_BLANK = st.sampled_from([" ", "\t", "  ", " \t"])
_NAME = st.text(st.characters(min_codepoint=33, max_codepoint=126), min_size=1, max_size=6)
# Three positions and, in some files, one vt line come first: these are always in range.
_POSITION = st.sampled_from(["1", "2", "3", "-1", "-2", "-3", "02"])
_UV_FIELD = st.sampled_from(["1", "-1", "0", "", "-0"])


@st.composite
def _corner(draw):
    form = draw(st.sampled_from(["{v}", "{v}", "{v}/{t}", "{v}/{t}/{n}", "{v}//{n}", "{v}/"]))
    return form.format(v=draw(_POSITION), t=draw(_UV_FIELD), n=draw(st.sampled_from(["1", "-1", ""])))


@st.composite
def _exporter_line(draw):
    kind = draw(st.sampled_from(["v", "v", "vt", "vn", "f", "f", "f", "usemtl", "mtllib", "g", "#", ""]))
    gap = draw(_BLANK)
    if kind == "v":
        extra = draw(st.sampled_from(["", " ", " 1", " 0.5 0.2 0.3"]))
        return "v" + gap + gap.join(draw(st.lists(_DECIMAL, min_size=3, max_size=3))) + extra
    if kind == "vt":
        return "vt" + gap + gap.join(draw(st.lists(_DECIMAL, min_size=1, max_size=3)))
    if kind == "vn":
        return "vn" + gap + gap.join(draw(st.lists(_DECIMAL, min_size=3, max_size=3)))
    if kind == "f":
        return "f" + gap + gap.join(draw(st.lists(_corner(), min_size=3, max_size=6)))
    if kind in ("usemtl", "mtllib", "g"):
        return kind + "".join(draw(_BLANK) + n for n in draw(st.lists(_NAME, max_size=3)))
    if kind == "#":
        return "#" + draw(st.text(st.characters(min_codepoint=32, max_codepoint=126), max_size=12))
    return draw(st.sampled_from(["", " ", "\t"]))


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(data=st.data(), newline=_SEPARATOR)
def test_random_exporter_files_are_read_as_the_reference_reads_them(tmp_path, data, newline):
    lines = ["v 0 0 0", "v 1 0 0", "v 0 1 0"] + data.draw(st.sampled_from([[], ["vt 0.5 0.25"]]))
    lines += data.draw(st.lists(_exporter_line(), min_size=1, max_size=20)) + ["f 1 2 3"]
    path = write(tmp_path, newline.join(lines) + data.draw(st.sampled_from([newline, ""])))
    assert native_or_none(path) is not None


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(_LINE, min_size=1, max_size=14), newline=_SEPARATOR)
def test_random_files_are_the_reference_or_none(tmp_path, lines, newline):
    """The bulk reader's random files (every statement, bad ones too)."""
    native_or_none(write(tmp_path, newline.join(["v 0 0 0", "v 1 0 0", "v 0 1 0"] + lines) + newline))


@requires_shared
@pytest.mark.parametrize("path", sorted(glob.glob(str(SCENES / "*" / "*.obj"))), ids=lambda p: p.split("/")[-1])
def test_every_shared_scene_is_read_by_the_c_reader(path):
    assert native_or_none(pathlib.Path(path)) is not None


@pytest.mark.parametrize("path", EXAMPLE_OBJS, ids=lambda p: p.split("/")[-1])
def test_every_bundled_scene_is_read_by_the_c_reader(path):
    assert native_or_none(pathlib.Path(path)) is not None


# A file whose usemtl, mtllib and face lines cross the boundaries of small blocks.
_BLOCKED = ("mtllib a.mtl b.mtl\nv 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0.25 0.5\nusemtl  red  one \n"
            "f 1/1 2/1/1 -1//1 -4/-1\r\nusemtl blue\nf 4 3 2\nmtllib c.mtl\nusemtl red one\n# a comment\nf 1/-1 2/ 3/0")


@pytest.mark.parametrize("block", [1, 2, 3, 5, 8, 13, 64])
def test_blocks_of_any_size_read_as_one(tmp_path, monkeypatch, block):
    """The reader reads a block of lines at a time into one buffer (grown for a longer
    line): every block size gives the reading of the whole file at once."""
    path = write(tmp_path, _BLOCKED)
    whole = native_or_none(path)
    monkeypatch.setattr(native, "OBJ_BLOCK_BYTES", block)
    blocked = native_or_none(path)
    assert whole is not None and blocked is not None
    np.testing.assert_array_equal(blocked.index, whole.index)
    assert_same_faces(blocked, whole)
    assert blocked.material_names == ["red one", "blue"] and blocked.mtllibs == ["a.mtl", "b.mtl", "c.mtl"]


def test_a_line_past_the_longest_is_left_to_the_numpy_readers(tmp_path, monkeypatch):
    monkeypatch.setattr(native, "OBJ_BLOCK_BYTES", 8)
    monkeypatch.setattr(native, "MAX_OBJ_LINE_BYTES", 32)
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\n#" + "x" * 40 + "\nf 1 2 3\n")
    assert obj._read_native(path) is None
    monkeypatch.setattr(native, "MAX_OBJ_LINE_BYTES", 64)
    assert native_or_none(path) is not None


@pytest.mark.parametrize("change", ["v 0 0 1\nf 1 2 4\n", None])
def test_a_file_changed_between_the_passes_is_left_to_the_numpy_readers(tmp_path, monkeypatch, change):
    """The counts come from a first pass over the file and the values from a second: a
    file that grew or was cut in between is not read from both (the numpy readers then
    read it as it is)."""
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nf 3 2 1\n"
    path = write(tmp_path, text)
    counted = native.obj_counts

    def count_then_change(lib, file):
        counts = counted(lib, file)
        write(tmp_path, text + change if change else text[:-8])
        return counts

    monkeypatch.setattr(native, "obj_counts", count_then_change)
    assert obj._read_native(path) is None
    monkeypatch.setattr(native, "obj_counts", counted)
    reference = obj._read_reference(path, path.read_bytes())
    assert len(obj.read_obj(path).triangles) == len(reference.sizes) == (3 if change else 1)


def test_where_the_decimal_point_is_not_a_dot_strtod_is_not_asked(tmp_path, monkeypatch):
    """strtod reads the C locale's decimal point: under a locale whose point is ","
    only the exact path reads decimals (still float()'s bits), and a file with a decimal
    past it is left to the numpy readers."""
    monkeypatch.setattr(native.locale, "localeconv", lambda: {"decimal_point": ","})
    exact = write(tmp_path, "v 0.5 1e-3 -2\nv 1 0 0\nv 0 1 0\nf 1 2 3\n")
    assert native_or_none(exact).positions[0].tolist() == [0.5, 0.001, -2.0]
    past = write(tmp_path, "v 0.30000000000000004 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "b.obj")
    assert obj._read_native(past) is None
