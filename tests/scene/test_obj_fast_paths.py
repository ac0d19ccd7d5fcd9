"""The OBJ bulk reader's cheaper passes against the plain code they replace: the byte
classes behind the encoding check, line ends written into one array, the SWAR digits
in place, and per-face material indices of files with one material slot."""

import numpy as np
import pytest

from rayfarm.scene import obj
from rayfarm.scene.mesh import load_mesh


def reference_encoding(data):
    """obj._encoding as it was: seven searches, then bytes.isascii."""
    if b"\0" in data:
        return "NUL bytes"
    for control in obj._ODD_CONTROLS:
        if data.find(control) >= 0:
            return f"control character {control!r}"
    if data.isascii():
        return "ascii"
    try:
        text = data.decode("utf-8")
    except UnicodeDecodeError:
        return "Latin-1 NEL" if data.find(b"\x85") >= 0 else "latin-1"
    return "Unicode line break" if any(c in text for c in obj._UNICODE_BREAKS) else "utf-8"


def encoding_or_why(data):
    try:
        return obj._encoding(data)
    except obj._NotBulk as why:
        return str(why)


def byte_strings():
    rng = np.random.default_rng(4)
    text = b"v 1.0 2.0 3.0\nf 1 2 3\n" * 500
    yield b""
    yield text
    for extra in (b"\t", b"\r\n", b"\0", b"\x0b", b"\x0c", b"\x1c", b"\x1f", b"\x01", b"\xc3\xa9", b"\xe9",
                  b"\x85", "\u2028".encode(), b"\x0b\x00", b"\x1f\x0b"):
        for at in (0, len(text) // 2, len(text)):
            yield text[:at] + extra + text[at:]
    for _ in range(20):
        yield bytes(rng.integers(0, 256, int(rng.integers(1, 3000)), dtype=np.uint8))


@pytest.mark.parametrize("step", [7, 1 << 20])
def test_encoding_is_the_searches(monkeypatch, step):
    monkeypatch.setattr(obj, "PASS_STEP", step)  # the odd byte in any chunk
    for data in byte_strings():
        assert encoding_or_why(data) == reference_encoding(data), data[:40]


@pytest.mark.parametrize("step", [5, 64, 1 << 20])
def test_line_ends_are_every_newline(monkeypatch, step):
    monkeypatch.setattr(obj, "PASS_STEP", step)
    for data in (b"", b"\n", b"v 1 2 3", b"v 1 2 3\n\nf 1 2 3", b"a\nbb\nccc\n", b"x" * 100 + b"\n" * 7 + b"y"):
        lines = obj._lines(data)
        ends = [i for i, b in enumerate(data) if b == ord("\n")] + ([len(data)] if data and data[-1:] != b"\n" else [])
        assert lines.ends.tolist() == ends
        assert lines.starts.tolist() == [0, *[e + 1 for e in ends[:-1]]][:len(ends)]


def test_word_digits_are_the_digits():
    """Every length 0..8 of random digit words (the bytes below the number arbitrary)."""
    rng = np.random.default_rng(6)
    for length in range(9):
        digits = rng.integers(0, 10, (2000, 8))
        noise = rng.integers(0, 256, (2000, 8))
        word = np.where(np.arange(8) >= 8 - length, digits + ord("0"), noise).astype(np.uint8)
        words = np.ascontiguousarray(word).view("<u8").reshape(-1)
        expected = [int("".join(map(str, d[8 - length:])) or "0") for d in digits]
        kept = words.copy()
        assert obj._word_digits_of(words, length).tolist() == expected
        assert obj._word_digits_of(words, np.full(2000, length)).tolist() == expected
        assert (words == kept).all()  # the words are not written


def test_one_material_slot_is_zeros_not_a_gather(tmp_path):
    """No usemtl: material 0 for every face, as np.zeros; a usemtl before every face:
    the slot's index; usemtl after some faces: the default for those."""
    tris = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 0 0 1\n" + "f 1 2 3\nf 1 2 4\n" * 3
    (tmp_path / "a.obj").write_text(tris)
    mesh = load_mesh(tmp_path / "a.obj")
    assert mesh.material_index.tolist() == [0] * 6 and [m.name for m in mesh.materials] == ["default"]
    (tmp_path / "m.mtl").write_text("newmtl red\nKd 1 0 0\nnewmtl blue\nKd 0 0 1\n")
    (tmp_path / "b.obj").write_text("mtllib m.mtl\nusemtl blue\n" + tris)
    mesh = load_mesh(tmp_path / "b.obj")
    assert mesh.material_index.tolist() == [1] * 6 and mesh.materials[1].kd == (0.0, 0.0, 1.0)
    (tmp_path / "c.obj").write_text("mtllib m.mtl\n" + tris + "usemtl red\nf 2 3 4\n")
    mesh = load_mesh(tmp_path / "c.obj")
    assert mesh.material_index.tolist() == [2] * 6 + [0] and mesh.materials[2].name == "default"


def test_per_face_of_one_slot_is_a_fresh_writable_array():
    per_face = obj._per_face(np.array([3, 0, 7], np.int32), np.broadcast_to(np.int64(-1), 5))
    assert per_face.dtype == np.int32 and per_face.tolist() == [7] * 5 and per_face.flags.writeable
    per_face = obj._per_face(np.array([0, 5], np.int32), np.broadcast_to(np.int64(0), 4))
    assert per_face.tolist() == [0] * 4 and per_face.flags.writeable
    assert obj._per_face(np.array([4, 5], np.int32), np.array([1, 0, 1])).tolist() == [5, 4, 5]


def test_line_starts_of_and_at_are_the_starts():
    """The starts the readers take a few at a time are those of the whole file."""
    data = b"v 1 2 3\n\nf 1 2 3\r\n# x\nusemtl m\nf 1 2 3"
    lines = obj._lines(data)
    starts = lines.starts.tolist()
    assert starts == [0, 8, 9, 18, 22, 31]
    for first in range(len(starts) + 1):
        for stop in range(first, len(starts) + 1):
            assert lines.starts_of(first, stop).tolist() == starts[first:stop]
    which = np.array([5, 0, 2, 2])
    assert lines.starts_at(which).tolist() == [starts[i] for i in which]
    assert all(int(lines.starts_at(i)) == s for i, s in enumerate(starts))


def test_line_offsets_fit_their_dtype():
    """int32 line ends only where every end, start and piece offset fits."""
    assert obj._offset_dtype(160_000_000) == np.int32
    assert obj._offset_dtype(2**31 - 2**20) == np.int64
    assert obj._offset_dtype(2**33) == np.int64
