"""The OBJ bulk reader against the reference reader (rayfarm.scene.obj): bit for bit on
every shared and bundled scene and on hand-written files, the same error messages on bad
ones (the bulk reader hands those to the reference), and on random files."""

import glob
import pathlib

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from rayfarm import limits
from rayfarm.errors import SceneError
from rayfarm.scene import obj
from rayfarm.scene.mesh import load_mesh
from tests.conftest import EXAMPLES, SCENES, requires_shared

FIELDS = ("positions", "index", "sizes", "face_material", "uv")


def assert_same_faces(bulk, reference):
    """Every array of two readers' results equal in dtype, shape and bytes; names equal."""
    for name in FIELDS:
        a, b = getattr(bulk, name), getattr(reference, name)
        assert (a is None) == (b is None), name
        if a is not None:
            assert a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes(), name
    assert bulk.material_names == reference.material_names and bulk.mtllibs == reference.mtllibs


def read_both(path):
    """``(bulk, reference)`` results; the bulk reader must read the file itself."""
    data = pathlib.Path(path).read_bytes()
    return obj._read_bulk(path, data), obj._read_reference(path, data)


def write(tmp_path, text, name="a.obj"):
    path = tmp_path / name
    path.write_bytes(text.encode("latin-1") if isinstance(text, str) else text)
    return path


SCENE_OBJS = sorted(glob.glob(str(SCENES / "*" / "*.obj")))
EXAMPLE_OBJS = sorted(glob.glob(str(EXAMPLES / "**" / "*.obj"), recursive=True))


@requires_shared
@pytest.mark.parametrize("path", SCENE_OBJS, ids=lambda p: p.split("/")[-1])
def test_bulk_reads_every_shared_scene_as_the_reference(path):
    assert_same_faces(*read_both(pathlib.Path(path)))


@pytest.mark.parametrize("path", EXAMPLE_OBJS, ids=lambda p: p.split("/")[-1])
def test_bulk_reads_every_bundled_scene_as_the_reference(path):
    assert_same_faces(*read_both(pathlib.Path(path)))


# Triangle, quad (negative indices, a tab), pentagon with v/vt/vn corners, then a quad
# of v//vn corners counting back from a later block of positions; two materials.
MIXED = (
    "mtllib m.mtl\n"
    "v 0 0 0\nv\t1 0 0\nv 1 1 0\nv 0 1 0\nv 0.5 1.5 0\n"
    "vt 0 0\nvt 1 0\nvt 1 1\n"
    "usemtl red\n"
    "f 1 2 3\n"
    "f\t-5 -4\t-3 -2\n"
    "usemtl blue\n"
    "f 1/1/1 2/2/1 3/3/1 5/-1/1 4/-2/1\n"
    "v 0 0 2\nv 2 0 2\nv 2 2 2\nv 0 2 2\n"
    "f -4//1 -3//1 -2//1 -1//1\n"
)


def test_mixed_polygons_negative_indices_and_tabs(tmp_path):
    path = write(tmp_path, MIXED)
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 1 0 0\nnewmtl blue\nKd 0 0 1\n")
    bulk, reference = read_both(path)
    assert_same_faces(bulk, reference)
    mesh = load_mesh(path)
    p = {1: (0, 0, 0), 2: (1, 0, 0), 3: (1, 1, 0), 4: (0, 1, 0), 5: (0.5, 1.5, 0),
         6: (0, 0, 2), 7: (2, 0, 2), 8: (2, 2, 2), 9: (0, 2, 2)}
    fans = [(1, 2, 3),  # the triangle
            (1, 2, 3), (1, 3, 4),  # -5 -4 -3 -2 after 5 positions: 1 2 3 4
            (1, 2, 3), (1, 3, 5), (1, 5, 4),  # the pentagon, fanned from its first corner
            (6, 7, 8), (6, 8, 9)]  # -4 .. -1 after 9 positions: 6 7 8 9
    np.testing.assert_array_equal(mesh.triangles, np.array([[p[i] for i in f] for f in fans], np.float32))
    assert [m.name for m in mesh.materials] == ["red", "blue"]
    np.testing.assert_array_equal(mesh.material_index, [0, 0, 0, 1, 1, 1, 1, 1])
    uv = {1: (0, 0), 2: (1, 0), 3: (1, 1)}  # vt -1, -2 after 3 vt lines: 3, 2
    np.testing.assert_array_equal(mesh.uv[:3], 0.0)  # no vt in the first two faces' corners
    np.testing.assert_array_equal(mesh.uv[3:6], [[uv[1], uv[2], uv[3]], [uv[1], uv[3], uv[3]], [uv[1], uv[3], uv[2]]])
    np.testing.assert_array_equal(mesh.uv[6:], 0.0)  # v//vn: none


# Valid files the bulk reader must read exactly as the reference does (whether it reads
# them itself or hands them over): formats and layouts exporters write.
VALID = {
    "crlf": "v 0 0 0\r\nv 1 0 0\r\nv 0 1 0\r\n\r\nf 1 2 3\r\n",
    "old mac line ends": "v 0 0 0\rv 1 0 0\rv 0 1 0\rf 1 2 3\r",
    "no final newline": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3",
    "fixed point": "v 0.500000 -0.000000 1.250000\nv -1.000000 2.000000 0.000001\nv 3.141593 0.000000 -0.000000\n"
                   "f 1 2 3\n",
    "fixed point, last line unterminated": "v 0.50 1.00 2.00\nv 1.00 0.00 0.00\nf 1 2 3\nv 0.00 1.00 0.00",
    "mixed decimals and exponents": "v 1e-3 2.5E+2 -0\nv .5 -.25 +3\nv 1 0.1234567890123456789 1e10\nf 1 2 3\n",
    "w and vertex colours": "v 0 0 0 1\nv 1 0 0 0.5 0.2 0.3\nv 0 1 0 1 1 1\nf 1 2 3\n",
    "many places": "v 0.1234567890123456 0.0 0.0\nv 1.1234567890123456 0.0 0.0\nv 0.1 1.1 0.1\nf 1 2 3\n",
    "spaces and tabs": "v  0\t0   0  \nv\t1 0 0\t\nv 0  1 0\nf  1\t2  3 \n",
    "groups and comments": "# c\no thing\ng a b\ns off\nv 0 0 0\nv 1 0 0\nv 0 1 0\nvn 0 0 1\n#x\nl 1 2\n"
                           "p 1\nf 1 2 3\n",
    "quads of all forms": "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvt 1 1\nvn 0 0 1\n"
                          "f 1/1/1 2/2/1 3/1/1 4/2/1\nf 1//1 2//1 3//1\nf 1/2 2/1 3/2\nf 1 2 3 4\nf 1/1/ 2/2/ 3/1/\n",
    "faces before vt": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\nvt 0.5\nvt 0.1 0.2 0.3\nf 1/1 2/-1 3/2\n",
    "positive index to a later vertex": "v 0 0 0\nf 1 2 3\nv 1 0 0\nv 0 1 0\n",
    "interleaved objects": "v 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl a\nf -3 -2 -1\nv 0 0 1\nv 1 0 1\nv 0 1 1\n"
                           "usemtl b\nf -3 -2 -1\nusemtl a\nf 1 5 6\nusemtl\nf 4 5 6\n",
    "indented statement": "v 0 0 0\n  v 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "comment after a vertex": "v 0 0 0 # origin\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "junk after three coordinates": "v 0 0 0 junk\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    "junk in a vn field": "v 0 0 0\nv 1 0 0\nv 0 1 0\nvt 0 0\nf 1/1/x 2/1/x 3/1/x\n",
    "vertical tab": "v 0 0 0\nv 1 0 0\x0b\nv 0 1 0\nf 1 2 3\n",
    "non-ASCII names": "mtllib caf\xe9.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nusemtl m\xe9tal \xa0x\nf 1 2 3\n",
    "leading zeros and plus signs": "v 0 0 0\nv 1 0 0\nv 0 1 0\nf +1 002 0003\n",
}


@pytest.mark.parametrize("name", sorted(VALID))
def test_valid_files_read_as_the_reference_reads_them(tmp_path, name):
    path = write(tmp_path, VALID[name])
    data = path.read_bytes()
    reference = obj._read_reference(path, data)
    try:
        assert_same_faces(obj._read_bulk(path, data), reference)
    except obj._NotBulk:
        pass  # handed to the reference: read_obj's result is the reference's by construction
    part = obj.read_obj(path)
    assert len(part.triangles) == int((reference.sizes - 2).sum())


@pytest.mark.parametrize("name", ["crlf", "fixed point", "mixed decimals and exponents", "w and vertex colours",
                                  "many places", "spaces and tabs", "groups and comments", "quads of all forms",
                                  "faces before vt", "interleaved objects", "non-ASCII names", "old mac line ends",
                                  "no final newline", "fixed point, last line unterminated",
                                  "leading zeros and plus signs"])
def test_common_layouts_are_read_in_bulk(tmp_path, name):
    """Not handed over to the per-line reader: these are what big files look like."""
    path = write(tmp_path, VALID[name])
    obj._read_bulk(path, path.read_bytes())


def test_fixed_point_decimals_are_the_nearest_doubles(tmp_path):
    """m / 10**places, with both exact, is float() of the text, -0.0 included."""
    rng = np.random.default_rng(4)
    values = rng.uniform(-1000, 1000, size=(3000, 3))
    values[::50] = 0.0
    text = "".join(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in values) + "f 1 2 3\n"
    path = write(tmp_path, text)
    positions = obj._read_bulk(path, path.read_bytes()).positions
    expected = np.array([[float(t) for t in line.split()[1:]] for line in text.splitlines()[:-1]])
    assert positions.tobytes() == expected.tobytes()
    assert np.signbit(positions).sum() == np.signbit(expected).sum()  # "-0.000000" stays -0.0


# Bad files: the bulk reader gives them to the reference, so the message is its own.
BAD = {
    "face index 0": "f 1 2 0\n",
    "index past the end": "f 1 2 9\n",
    "negative index before its vertex": "f -1 -2 -4\n",
    "two corners": "f 1 2\n",
    "bad number": "v 1 2e 3\nf 1 2 3\n",
    "nan vertex": "v nan 0 0\nf 1 2 3\n",
    "inf vertex": "v 1e400 0 0\nf 1 2 3\n",
    "unknown statement": "<html>\nf 1 2 3\n",
    "corner without position": "f /1 2 3\n",
    "vt index out of range": "vt 0 0\nf 1/5 2/1 3/1\n",
    "vt past float32": "vt 1e300 0\nf 1/1 2/1 3/1\n",
    "vertex with two coordinates": "v 1 2\nf 1 2 3\n",
    "NUL byte": "v 0 0 0\0\nf 1 2 3\n",
    "bad face token": "f 1 2 x\n",
    "no faces": "",
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_files_give_the_reference_error(tmp_path, name):
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\n" + BAD[name])
    with pytest.raises(SceneError) as expected:
        obj._read_reference(path, path.read_bytes())
    with pytest.raises(obj._NotBulk):
        obj._read_bulk(path, path.read_bytes())
    with pytest.raises(SceneError) as got:
        obj.read_obj(path)
    assert str(got.value) == str(expected.value)


def test_the_face_count_is_checked_before_any_number_is_parsed(tmp_path, monkeypatch):
    """More f lines than the limit fails on the limit, not on the garbage in them."""
    monkeypatch.setattr(limits, "MAX_SCENE_TRIANGLES", 4)
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\n" + "f x y z\n" * 5)
    with pytest.raises(SceneError, match="MAX_SCENE_TRIANGLES"):
        obj.read_obj(path)


def test_polygons_count_every_triangle_against_the_limit(tmp_path, monkeypatch):
    monkeypatch.setattr(limits, "MAX_SCENE_TRIANGLES", 4)
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nv 0 2 0\nv 2 2 0\nv 3 3 0\n" + "f 1 2 3 4 5 6 7\n")
    with pytest.raises(SceneError, match="5 triangles.*MAX_SCENE_TRIANGLES"):
        obj.read_obj(path)


# --------------------------------------------------------------------------- random files

# Mostly what files hold, now and then something the reference rejects (a sampled list
# with repeats weighs the choice).
_GOOD_NUMBER = st.one_of(
    st.integers(-3, 3).map(str),
    st.floats(-10, 10, allow_nan=False).map(lambda x: f"{x:.6f}"),
    st.floats(-1e6, 1e6, allow_nan=False).map(repr),
    st.sampled_from(["-0.000000", "1e-3", ".5", "+2", "0.10", "-7.25"]),
)
_NUMBER = st.one_of(*[_GOOD_NUMBER] * 8, st.sampled_from(["nan", "1e400", "x", "1.2.3"]))
_INDEX = st.sampled_from(["1", "2", "3", "-1", "-2", "-3"] * 12 + ["0", "9", "x", "", "+1", "007", "-9"])


@st.composite
def _corner(draw):
    form = draw(st.sampled_from(["{v}", "{v}", "{v}/{t}", "{v}/{t}/{n}", "{v}//{n}", "{v}/"]))
    return form.format(v=draw(_INDEX), t=draw(_INDEX), n=draw(st.integers(1, 3)))


_GOOD_LINE = st.one_of(
    st.lists(_NUMBER, min_size=3, max_size=4).map(lambda xs: "v " + " ".join(xs)),
    st.lists(_NUMBER, min_size=1, max_size=3).map(lambda xs: "vt " + " ".join(xs)),
    st.lists(_corner(), min_size=3, max_size=6).map(lambda cs: "f " + " ".join(cs)),
    st.lists(_corner(), min_size=3, max_size=4).map(lambda cs: "f " + " ".join(cs)),
    st.sampled_from(["usemtl a", "usemtl b c", "usemtl", "# note", "", "g x", "s 1", "vn 0 0 1", "o y", "mtllib m.mtl",
                     "v\t1\t1\t1", "f 1 2 3", "f -1 -2 -3", "vt 0.5 0.5"]),
)
_LINE = st.one_of(_GOOD_LINE, _GOOD_LINE, _GOOD_LINE, _GOOD_LINE, _GOOD_LINE, _GOOD_LINE,
                  st.sampled_from(["  v 0 0 0", "bogus 1", "v 1 2", "f 1 2", "vt", "f 1 2 3 # c"]))
_SEPARATOR = st.sampled_from(["\n", "\r\n"])


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=st.lists(_LINE, min_size=1, max_size=14), newline=_SEPARATOR)
def test_random_files_read_or_fail_as_the_reference_does(tmp_path, lines, newline):
    path = write(tmp_path, newline.join(["v 0 0 0", "v 1 0 0", "v 0 1 0"] + lines) + newline)
    _read_or_fail_as_the_reference(path)


@pytest.mark.parametrize("line", ["v 1.2.3 7 8.000", "v 1.23 4.5 6.78", "v 1. 5 6.0 7.0", "v 1.0-2 3.0 4.0",
                                  "v 1.00 2.00 3.00 4.00", "v 1.0e5 2.0 3.0", "v 1.0 2.0\nv 3.0 4.0 5.0 6.0",
                                  "v +-1.0 2.0 3.0", "v 1.000 2.000 .3000",
                                  "v 4.000 5.000 6.0"])  # "6.0" was 0.06: the byte 4 after its dot is "v"'s space
def test_near_fixed_point_layouts_are_not_misread(tmp_path, line):
    """Dots in the wrong places: read as the reference reads them, or an error, never a
    fixed-point misreading ("1.2.3" is not 0.123)."""
    path = write(tmp_path, f"{line}\nv 0.000 0.000 0.000\nv 1.000 0.000 0.000\nf 1 2 3\n")
    try:
        reference = obj._read_reference(path, path.read_bytes())
    except SceneError as error:
        with pytest.raises(SceneError) as got:
            obj.read_obj(path)
        assert str(got.value) == str(error)
        return
    assert_same_faces(obj._read_bulk(path, path.read_bytes()), reference)


# --------------------------------------------------------------------------- short layouts

def _short_paths_taken(path) -> tuple:
    """Whether the word-at-a-time readers took the ``v`` and the ``f`` lines."""
    lines = obj._lines(pathlib.Path(path).read_bytes())
    faces = int(np.count_nonzero(lines.kind == obj._F))
    return obj._short_fixed_point(lines) is not None, obj._short_triangles(lines, faces) is not None


def _fixed(rng, places: int, whole: int) -> str:
    """A fixed-point decimal: ``whole`` digits before the dot (0: none, ".5"), a sign or not."""
    sign = rng.choice(["", "", "-", "+"])
    digits = "".join(rng.choice(list("0123456789"), size=whole + places))
    return f"{sign}{digits[:whole]}.{digits[whole:]}"


def _short_file(rng, places: int, whole: int, separator=" ", newline="\n", faces=40) -> str:
    lines = [separator.join(["v"] + [_fixed(rng, places, whole) for _ in range(3)]) for _ in range(30)]
    zero = "0" * whole + "." + "0" * places
    lines.append(separator.join(["v", "-" + zero, zero, "+" + zero]))  # -0.0, 0.0, 0.0
    for k in range(faces):
        corners = [str(i) for i in rng.integers(1, 32, 3)]
        if k % 5 == 0:
            corners[0] = corners[0].zfill(8)  # leading zeros, 8 digits
        lines.append(separator.join(["f"] + corners))
        if k == faces // 2:
            lines.append("# a comment between two runs of faces")
    return newline.join(lines) + newline


@pytest.mark.parametrize("places, whole", [(1, 0), (1, 1), (3, 7), (6, 1), (6, 2), (6, 7), (7, 1), (8, 0), (8, 7)])
@pytest.mark.parametrize("separator, newline", [(" ", "\n"), ("\t", "\r\n"), ("  ", "\n")])
def test_short_layouts_are_read_word_at_a_time_as_the_reference(tmp_path, monkeypatch, places, whole, separator,
                                                                  newline):
    """Fixed-point positions of 1 to 8 places and 0 to 7 digits before the dot, signed
    or not, -0.0; indices of 1 to 8 digits; many pieces, the last one short, two runs."""
    monkeypatch.setattr(obj, "PIECE_LINES", 7)
    path = write(tmp_path, _short_file(np.random.default_rng(places * 10 + whole), places, whole, separator, newline))
    assert _short_paths_taken(path) == (True, True)
    assert_same_faces(*read_both(path))


@pytest.mark.parametrize("text", [
    "v 12345678.5 0.0 0.0\n",  # 8 digits before the dot
    "v 0.123456789 0.0 0.0\n",  # 9 places
    "v 0.5 0.25 0.0\n",  # places differ in a piece
    "v 1.0e5 2.0 3.0\n", "v 1.0 2.0 3.0 1.0\n", "v -+1.0 2.0 3.0\n", "v 1.0 -2.-0 3.0\n",
    "v 1.0\x012.0 3.0 4.0\n",  # a control byte the reference does not split at
])
def test_other_vertex_layouts_go_the_fromstring_way(tmp_path, monkeypatch, text):
    monkeypatch.setattr(obj, "PIECE_LINES", 2)
    body = "v 0.0 0.0 1.0\nv 1.0 0.0 0.0\n" + text + "v 0.0 1.0 0.0\nf 1 2 4\n"
    path = write(tmp_path, body)
    assert not _short_paths_taken(path)[0]
    _read_or_fail_as_the_reference(path)


@pytest.mark.parametrize("line", ["f 000000001 2 3", "f -1 -2 -3", "f +1 2 3", "f 1/1 2/1 3/1", "f 1 2 3 4",
                                  "f 1 2", "f 1 2 x", "f 1 2 3\x01"])
def test_other_face_layouts_go_the_fromstring_way(tmp_path, line):
    path = write(tmp_path, "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nf 1 2 3\n" + line + "\n")
    assert not _short_paths_taken(path)[1]
    _read_or_fail_as_the_reference(path)


@pytest.mark.parametrize("text, kind", [("v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nf 1 2\nf 3 4 1 2\n", 1),
                                        ("v 1.0 2.0\nv 3.0 4.0 5.0 6.0\nv 1.0 1.0 1.0\nf 1 2 3\n", 0)])
def test_two_and_four_tokens_are_not_three_and_three(tmp_path, text, kind):
    """Six tokens in two lines of one piece are two faces (positions) only three a line."""
    path = write(tmp_path, text)
    assert not _short_paths_taken(path)[kind]
    _read_or_fail_as_the_reference(path)


def _read_or_fail_as_the_reference(path):
    """read_obj gives the reference's faces, or its error message."""
    data = path.read_bytes()
    try:
        reference = obj._read_reference(path, data)
    except SceneError as error:
        with pytest.raises(SceneError) as got:
            obj.read_obj(path)
        assert str(got.value) == str(error)
        return
    try:
        assert_same_faces(obj._read_bulk(path, data), reference)
    except obj._NotBulk:
        pass  # the reference reads it


@pytest.mark.parametrize("line, error", [("f 1 2 3f", "bad face index '3f'"), ("f 1f 2 3", "bad face index '1f'"),
                                         ("v 1.0 2.0 v3.0", "bad vertex coordinate 'v3.0'")])
def test_a_keyword_letter_inside_a_number_is_the_reference_error(tmp_path, line, error):
    """The fromstring parsers turn every "f" (every "v") of their lines into a mark or a
    space: "f 1 2 3f" was the face 1 2 30, "v 1.0 2.0 v3.0" the position 1 2 3."""
    path = write(tmp_path, "".join(f"v {i}.0 {i % 7}.0 {i % 3}.0\n" for i in range(40)) + "f 1 2 3\n" + line + "\n")
    with pytest.raises(obj._NotBulk):
        obj._read_bulk(path, path.read_bytes())
    with pytest.raises(SceneError, match=error):
        obj.read_obj(path)


@st.composite
def _short_layout_file(draw):
    """``v`` lines of fixed-point decimals with one number of places, ``f`` lines of three
    indices; now and then a token just past the short layouts' limits (8 digits before
    the dot, other places, a doubled sign, index 0, -1 or past the end, 9 digits), or a
    line of two or four."""
    places = draw(st.integers(1, 9))
    digits = "0123456789"
    good = st.builds(lambda sign, whole, frac: f"{sign}{whole}.{frac}", st.sampled_from(["", "-", "+"]),
                     st.text(digits, max_size=7), st.text(digits, min_size=places, max_size=places))
    odd = st.one_of(st.text(digits, min_size=8, max_size=8).map(lambda w: w + ".5"),
                    st.text(digits, min_size=1, max_size=9).map(lambda f: "1." + f), st.just("+-1." + "0" * places))
    good_index = st.integers(1, 12).map(str) | st.integers(1, 12).map(lambda i: str(i).zfill(8))
    odd_index = st.sampled_from(["0", "-1", "+2", "13", "000000001", "1f"])

    def mostly(usual, rare):
        return st.integers(0, 60).flatmap(lambda k: rare if k == 0 else usual)

    def three(token):  # now and then two or four
        return mostly(st.lists(token, min_size=3, max_size=3), st.lists(token, min_size=2, max_size=4))

    vertices = draw(st.lists(three(mostly(good, odd)), min_size=3, max_size=12))
    faces = draw(st.lists(three(mostly(good_index, odd_index)), min_size=1, max_size=12))
    return ["v " + " ".join(v) for v in vertices] + ["f " + " ".join(f) for f in faces]


@settings(max_examples=200, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(lines=_short_layout_file(), newline=_SEPARATOR)
def test_random_short_layouts_read_or_fail_as_the_reference_does(tmp_path, lines, newline):
    """The word-at-a-time readers, or the fromstring ones after them, or the reference:
    the same faces or the same error."""
    obj.PIECE_LINES, saved = 4, obj.PIECE_LINES  # several pieces (monkeypatch is per test, not per example)
    try:
        _read_or_fail_as_the_reference(write(tmp_path, newline.join(lines) + newline))
    finally:
        obj.PIECE_LINES = saved
