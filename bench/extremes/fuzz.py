"""Fuzzing: every parser that reads bytes a user or a cache tier hands it, 10^5 inputs each.

Each parser is one :class:`Target`: a call on one input, the error types its docstring
documents (anything else is a finding), and a sanity check on what it accepts:

``obj``
    The OBJ/MTL reader, :func:`rayfarm.scene.mesh.load_mesh` on a small ``.obj`` and
    the ``.mtl`` it names, written to a tmpfs folder: :class:`SceneError`.
``jobspec``
    :func:`rayfarm.scene.jobspec.load_job` on a TOML file (it takes a path; the file
    is rewritten per input): :class:`JobSpecError`.
``cameras``
    :func:`rayfarm.kernels.commands.load_camera_entry`, the cameras TOML of
    ``render-still --camera``: :class:`JobSpecError`.
``tile``
    :func:`rayfarm.tileformat.decode_tile`: :class:`CacheIntegrityError`.
``mesh_blob``
    :meth:`rayfarm.scene.mesh.Mesh.from_blob` (:func:`rayfarm.blob.unpack`):
    :class:`CacheIntegrityError`.
``bvh_entry``
    :func:`rayfarm.bvh_cache.entry.decode_entry` (the blob, then
    :func:`rayfarm.bvh_cache.validate.check_bvh` on the tree, with the mesh's
    triangles most of the time): :class:`CacheIntegrityError`.

Inputs, a third each: valid seeds mutated byte-wise (bit flips, interesting bytes,
deletions, repeats up to thousands of copies, truncation, splices of two seeds, number
tokens replaced by ``nan``/``inf``/``1e308``/``-0``/huge integers, deep bracket nesting,
unicode); structure-aware mutations (the parsed TOML or JSON tree with a value
replaced, written back; blobs re-hashed after the mutation, i.e. forged entries that
get past the digest to the header and tree checks; BVH node words and leaf orders);
and inputs made from scratch from each format's vocabulary. The random source is a
``random.Random``: seeded in the bench, hypothesis' ``st.randoms()`` in
``tests/fuzz`` (the same functions, fewer inputs).

Per input: accepted (and sane), rejected with the documented error, unexpected
(any other exception, or an accepted input that is not sane) or a hang: slower than
:data:`HANG_S`, or stopped by a SIGALRM watchdog after :data:`WATCHDOG_S`. The
watchdog stops Python loops; a hang inside one C call (the first one found here:
``"nan" * 4294967295`` from a tile header, 84 s) ends when the call does and counts
as a hang by its time.

Cross-check: atheris (coverage-guided libFuzzer, ``pip install atheris``), run by hand
for 60-90 s per parser on raw bytes, re-hashing blob bodies as here, found one more
bug (numpy's SyntaxError on a blob dtype ``"(01,)<f4"``; fixed, and that vocabulary is
now in :data:`TREE_VALUES`) and nothing else; on the unfixed job spec reader it found
none of the five bugs these structure-aware mutations found within 20,000 inputs. It
is not a dependency: it stops at the first finding, is not reproducible run to run,
and this driver reaches the same code deterministically in the bench's budget.
"""

import contextlib
import copy
import dataclasses
import json
import logging
import math
import os
import pathlib
import random
import re
import shutil
import signal
import struct
import sys
import tempfile
import threading
import time
import warnings
import zlib

import numpy as np

from extremes import Row

COMMAND = ".venv/bin/python bench/bench_extremes.py --only fuzz"
FULL_INPUTS = 100_000  # per parser, the whole bench
QUICK_INPUTS = 5_000  # per parser, --quick (about 20 s)
SEED = 20240611
HANG_S = 1.0  # an input slower than this is a hang
WATCHDOG_S = 10.0  # ... and one still running after this is stopped
MAX_INPUT_BYTES = 1 << 16  # mutations stop growing an input past this


# ----------------------------------------------------------------------- vocabulary

NUMBER_TOKENS = (
    "nan", "-nan", "NaN", "inf", "-inf", "+inf", "Infinity", "-Infinity", "1e308", "-1e308", "1e309",
    "-0", "-0.0", "0", "5e-324", "1e-320", "-1", "1", "2", "3", "0.5", "2147483648", "4294967296",
    "9223372036854775807", "9223372036854775808", "-9223372036854775809", "18446744073709551616",
    "1" + "0" * 400, "0x10", "0o7", "1_000", "1e", ".", "-", "+", "1.5e+30", "\U0001d7d9", "\u0661",
)
TEXT_TOKENS = (
    "\u00e9", "\u202e", "\ufeff", "\u2028", "\u0085", "\x0b", "\x0c", "\x1c", "\x00", "\x7f", "\U0001f642",
    "\u00a0", "\ud7ff", "\\", "\\u0000", "\\ud800", '"', "'", "'''", '"""', "#", "=", "[", "]", "{", "}", ",", "/",
)
INTERESTING_BYTES = b"\x00\xff\x7f\x80\x01 \t\n\r#/-+.e[]{}\"'=,:\\"
NUMBER_RE = re.compile(rb"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?")
DEEP = (8, 64, 500, 1100, 5000)  # nesting depths: around and past Python's recursion limit
REPEATS = (2, 3, 10, 100, 1000, 4000)

# Values a structure-aware mutation puts in a TOML or JSON tree.
TREE_VALUES = (
    math.nan, math.inf, -math.inf, 1e308, -1e308, -0.0, 0.0, 5e-324, 0.5, -1.0,
    0, 1, -1, 2, 3, 4, 5, 255, 2**31, 2**32 - 1, 2**32, 2**53 + 1, 2**63 - 1, 2**63, -2**63, 2**64, 10**30, -10**30,
    True, False, None, "", "x", "inf", "nan", "materials",
    "<f4", "<i4", "|O", "O", "V0", "S9999999999", "(3,)<f4", "(01,)<f4", "(1e9,)<f4", "(3,)O", "M8[xx]",  # dtypes
    "\u00e9\U0001f642", "a" * 300, "../../etc/passwd", "{frame}", "{frame:999d}", "\x00",
    [], [0], [1.0, 2.0], [0.0, 1.0, 2.0], [0, 0, 0, 0], [math.nan, 0.0, 0.0], [math.inf, 1.0, 1.0], ["x", 1, None],
    {}, {"a": 1}, {"frame": 1},
)


def _tree_value(rng):
    """One of TREE_VALUES, a fresh copy (a tree mutated later must not change the pool)."""
    return copy.deepcopy(rng.choice(TREE_VALUES))


def _pick_position(rng, data: bytes) -> int:
    """A position in ``data`` (0 for empty)."""
    return rng.randrange(len(data) + 1)


# ----------------------------------------------------------------------- byte mutations


def _flip_bit(rng, data, seeds):
    """One bit flipped."""
    if not data:
        return bytes([rng.randrange(256)])
    i = rng.randrange(len(data))
    return data[:i] + bytes([data[i] ^ (1 << rng.randrange(8))]) + data[i + 1:]


def _set_byte(rng, data, seeds):
    """One byte set, mostly to a delimiter, NUL or 0xff."""
    if not data:
        return bytes([rng.choice(INTERESTING_BYTES)])
    i = rng.randrange(len(data))
    b = rng.choice(INTERESTING_BYTES) if rng.random() < 0.7 else rng.randrange(256)
    return data[:i] + bytes([b]) + data[i + 1:]


def _delete(rng, data, seeds):
    """A run of bytes removed."""
    i = _pick_position(rng, data)
    return data[:i] + data[i + rng.choice((1, 2, 8, 64, 1024)):]


def _truncate(rng, data, seeds):
    """The input cut short (a write that did not finish)."""
    return data[:_pick_position(rng, data)]


def _repeat(rng, data, seeds):
    """A chunk (often whole lines) repeated: huge counts of faces, keys, tables."""
    i = _pick_position(rng, data)
    if rng.random() < 0.5 and b"\n" in data:
        start = data.rfind(b"\n", 0, i) + 1
        end = data.find(b"\n", i)
        end = len(data) if end < 0 else end + 1
    else:
        start, end = i, i + rng.choice((1, 4, 16, 64))
    chunk = data[start:end]
    chunk *= min(rng.choice(REPEATS), MAX_INPUT_BYTES // max(len(chunk), 1))
    return data[:end] + chunk + data[end:]


def _splice(rng, data, seeds):
    """The head of this input joined to the tail of another seed."""
    other = rng.choice(seeds)
    return data[:_pick_position(rng, data)] + other[_pick_position(rng, other):]


def _insert_token(rng, data, seeds):
    """An extreme number or an awkward character inserted, in UTF-8, Latin-1 or UTF-16."""
    token = rng.choice(NUMBER_TOKENS + TEXT_TOKENS)
    encoding = rng.choice(("utf-8", "utf-8", "utf-8", "latin-1", "utf-16"))
    raw = token.encode(encoding, errors="replace")
    i = _pick_position(rng, data)
    return data[:i] + raw + data[i:]


def _replace_number(rng, data, seeds):
    """One number of the text replaced by an extreme (nan, inf, 1e308, -0, 2**64, ...)."""
    match = NUMBER_RE.search(data, _pick_position(rng, data)) or NUMBER_RE.search(data)
    if not match:
        return _insert_token(rng, data, seeds)
    start, end = match.span()
    return data[:start] + rng.choice(NUMBER_TOKENS).encode() + data[end:]


def _nest(rng, data, seeds):
    """Brackets nested deep: past the recursion limit of a recursive-descent parser."""
    opener, closer = rng.choice(((b"[", b"]"), (b"{", b"}"), (b"[{", b"}]"), (b"{a=", b"}"), (b'{"a":', b"}")))
    depth = rng.choice(DEEP)
    i = _pick_position(rng, data)
    return data[:i] + opener * depth + b"1" + closer * depth * rng.choice((1, 1, 0)) + data[i:]


def _random_bytes(rng, data, seeds):
    """Random bytes inserted."""
    i = _pick_position(rng, data)
    return data[:i] + rng.randbytes(rng.choice((1, 4, 16, 256))) + data[i:]


BYTE_OPS = (_flip_bit, _set_byte, _delete, _truncate, _repeat, _splice, _insert_token, _replace_number,
            _nest, _random_bytes)


def mutate_bytes(rng, data: bytes, seeds) -> bytes:
    """``data`` after 1 to 8 random byte-level mutations."""
    for _ in range(rng.choice((1, 1, 1, 2, 2, 3, 4, 8))):
        data = rng.choice(BYTE_OPS)(rng, data, seeds)
        if len(data) > MAX_INPUT_BYTES:
            data = data[:MAX_INPUT_BYTES]
    return data


# ----------------------------------------------------------------------- tree mutations


def _tree_paths(tree, prefix=()):
    """Every (path, value) in a nest of dicts and lists, the root included."""
    out = [(prefix, tree)]
    if isinstance(tree, dict):
        for k, v in tree.items():
            out += _tree_paths(v, prefix + (k,))
    elif isinstance(tree, list):
        for i, v in enumerate(tree):
            out += _tree_paths(v, prefix + (i,))
    return out


def _deep_value(rng):
    """A list or table nested a few hundred levels (serialisers here are recursive too)."""
    value = 1
    for _ in range(rng.choice((20, 100, 200))):
        value = [value] if rng.random() < 0.7 else {"a": value}
    return value


def _new_value(rng, old, depth):
    """A replacement for ``old`` (``depth`` levels down): an extreme, a wrong type, a near
    miss or a deep nest (deeper nesting is the byte mutations' job)."""
    roll = rng.random()
    if roll < 0.05 and depth < 50:
        return _deep_value(rng)
    if roll < 0.2 and isinstance(old, (int, float)) and not isinstance(old, bool):
        return rng.choice((old + 1, old - 1, -old, old * 2**rng.randrange(1, 70), float(old), int(old) if
                           math.isfinite(old) else 0))
    if roll < 0.3 and isinstance(old, list):
        return old + [_tree_value(rng)] if rng.random() < 0.5 else old[: rng.randrange(len(old) + 1)]
    if roll < 0.35 and isinstance(old, str):
        return old + rng.choice(TEXT_TOKENS) if rng.random() < 0.5 else old[: rng.randrange(len(old) + 1)]
    return _tree_value(rng)


def mutate_tree(rng, tree):
    """A deep copy of ``tree`` with 1 to 4 values replaced, keys dropped or added."""
    tree = json.loads(json.dumps(tree))  # a copy (values here are JSON-able)
    for _ in range(rng.choice((1, 1, 2, 4))):
        paths = _tree_paths(tree)
        path, old = rng.choice(paths)
        if not path:
            if isinstance(tree, dict) and rng.random() < 0.5:
                tree[rng.choice(("junk", "job", "render", "", "kind", "meta", "arrays"))] = _tree_value(rng)
            continue
        parent = tree
        for k in path[:-1]:
            parent = parent[k]
        key = path[-1]
        roll = rng.random()
        if roll < 0.12 and isinstance(parent, dict):
            del parent[key]
        elif roll < 0.18 and isinstance(parent, dict):
            parent[key + "_"] = old  # an unknown key beside a known one
        elif roll < 0.22 and isinstance(parent, list):
            parent.insert(key, old)
        else:
            parent[key] = _new_value(rng, old, len(path))
    return tree


def toml_text(tree) -> str:
    """``tree`` as TOML: top-level tables as ``[name]``, lists of tables as ``[[name]]``,
    anything deeper inline; nan and inf written as TOML's literals."""
    lines = []
    scalars = {k: v for k, v in tree.items() if not isinstance(v, dict) and not _table_array(v)}
    lines += [f"{_toml_key(k)} = {_toml_value(v)}" for k, v in scalars.items()]
    for k, v in tree.items():
        if isinstance(v, dict):
            lines.append(f"[{_toml_key(k)}]")
            lines += [f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in v.items()]
        elif _table_array(v) and k not in scalars:
            for item in v:
                lines.append(f"[[{_toml_key(k)}]]")
                lines += [f"{_toml_key(kk)} = {_toml_value(vv)}" for kk, vv in item.items()]
    return "\n".join(lines) + "\n"


def _table_array(value) -> bool:
    return isinstance(value, list) and bool(value) and all(isinstance(x, dict) for x in value)


def _toml_key(key) -> str:
    key = str(key)
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml_value(value) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, int):
        return str(value)
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(k)} = {_toml_value(v)}" for k, v in value.items()) + "}"
    return '""'  # None: TOML has no null


# ----------------------------------------------------------------------- targets


@dataclasses.dataclass
class Target:
    """One parser under fuzz: how to make inputs, call it, and judge what it returned."""

    name: str
    title: str  # for the table, e.g. "OBJ/MTL reader (load_mesh)"
    expected: tuple  # the documented error types
    seeds: list  # valid inputs (bytes)
    call: object  # call(data) -> result; raises
    sane: object  # sane(result) -> None or why it is not
    structured: object = None  # structured(rng) -> bytes: a structure-aware mutation of a seed
    scratch: object = None  # scratch(rng) -> bytes: an input from nothing
    cleanup: object = None

    def make_input(self, rng) -> bytes:
        """One input: a third byte-mutated seeds, a third structure-aware, a third from scratch."""
        roll = rng.random()
        if roll < 0.34 or (roll < 0.67 and self.structured is None):
            return mutate_bytes(rng, rng.choice(self.seeds), self.seeds)
        try:
            if roll < 0.67:
                data = self.structured(rng)
                return mutate_bytes(rng, data, self.seeds) if rng.random() < 0.2 else data
            data = self.scratch(rng) if self.scratch else rng.randbytes(rng.randrange(64))
        except RecursionError:  # a tree too deep for our own (recursive) writers: mutate bytes instead
            return mutate_bytes(rng, rng.choice(self.seeds), self.seeds)
        return mutate_bytes(rng, data, self.seeds) if rng.random() < 0.3 else data


def _scratch_dir() -> pathlib.Path:
    """A fresh folder, on tmpfs when the machine has one (one file write per input)."""
    base = "/dev/shm" if os.path.isdir("/dev/shm") and os.access("/dev/shm", os.W_OK) else None
    return pathlib.Path(tempfile.mkdtemp(prefix="rayfarm-fuzz-", dir=base))


def _write(path: pathlib.Path, data: bytes) -> None:
    with open(path, "wb") as f:
        f.write(data)


# --- OBJ / MTL

MTL_MARK = b"\n#@mtl\n"  # an OBJ input carries its MTL after this line
OBJ_SEEDS = [
    b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n",
    b"mtllib m.mtl\nv\t0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nusemtl red\nf -4 -3 -2 -1\nusemtl blue\nf 1/1/1 2/2/2 3/3/3\n"
    + MTL_MARK + b"newmtl red\nKd 1 0 0\nnewmtl blue\nKd 0 0 1\nmap_Kd -s 1 1 1 tex.png\n",
    b"# cube corner\r\nv 0.5 0.5 0.5 1.0\r\nv -0.5 0.5 0.5\r\nv 0.5 -0.5 0.5\r\nv 0.5 0.5 -0.5\r\nvn 0 0 1\r\n"
    b"vt 0 0\r\no corner\r\ng side\r\ns off\r\nf 1//1 2//1 3//1\r\nf 1 3 4\r\nf 1 4 2\r\n",
    b"mtllib m.mtl\nusemtl grey\nv 1e3 2e-3 -7\nv 1000.5 0 -7\nv 1e3 1 -7.25\nv 999 1 -7\nf 1 2 3 4\nf 4 3 2\n"
    + MTL_MARK + b"# grey\nnewmtl grey\nKa 0 0 0\nKd 0.5\nNs 10\nillum 2\n",
]
OBJ_STATEMENTS = ("v", "v", "v", "f", "f", "f", "usemtl", "mtllib", "vt", "vn", "o", "g", "s", "#", "l", "p", "curv",
                  "bogus", "V", "F", "f")
MTL_STATEMENTS = ("newmtl", "Kd", "Kd", "map_Kd", "Ka", "Ks", "Ns", "d", "illum", "#", "bogus")


def _obj_number(rng) -> str:
    roll = rng.random()
    if roll < 0.15:
        return rng.choice(NUMBER_TOKENS)
    if roll < 0.55:
        return str(rng.randint(-6, 8))
    return repr(rng.uniform(-10, 10))


def _obj_scratch(rng) -> bytes:
    """Random OBJ statements with random arguments (and an MTL half, often)."""
    lines = []
    for _ in range(rng.randrange(1, 24)):
        key = rng.choice(OBJ_STATEMENTS)
        if key == "f":
            corner = rng.choice(("{}", "{}/{}", "{}//{}", "{}/{}/{}"))
            args = [corner.format(*[_obj_number(rng) for _ in range(3)]) for _ in range(rng.randrange(0, 7))]
        elif key in ("usemtl", "mtllib"):
            args = [rng.choice(("m.mtl", "red", "nope.mtl", "", "a b", "\u00e9", "../m.mtl", "m.mtl m.mtl"))]
        else:
            args = [_obj_number(rng) for _ in range(rng.randrange(0, 6))]
        lines.append(" ".join([key] + args))
    mtl = []
    for _ in range(rng.randrange(0, 8)):
        key = rng.choice(MTL_STATEMENTS)
        args = [rng.choice(("red", "grey", "")) if key == "newmtl" else _obj_number(rng)
                for _ in range(rng.randrange(0, 5))]
        mtl.append(" ".join([key] + args))
    text = "\n".join(lines).encode("utf-8", errors="replace")
    return text + (MTL_MARK + "\n".join(mtl).encode() if mtl else b"")


def _obj_structured(rng) -> bytes:
    """A seed with each number replaced, with some probability, by an extreme or a neighbour index."""
    seed = rng.choice(OBJ_SEEDS)
    rate = rng.choice((0.05, 0.2, 0.5))

    def swap(m):
        return rng.choice(NUMBER_TOKENS).encode() if rng.random() < rate else m.group(0)

    return NUMBER_RE.sub(swap, seed)


def _mesh_sane(mesh):
    """None when ``mesh`` is what the renderer may be given, else what is wrong."""
    from rayfarm.scene.materials import Material

    local, index = mesh.local, mesh.material_index
    if not (isinstance(local, np.ndarray) and local.dtype == np.float32 and local.ndim == 3
            and local.shape[1:] == (3, 3) and len(local) >= 1):
        return f"local is {getattr(local, 'dtype', type(local))} {getattr(local, 'shape', '')}"
    if not np.isfinite(local).all():
        return "local holds NaN or Inf"
    if not (isinstance(index, np.ndarray) and index.dtype == np.int32 and index.shape == (len(local),)):
        return f"material_index is {getattr(index, 'dtype', type(index))} {getattr(index, 'shape', '')}"
    if len(index) and (index.min() < 0 or index.max() >= len(mesh.materials)):
        return f"material_index outside 0..{len(mesh.materials) - 1}"
    if not all(isinstance(m, Material) and len(m.kd) == 3 and all(map(math.isfinite, m.kd)) for m in mesh.materials):
        return "a material's kd is not 3 finite numbers"
    if len(mesh.centre) != 3 or not all(map(math.isfinite, mesh.centre)):
        return f"centre {mesh.centre!r} is not 3 finite numbers"
    return None


def obj_target() -> Target:
    """load_mesh on f.obj (and the m.mtl after MTL_MARK), rewritten per input."""
    from rayfarm.errors import SceneError
    from rayfarm.scene.mesh import load_mesh

    folder = _scratch_dir()
    obj, mtl = folder / "f.obj", folder / "m.mtl"

    def call(data):
        geometry, _, material = data.partition(MTL_MARK)
        _write(obj, geometry)
        _write(mtl, material)
        return load_mesh(obj)

    return Target("obj", "OBJ/MTL reader (load_mesh)", (SceneError,), list(OBJ_SEEDS), call, _mesh_sane,
                  _obj_structured, _obj_scratch, lambda: shutil.rmtree(folder, ignore_errors=True))


# --- job spec

JOB_SEED_TREES = [
    {"job": {"name": "tiny", "frames": "1"}, "scene": {"mesh": "m.obj"},
     "camera": {"keys": [{"frame": 1, "position": [0.0, 0.0, 5.0], "look_at": [0.0, 0.0, 0.0]}]}},
    {"job": {"name": "anim", "frames": "1-4x1", "output": "out/{name}/f_{frame:04d}", "priority": 60},
     "scene": {"mesh": ["m.obj", "m.obj"], "transform": {"translate": [1.0, 0.0, 0.0], "rotate": [0.0, 90.0, 0.0],
                                                         "scale": 2.0}},
     "render": {"width": 64, "height": 32, "supersampling": 2, "tile": 16, "samples": 4, "sampler": "fibonacci",
                "ao_radius": 3.0, "albedo": 0.5, "background": [0.1, 0.2, 0.3], "seed": 7, "traversal": "skip",
                "pixel_jitter": False},
     "bvh": {"builder": "binned", "bins": 16},
     "camera": {"fov": 40.0, "up": [0.0, 1.0, 0.0], "interpolation": "catmull-rom",
                "keys": [{"frame": 0, "position": [5.0, 1.0, 5.0], "look_at": [0.0, 0.0, 0.0]},
                         {"frame": 5, "position": [-5.0, 1.0, 5.0], "look_at": [0.0, 0.0, 0.0]}]}},
    {"job": {"name": "objects", "frames": [1, 2, 3]},
     "render": {"quality": "draft", "ao_radius": "inf", "width": 32, "height": 32},
     "camera": {"keys": [{"frame": 1, "position": [0.0, 2.0, 9.0], "look_at": [0.0, 0.0, 0.0]},
                         {"frame": 3, "position": [1.0, 2.0, 9.0], "look_at": [0.0, 0.0, 0.0]}]},
     "object": [{"name": "ball", "mesh": "seq_{frame:04d}.obj", "interpolation": "linear",
                 "keys": [{"frame": 1, "translate": [0.0, 1.0, 0.0], "rotate": [0.0, 0.0, 0.0], "scale": 1.0},
                          {"frame": 3, "translate": [0.0, 2.0, 0.0], "rotate": [0.0, 45.0, 0.0],
                           "scale": [1.0, 2.0, 1.0]}]},
                {"name": "box", "mesh": "m.obj", "interpolation": "step"}]},
    {"job": {"name": "target", "frames": "2"}, "scene": {"mesh": "m.obj"},
     "render": {"target_error": 0.02, "max_samples": 256, "sampler": "sobol", "pixel_jitter": True},
     "camera": {"keys": [{"frame": 2, "position": [0.0, 0.0, -3.0], "look_at": [0.0, 0.5, 0.0]}]}},
]
JOB_KEYS = ("name", "frames", "output", "priority", "mesh", "transform", "width", "height", "supersampling", "tile",
            "samples", "sampler", "ao_radius", "albedo", "background", "seed", "traversal", "pixel_jitter",
            "target_error", "max_samples", "quality", "builder", "bins", "fov", "up", "interpolation", "keys",
            "frame", "position", "look_at", "translate", "rotate", "scale")


def _job_scratch(rng) -> bytes:
    """Random tables of the spec's own keys and random values."""
    tree = {}
    for _ in range(rng.randrange(1, 7)):
        section = rng.choice(("job", "scene", "render", "bvh", "camera", "object", "junk"))
        table = {rng.choice(JOB_KEYS): _tree_value(rng) for _ in range(rng.randrange(0, 6))}
        tree[section] = [table] if section == "object" else table
    return toml_text(tree).encode("utf-8", errors="surrogatepass")


def _tree_structured(trees):
    def structured(rng) -> bytes:
        return toml_text(mutate_tree(rng, rng.choice(trees))).encode("utf-8", errors="surrogatepass")
    return structured


def jobspec_target() -> Target:
    """load_job on job.toml beside m.obj and seq_0001..3.obj, rewritten per input."""
    from rayfarm.errors import JobSpecError
    from rayfarm.scene.jobspec import Job, load_job

    folder = _scratch_dir()
    for name in ("m.obj", "seq_0001.obj", "seq_0002.obj", "seq_0003.obj"):
        _write(folder / name, OBJ_SEEDS[0])
    spec, out = folder / "job.toml", folder / "out"

    def call(data):
        _write(spec, data)
        return load_job(spec, out_root=out)

    seeds = [toml_text(t).encode() for t in JOB_SEED_TREES]
    return Target("jobspec", "job spec (load_job)", (JobSpecError,), seeds, call,
                  lambda job: None if isinstance(job, Job) else f"returned {type(job).__name__}",
                  _tree_structured(JOB_SEED_TREES), _job_scratch, lambda: shutil.rmtree(folder, ignore_errors=True))


# --- cameras TOML

CAMERA_SEED_TREES = [
    {"box": {"mesh": "scenes/box/box.obj", "position": [0.0, 1.0, 3.4], "look_at": [0.0, 1.0, 0.0],
             "up": [0.0, 1.0, 0.0], "fov": 45.0, "ao_radius": 0.5}},
    {"box": {"position": [1, 2, 3], "look_at": [0, 0, 0]}, "other": {"position": [0, 0, 1], "look_at": [0, 0, 0]}},
    {"box": {"position": [0.0, 0.0, 1.0], "look_at": [0.0, 0.0, 0.0], "ao_radius": "inf", "fov": 90}},
]
CAMERA_KEYS = ("mesh", "position", "look_at", "up", "fov", "ao_radius", "box")


def _camera_scratch(rng) -> bytes:
    tree = {rng.choice(("box", "x")): {rng.choice(CAMERA_KEYS): _tree_value(rng) for _ in range(4)}}
    return toml_text(tree).encode("utf-8", errors="surrogatepass")


def _camera_entry_sane(entry):
    for key in ("position", "look_at", "up"):
        value = entry.get(key, [0.0, 1.0, 0.0])
        if len(value) != 3 or not all(isinstance(x, (int, float)) and _finite(x) for x in value):
            return f"accepted {key} = {value!r}"
    fov = entry.get("fov", 50.0)
    if not (isinstance(fov, (int, float)) and _finite(fov)):
        return f"accepted fov = {fov!r}"
    radius = entry.get("ao_radius", 1.0)
    if not (isinstance(radius, (int, float)) and radius > 0) and radius != "inf":  # NaN > 0 is false
        return f"accepted ao_radius = {radius!r}"
    if "mesh" in entry and not isinstance(entry["mesh"], str):
        return f"accepted mesh = {entry['mesh']!r}"
    return None


def _finite(x) -> bool:
    """A finite float (a TOML integer too large for a float is not)."""
    try:
        return math.isfinite(x)
    except OverflowError:
        return False


def cameras_target() -> Target:
    """load_camera_entry(scenes/cameras.toml, "box"), the file rewritten per input."""
    from rayfarm.errors import JobSpecError
    from rayfarm.kernels.commands import load_camera_entry

    folder = _scratch_dir()
    (folder / "scenes").mkdir()
    path = folder / "scenes" / "cameras.toml"

    def call(data):
        _write(path, data)
        return load_camera_entry(path, "box")

    seeds = [toml_text(t).encode() for t in CAMERA_SEED_TREES]
    return Target("cameras", "cameras TOML (load_camera_entry)", (JobSpecError,), seeds, call, _camera_entry_sane,
                  _tree_structured(CAMERA_SEED_TREES), _camera_scratch,
                  lambda: shutil.rmtree(folder, ignore_errors=True))


# --- tile results


def _tile_pixels(rng, channels=None):
    h, w = rng.randrange(1, 9), rng.randrange(1, 9)
    c = channels or rng.choice((4, 5))
    return np.random.default_rng(rng.randrange(2**32)).random((h, w, c), dtype=np.float32)


def _tile_seeds():
    from rayfarm.tileformat import encode_tile

    rng = random.Random(1)
    stats = [{}, {"rays": 123, "seconds": 0.5}, {"samples": [1, 2], "note": "x"}]
    seeds = [encode_tile(_tile_pixels(rng, c), s) for c, s in ((4, stats[0]), (5, stats[1]), (4, stats[2]), (5, {}))]
    names = ("R", "G", "B", "A", "Z", "N.X", "N.Y", "N.Z", "instance")  # AOV channels, +inf depth in one pixel
    pixels = _tile_pixels(rng, len(names))
    pixels[0, 0, 4] = np.inf
    return seeds + [encode_tile(pixels, {}, names)]


def _tile_parts(data: bytes):
    """(header dict, payload) of a well-formed tile blob."""
    (n,) = struct.unpack_from("<I", data, 4)
    return json.loads(data[8:8 + n]), data[8 + n:]


def _tile_blob(header_text: bytes, payload: bytes, length=None) -> bytes:
    return b"RFT1" + struct.pack("<I", len(header_text) if length is None else length) + header_text + payload


def _tile_structured(seeds):
    """A tile whose header or pixels were changed with the header's sha256 kept honest, so
    the decoder's later checks (sizes, channels, finiteness) are what meet it."""
    import hashlib

    def structured(rng) -> bytes:
        header, payload = _tile_parts(rng.choice(seeds))
        raw = zlib.decompress(payload)
        roll = rng.random()
        if roll < 0.3:  # non-finite or extreme pixels, honestly hashed
            pixels = np.frombuffer(raw, "<f4").copy()
            pixels[rng.randrange(len(pixels))] = rng.choice((np.nan, np.inf, -np.inf, 3e38, -0.0))
            raw = pixels.tobytes()
        elif roll < 0.45:  # fewer or more bytes than the header says
            raw = raw[: rng.randrange(len(raw) + 1)] if rng.random() < 0.5 else raw + raw[: rng.randrange(1, 64)]
        if 0.45 <= roll < 0.5:  # a zlib bomb: far more than any tile inflates to
            header["sha256"], payload = rng.choice(_zlib_bombs())
        else:
            header["sha256"], payload = hashlib.sha256(raw).hexdigest(), zlib.compress(raw, 1)
        if roll >= 0.3:
            header = mutate_tree(rng, header)
        text = json.dumps(header, allow_nan=True).encode()
        if rng.random() < 0.1:
            text = _nest(rng, text, [text])
        length = None if rng.random() < 0.9 else rng.choice((0, 1, len(text) - 1, len(text) + 1, 2**32 - 1))
        return _tile_blob(text, payload if rng.random() < 0.9 else payload[: rng.randrange(len(payload))], length)

    return structured


_BOMBS = []


def _zlib_bombs():
    """(sha256, zlib payload) of 1 MiB and 90 MiB of zeros (made once: 90 KiB compressed)."""
    import hashlib

    if not _BOMBS:
        for size in (1 << 20, 90 << 20):
            raw = bytes(size)
            _BOMBS.append((hashlib.sha256(raw).hexdigest(), zlib.compress(raw, 9)))
    return _BOMBS


def _tile_scratch(rng) -> bytes:
    text = json.dumps({k: _tree_value(rng) for k in ("v", "h", "w", "channels", "dtype", "sha256", "stats")
                       if rng.random() < 0.8}, allow_nan=True).encode()
    return _tile_blob(text, rng.randbytes(rng.randrange(32)) if rng.random() < 0.5 else zlib.compress(b"\0" * 64))


def _tile_sane(result):
    from rayfarm.passes import MAX_CHANNELS, bad_values

    pixels, header = result
    if not (pixels.dtype == np.float32 and pixels.ndim == 3 and 4 <= pixels.shape[2] <= MAX_CHANNELS):
        return f"pixels are {pixels.dtype} {pixels.shape}"
    if not isinstance(header, dict):
        return f"header is {type(header).__name__}"
    names = header.get("names")
    if not (isinstance(names, list) and len(names) == pixels.shape[2]):
        return f"channel names {str(names)[:60]} do not match {pixels.shape[2]} channels"
    if bad_values(pixels, names).any():
        return "pixels hold NaN or Inf (other than +inf depth)"
    return None


def tile_target() -> Target:
    """decode_tile on the bytes."""
    from rayfarm.errors import CacheIntegrityError
    from rayfarm.tileformat import decode_tile

    seeds = _tile_seeds()
    return Target("tile", "tile result decoder (decode_tile)", (CacheIntegrityError,), seeds, decode_tile, _tile_sane,
                  _tile_structured(seeds), _tile_scratch)


# --- blobs (meshes and BVH entries)


def reforge(data: bytes) -> bytes:
    """``data`` with its blob digest recomputed: a forged blob, for checks past the hash."""
    from rayfarm import blob

    magic = len(blob.MAGIC)
    if len(data) < blob.PREFIX_BYTES:
        return data
    body = data[magic + blob.DIGEST_BYTES:]
    return data[:magic] + blob.digest(body) + body


def _blob_parts(data: bytes):
    """(header dict, array bytes) of a well-formed blob."""
    from rayfarm import blob

    start = blob.PREFIX_BYTES
    (n,) = struct.unpack_from("<Q", data, start - 8)
    return json.loads(data[start:start + n]), data[start + n:]


def _blob_from(header_text: bytes, arrays: bytes, length=None) -> bytes:
    from rayfarm import blob

    body = struct.pack("<Q", len(header_text) if length is None else length) + header_text + arrays
    return blob.MAGIC + blob.digest(body) + body


def _forged_header(rng, data: bytes) -> bytes:
    """A seed blob with its JSON header mutated (or nested deep), re-hashed."""
    header, arrays = _blob_parts(data)
    text = json.dumps(mutate_tree(rng, header), allow_nan=True).encode()
    if rng.random() < 0.1:
        text = _nest(rng, text, [text])
    length = None if rng.random() < 0.9 else rng.choice((0, 1, len(text) - 1, len(text) + 7, 2**63, 2**64 - 1))
    return _blob_from(text, arrays, length)


def _blob_structured(seeds, rewrite_arrays):
    """Forged blobs: the header mutated, the arrays rewritten, or any bytes flipped, then re-hashed."""
    def structured(rng) -> bytes:
        data = rng.choice(seeds)
        roll = rng.random()
        if roll < 0.4:
            return _forged_header(rng, data)
        if roll < 0.8:
            return rewrite_arrays(rng, data)
        return reforge(mutate_bytes(rng, data, seeds))
    return structured


def _blob_scratch(rng) -> bytes:
    from rayfarm import blob

    header = {"kind": rng.choice(("rayfarm-mesh", "rayfarm-bvh", "x")), "meta": _tree_value(rng),
              "arrays": [{k: _tree_value(rng) for k in ("name", "dtype", "shape", "offset", "nbytes")}
                         for _ in range(rng.randrange(3))]}
    text = json.dumps(header, allow_nan=True).encode()
    return _blob_from(text, rng.randbytes(rng.randrange(64))) if rng.random() < 0.7 else blob.MAGIC + rng.randbytes(60)


def _mesh_seeds():
    from rayfarm.scene.materials import Material
    from rayfarm.scene.mesh import Mesh

    rng = np.random.default_rng(3)
    meshes = [
        Mesh.from_world(rng.random((1, 3, 3))),
        Mesh.from_world(rng.random((5, 3, 3)) * 100 + 1e4, np.array([0, 1, 1, 0, 1]),
                        [Material("a", (1.0, 0.0, 0.0)), Material("b", (0.2, 0.3, 0.4), "tex.png")],
                        sources=("x.obj",)),
        Mesh.from_world(rng.random((3, 3, 3)), centre=(0.0, 0.0, 0.0)),
    ]
    return [m.to_blob() for m in meshes]


def _mesh_arrays(rng, data: bytes) -> bytes:
    """A mesh blob with its arrays rewritten: NaN corners, wrong shapes or dtypes, bad indices."""
    from rayfarm import blob
    from rayfarm.scene.mesh import BLOB_KIND

    meta, arrays = blob.unpack(data, BLOB_KIND)
    local, index = arrays["local"].copy(), arrays["material_index"].copy()
    roll = rng.random()
    if roll < 0.3:
        local.reshape(-1)[rng.randrange(local.size)] = rng.choice((np.nan, np.inf, -np.inf, 3.4e38, -0.0))
    elif roll < 0.5:
        index[rng.randrange(len(index))] = rng.choice((-1, len(meta["materials"]), 2**31 - 1, -2**31))
    elif roll < 0.65:
        local = local.reshape(rng.choice(((-1,), (-1, 9), (-1, 3), (1, -1, 3, 3))))
    elif roll < 0.8:
        local = local.astype(rng.choice((np.float64, np.float16, np.int32, ">f4")))
    elif roll < 0.9:
        index = index[: rng.randrange(len(index) + 1)] if rng.random() < 0.5 else index.astype(np.int64)
    else:
        local, index = local[:0], index[:0]
    named = {"local": local, "material_index": index}
    if rng.random() < 0.1:
        named.pop(rng.choice(list(named)))
    return blob.pack(BLOB_KIND, meta, named)


def mesh_blob_target() -> Target:
    """Mesh.from_blob on the bytes."""
    from rayfarm.errors import CacheIntegrityError
    from rayfarm.scene.mesh import Mesh

    seeds = _mesh_seeds()
    return Target("mesh_blob", "scene blob (Mesh.from_blob)", (CacheIntegrityError,), seeds, Mesh.from_blob,
                  _mesh_sane, _blob_structured(seeds, _mesh_arrays), _blob_scratch)


def _bvh_seeds():
    """(entry, key, triangles) for a few small trees of the reference builder (no OpenCL)."""
    from rayfarm.bvh_cache.builders import FlatBVH
    from rayfarm.bvh_cache.entry import encode_entry
    from rayfarm.bvh_cache.reference import reference_build

    rng = np.random.default_rng(5)
    out = []
    for n, builder in ((1, "sweep"), (2, "median"), (7, "sweep"), (33, "binned")):
        tris = rng.random((n, 3, 3)).astype(np.float32)
        nodes, order = reference_build(tris, builder)
        bvh = FlatBVH(nodes, order, builder, {"bins": 32}, 0.001)
        key = f"{n:02d}" + "ab" * 31
        out.append((encode_entry(key, bvh, n), key, tris))
    return out


NODE_WORDS = {"bmin": (0, 1, 2), "node_count": (3,), "bmax": (4, 5, 6), "extra": (7,)}


def _bvh_arrays(rng, data: bytes) -> bytes:
    """An entry whose tree was rewritten: node words, leaf order, array sizes or dtypes."""
    from rayfarm import blob
    from rayfarm.bvh_cache.entry import BLOB_KIND

    meta, arrays = blob.unpack(data, BLOB_KIND)
    nodes, order = arrays["nodes"].copy(), arrays["tri_order"].copy()
    words = nodes.view(np.uint32).reshape(-1, 8)
    for _ in range(rng.choice((1, 1, 2, 3))):
        roll, i = rng.random(), rng.randrange(len(nodes))
        if roll < 0.3:
            words[i, 3] = rng.choice((0, 1, 2, 3, len(nodes), len(nodes) + 2, 2**31 + 1, 2**32 - 1, rng.randrange(99)))
        elif roll < 0.45:
            words[i, 7] = rng.choice((0, 1, 2, 3, len(order), 2**32 - 1, rng.randrange(40)))
        elif roll < 0.65:
            words.view(np.float32)[i, rng.choice((0, 1, 2, 4, 5, 6))] = rng.choice(
                (np.nan, np.inf, -np.inf, 3.4e38, -3.4e38, -0.0, 0.5))
        elif roll < 0.75:
            j = rng.randrange(len(nodes))
            words[[i, j]] = words[[j, i]]
        elif roll < 0.9 and len(order):
            value = rng.choice((-1, 0, len(order), 2**31 - 1, rng.randrange(len(order))))
            order[rng.randrange(len(order))] = np.array(value).astype(order.dtype)  # wraps in a narrow dtype
        else:
            order = rng.choice((order[:-1], np.concatenate([order, order[:1]]), order.astype(np.int64),
                                order.astype(np.uint8), order.astype(np.float32)))
    named = {"nodes": nodes, "tri_order": order}
    if rng.random() < 0.05:
        named["nodes"] = nodes[: rng.randrange(len(nodes) + 1)]
    return blob.pack(BLOB_KIND, meta, named)


def bvh_entry_target() -> Target:
    """decode_entry on the bytes, for the mesh whose key they name; the tree re-checked if accepted."""
    from rayfarm.bvh_cache.builders import FlatBVH
    from rayfarm.bvh_cache.entry import decode_entry
    from rayfarm.bvh_cache.validate import check_bvh_reference
    from rayfarm.errors import CacheIntegrityError

    seeds = _bvh_seeds()
    by_bytes = [s[0] for s in seeds]

    def call(data):
        # Decoded for the mesh whose key it names (mostly the seed it came from), now and
        # then for another mesh; with the triangles (the leaf check) 7 times in 10. The
        # choice is a function of the bytes, so an input always decodes the same way.
        roll = zlib.crc32(data)
        _, key, tris = seeds[roll % len(seeds)] if roll % 10 == 9 and data not in by_bytes else _seed_of(data, seeds)
        given = tris if roll % 10 < 7 else None
        return key, len(tris), given, decode_entry(data, key, len(tris), FlatBVH, triangles=given)

    def sane(result):
        _, n, given, bvh = result
        try:
            check_bvh_reference(bvh.nodes, bvh.tri_order, n, given)
        except CacheIntegrityError as exc:
            return f"accepted an unsound tree: {exc}"
        return None

    return Target("bvh_entry", "BVH cache entry (decode_entry + check_bvh)", (CacheIntegrityError,), by_bytes, call,
                  sane, _blob_structured(by_bytes, _bvh_arrays), _blob_scratch)


def _seed_of(data: bytes, seeds):
    """The seed whose key ``data`` names (the first seed if none)."""
    for seed in seeds:
        if seed[1].encode() in data[:4096]:
            return seed
    return seeds[0]


TARGETS = (obj_target, jobspec_target, cameras_target, tile_target, mesh_blob_target, bvh_entry_target)


# ----------------------------------------------------------------------- the driver


class Hang(BaseException):
    """Raised by the watchdog in a parser still running after WATCHDOG_S (not an Exception,
    so no ``except Exception`` in a parser swallows it)."""


@dataclasses.dataclass
class Outcome:
    """What one input did: ``kind`` is accepted, rejected, unexpected or hang."""

    kind: str
    seconds: float
    detail: str = ""  # the exception (or the failed sanity check) for unexpected ones


def _on_alarm(signum, frame):
    raise Hang(f"still running after {WATCHDOG_S:g} s")


def run_one(target: Target, data: bytes) -> Outcome:
    """Feed ``data`` to ``target`` once, under the watchdog where signals work (main thread)."""
    watch = threading.current_thread() is threading.main_thread()
    if watch:
        previous = signal.signal(signal.SIGALRM, _on_alarm)
        signal.setitimer(signal.ITIMER_REAL, WATCHDOG_S)
    t0 = time.perf_counter()
    try:
        result = target.call(data)
        problem = target.sane(result)
        kind, detail = ("unexpected", f"accepted but not sane: {problem}") if problem else ("accepted", "")
    except target.expected:
        kind, detail = "rejected", ""
    except Hang as exc:
        kind, detail = "hang", str(exc)
    except (KeyboardInterrupt, SystemExit):
        raise
    except BaseException as exc:  # a finding: any other error type, RecursionError and MemoryError included
        kind, detail = "unexpected", f"{type(exc).__name__}: {str(exc)[:300]}"
    finally:
        seconds = time.perf_counter() - t0
        if watch:
            signal.setitimer(signal.ITIMER_REAL, 0)
            signal.signal(signal.SIGALRM, previous)
    if kind != "hang" and seconds > HANG_S:
        kind, detail = "hang", f"took {seconds:.2f} s"
    return Outcome(kind, seconds, detail)


@dataclasses.dataclass
class Figure:
    """One parser's totals."""

    name: str
    title: str
    inputs: int = 0
    accepted: int = 0
    rejected: int = 0
    unexpected: int = 0
    hangs: int = 0
    slowest_s: float = 0.0
    first_unexpected: str = ""
    first_unexpected_input: bytes = b""
    first_hang_input: bytes = b""
    slowest_input: bytes = b""
    seconds: float = 0.0

    def add(self, outcome: Outcome, data: bytes) -> None:
        """Count one input."""
        self.inputs += 1
        counter = "hangs" if outcome.kind == "hang" else outcome.kind
        setattr(self, counter, getattr(self, counter) + 1)
        if outcome.seconds > self.slowest_s:
            self.slowest_s, self.slowest_input = outcome.seconds, data
        if outcome.kind == "unexpected" and not self.first_unexpected:
            self.first_unexpected, self.first_unexpected_input = outcome.detail, data
        if outcome.kind == "hang" and not self.first_hang_input:
            self.first_hang_input = data

    def text(self) -> str:
        """The table's figure."""
        return (f"{self.inputs:,} inputs, {self.unexpected} unexpected exceptions, {self.hangs} hangs, "
                f"slowest {self.slowest_s * 1e3:.1f} ms")


def fuzz(target: Target, n: int, seed: int = SEED) -> Figure:
    """``n`` inputs into ``target`` (its seeds first, unmutated), with a seeded random source."""
    rng = random.Random(f"{seed}:{target.name}")
    figure = Figure(target.name, target.title)
    with quiet_logs():
        for data in target.seeds:  # warm-up: imports and first-call caches, out of the timings
            run_one(target, data)
        t0 = time.perf_counter()
        for i in range(n):
            data = target.seeds[i] if i < len(target.seeds) else target.make_input(rng)
            figure.add(run_one(target, data), data)
        figure.seconds = time.perf_counter() - t0
    return figure


@contextlib.contextmanager
def quiet_logs():
    """rayfarm's log warnings (an undefined usemtl, ...) and numpy's overflow warnings (camera
    keys at 1e308, then refused) off while fuzzing: 10^5 of them say nothing."""
    logger = logging.getLogger("rayfarm")
    level = logger.level
    logger.setLevel(logging.ERROR)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            yield
    finally:
        logger.setLevel(level)


# ----------------------------------------------------------------------- NaN / inf families


@dataclasses.dataclass
class FamilyResult:
    """One family of non-finite inputs: how many were refused as they should be."""

    title: str
    how: str = ""  # the path the values went through, for the notes
    checked: int = 0
    refused: int = 0  # refused with exit code 2 / JobSpecError, one clear message, no traceback
    allowed_ok: int = 0  # the allowed infinities (ao_radius, --radius) accepted
    allowed: int = 0
    failures: list = dataclasses.field(default_factory=list)


def _cli(argv):
    """(exit code, stderr) of ``rayfarm argv`` in process; a traceback is exit 'traceback'."""
    import io

    from rayfarm import cli

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = cli.main(argv)
    except SystemExit as exc:
        code = exc.code
    except BaseException as exc:  # noqa: BLE001 - a traceback is the finding
        return "traceback", f"{type(exc).__name__}: {exc}"
    return code, err.getvalue()


def _clear_refusal(code, stderr: str, needles) -> bool:
    """Exit 2 with a ``rayfarm: error:`` message naming the value (or argparse's usage
    error, for ``-inf`` among a 3-value option's values), no traceback."""
    ours = stderr.startswith("rayfarm: error:")
    argparse_usage = stderr.startswith("usage:") and "error: argument" in stderr
    return (code == 2 and (ours or argparse_usage) and "Traceback" not in stderr
            and any(n in stderr for n in needles))


NON_FINITE = ("nan", "inf", "-inf")


def _job_tree_cases():
    """(label, spec tree) with one value non-finite, for every numeric key of the job spec."""
    base = JOB_SEED_TREES[1]
    objects = JOB_SEED_TREES[2]
    cases = []

    def at(tree, path, value):
        tree = json.loads(json.dumps(tree))
        node = tree
        for k in path[:-1]:
            node = node[k]
        node[path[-1]] = value
        return tree

    for v in (math.nan, math.inf, -math.inf):
        for path in (("camera", "keys", 0, "position", 0), ("camera", "keys", 1, "look_at", 2), ("camera", "up", 1),
                     ("camera", "fov")):
            cases.append(("camera", ".".join(map(str, path)), at(base, path, v)))
        for path in (("scene", "transform", "translate", 0), ("scene", "transform", "rotate", 1),
                     ("scene", "transform", "scale"), ("object", 0, "keys", 0, "translate", 2),
                     ("object", 0, "keys", 1, "rotate", 0), ("object", 0, "keys", 1, "scale", 1),
                     ("object", 0, "keys", 0, "scale")):
            cases.append(("transform", ".".join(map(str, path)), at(objects if path[0] == "object" else base, path, v)))
        for path in (("render", "background", 0), ("render", "albedo"), ("render", "target_error")):
            cases.append(("render", ".".join(map(str, path)), at(base, path, v)))
        if not (isinstance(v, float) and v == math.inf):
            cases.append(("render", "render.ao_radius", at(base, ("render", "ao_radius"), v)))
    return cases


def _job_families(folder: pathlib.Path) -> list:
    """Job spec families through ``rayfarm render JOB.toml`` (refused before anything runs)."""
    from rayfarm.scene.jobspec import load_job

    for name in ("m.obj", "seq_0001.obj", "seq_0002.obj", "seq_0003.obj"):
        _write(folder / name, OBJ_SEEDS[0])
    titles = {"camera": "NaN/inf: [camera] keys position/look_at, up, fov (job spec)",
              "transform": "NaN/inf: [scene].transform and [[object]] keys translate/rotate/scale",
              "render": "NaN/inf: [render] background, albedo, target_error, ao_radius = nan/-inf"}
    how = "nan, inf, -inf written as TOML literals, each through `rayfarm render JOB.toml`"
    results = {k: FamilyResult(t, how) for k, t in titles.items()}
    spec = folder / "job.toml"
    for family, label, tree in _job_tree_cases():
        _write(spec, toml_text(tree).encode())
        # --redis to a closed port: a value that got through would fail there (exit 6), never render
        code, err = _cli(["render", str(spec), "--out-root", str(folder / "out"), "--redis", "redis://127.0.0.1:9"])
        r = results[family]
        r.checked += 1
        if _clear_refusal(code, err, ("finite", "nan", "inf")):
            r.refused += 1
        else:
            r.failures.append(f"{label}: exit {code}: {err.strip()[:160]}")
    # the legitimate infinity: ao_radius = inf (float literal or "inf") is sky light
    for value in (math.inf, "inf"):
        tree = json.loads(json.dumps(JOB_SEED_TREES[1]))
        tree["render"]["ao_radius"] = value
        _write(spec, toml_text(tree).encode())
        r = results["render"]
        r.allowed += 1
        try:
            ok = load_job(spec, out_root=folder / "out").render.ao_radius == math.inf
        except Exception as exc:  # noqa: BLE001
            ok, exc_text = False, str(exc)
        else:
            exc_text = ""
        r.allowed_ok += ok
        if not ok:
            r.failures.append(f"ao_radius = {value!r} refused: {exc_text[:160]}")
    return list(results.values())


def _cameras_family(folder: pathlib.Path) -> FamilyResult:
    """The cameras TOML through ``render-still --camera``: refused before any mesh is read."""
    r = FamilyResult("NaN/inf: cameras TOML position/look_at/up/fov/ao_radius (render-still --camera)",
                     "each through `rayfarm render-still --camera box --cameras FILE`; the message names the file")
    (folder / "scenes").mkdir(exist_ok=True)
    path = folder / "scenes" / "cameras.toml"
    base = CAMERA_SEED_TREES[0]
    for key, index in (("position", 0), ("look_at", 1), ("up", 2), ("fov", None), ("ao_radius", None)):
        for v in (math.nan, math.inf, -math.inf):
            if key == "ao_radius" and v == math.inf:
                continue
            tree = json.loads(json.dumps(base))
            if index is None:
                tree["box"][key] = v
            else:
                tree["box"][key][index] = v
            _write(path, toml_text(tree).encode())
            code, err = _cli(["render-still", "--camera", "box", "--cameras", str(path), "-o", str(folder / "o.png")])
            r.checked += 1
            if _clear_refusal(code, err, ("finite", "nan", "inf")) and str(path) in err:
                r.refused += 1
            else:
                r.failures.append(f"{key} = {v}: exit {code}: {err.strip()[:160]}")
    return r


RENDER_STILL_FLAGS = (("--position", 3, 0), ("--look-at", 3, 2), ("--up", 3, 1), ("--fov", 1, 0), ("--radius", 1, 0),
                      ("--target-error", 1, 0), ("--background", 3, 1), ("--albedo", 1, 0),
                      ("--background-alpha", 1, 0))


def _render_still_family(folder: pathlib.Path) -> FamilyResult:
    """render-still's number options, each nan / inf / -inf (``--flag=-inf``: argparse
    reads a bare ``-inf`` as an option)."""
    r = FamilyResult("NaN/inf: render-still --position --look-at --up --fov --radius --target-error --background "
                     "--albedo --background-alpha",
                     "each value nan, inf, -inf (argparse float() takes them); --radius inf is sky light")
    for flag, arity, index in RENDER_STILL_FLAGS:
        for v in NON_FINITE:
            if flag == "--radius" and v == "inf":
                continue
            values = {"--position": ["0", "0", "5"], "--look-at": ["0", "0", "0"], "--up": ["0", "1", "0"]}.get(
                flag, ["0.5"] * arity)
            values[index] = v
            code, err = _cli(_still_argv(folder, {flag: values}))
            r.checked += 1
            if _clear_refusal(code, err, (flag, "finite")):
                r.refused += 1
            else:
                r.failures.append(f"{flag} {' '.join(values)}: exit {code}: {err.strip()[:160]}")
    from rayfarm.kernels.commands import _settings

    r.allowed += 1
    args = _parser().parse_args(_still_argv(folder, {"--radius": ["inf"]}))
    try:
        r.allowed_ok += _settings(args, {}).ao_radius == math.inf
    except Exception as exc:  # noqa: BLE001
        r.failures.append(f"--radius inf refused: {exc}")
    return r


def _still_argv(folder: pathlib.Path, options: dict) -> list:
    """``render-still`` on ``m.obj`` with a camera and ``options`` (one value as ``--flag=v``,
    so ``-inf`` is not read as an option)."""
    options = {"--position": ["0", "0", "5"], "--look-at": ["0", "0", "0"], **options}
    argv = ["render-still", str(folder / "m.obj"), "-o", str(folder / "o.png")]
    for flag, values in options.items():
        argv += [f"{flag}={values[0]}"] if len(values) == 1 else [flag, *values]
    return argv


def _parser():
    from rayfarm import cli

    return cli.build_parser()


FARM_FLAGS = (("worker", "--lease"), ("scheduler", "--lease"), ("render", "--lease"), ("gc", "--older-than-days"))


def _farm_family(folder: pathlib.Path) -> FamilyResult:
    """The farm commands' number options (refused before any Redis connection)."""
    r = FamilyResult("NaN/inf: --lease (worker, scheduler, render), gc --older-than-days",
                     "refused before any Redis connection (JobSpecError)")
    spec = folder / "ok.toml"
    _write(spec, toml_text(JOB_SEED_TREES[0]).encode())
    for command, flag in FARM_FLAGS:
        for v in NON_FINITE:
            argv = [command] + ([str(spec), "--out-root", str(folder / "out")] if command == "render" else []) \
                + [f"{flag}={v}", "--redis", "redis://127.0.0.1:9"]
            code, err = _cli(argv)
            r.checked += 1
            if _clear_refusal(code, err, (flag,)):
                r.refused += 1
            else:
                r.failures.append(f"{command} {flag}={v}: exit {code}: {err.strip()[:160]}")
    return r


def _mesh_family(folder: pathlib.Path) -> FamilyResult:
    """OBJ vertices and MTL Kd values: a SceneError (exit 3) naming the line."""
    r = FamilyResult("NaN/inf: OBJ vertex coordinates and MTL Kd (SceneError, exit 3)",
                     "nan, inf, -inf, 1e309, -1e309 through `rayfarm render-still MESH.obj`")
    for v in NON_FINITE + ("1e309", "-1e309"):
        for text in (f"v 0 0 0\nv 1 0 0\nv 0 {v} 0\nf 1 2 3\n", f"mtllib k.mtl\nv 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n"):
            _write(folder / "k.obj", text.encode())
            _write(folder / "k.mtl", f"newmtl a\nKd 0.5 {v} 0.5\n".encode())
            code, err = _cli(["render-still", str(folder / "k.obj"), "--position", "0", "0", "5", "--look-at", "0",
                              "0", "0", "-o", str(folder / "o.png")])
            r.checked += 1
            if code == 3 and err.startswith("rayfarm: error:") and (":3:" in err or ":2:" in err):
                r.refused += 1
            else:
                r.failures.append(f"{text.splitlines()[0]} / Kd {v}: exit {code}: {err.strip()[:160]}")
    return r


def non_finite_families() -> list:
    """Every NaN/inf family: job spec, cameras TOML, render-still and farm options, meshes."""
    folder = _scratch_dir()
    try:
        for name in ("m.obj",):
            _write(folder / name, OBJ_SEEDS[0])
        return (_job_families(folder) + [_cameras_family(folder), _render_still_family(folder), _farm_family(folder),
                                          _mesh_family(folder)])
    finally:
        shutil.rmtree(folder, ignore_errors=True)


# ----------------------------------------------------------------------- rows


def _fuzz_row(figure: Figure, target: Target) -> Row:
    errors = ", ".join(e.__name__ for e in target.expected)
    notes = (f"documented: {errors}; {figure.accepted:,} accepted, {figure.rejected:,} rejected, "
             f"{figure.seconds:.0f} s")
    if figure.unexpected:
        notes += f"; first unexpected: {figure.first_unexpected} on {figure.first_unexpected_input[:120]!r}"
    if figure.hangs:
        notes += f"; first hang on {figure.first_hang_input[:120]!r}"
    return Row(f"fuzz: {figure.title}", figure.text(), f"0 unexpected exceptions, 0 hangs (> {HANG_S:g} s)",
               figure.unexpected == 0 and figure.hangs == 0, command=COMMAND, notes=notes)


def _family_row(r: FamilyResult) -> Row:
    figure = f"{r.refused} of {r.checked} refused (exit 2, one message)"
    if "SceneError" in r.title:
        figure = f"{r.refused} of {r.checked} refused (exit 3, line named)"
    if r.allowed:
        figure += f"; inf allowed where legitimate: {r.allowed_ok} of {r.allowed}"
    notes = "; ".join([r.how] + r.failures[:2])
    return Row(r.title, figure, "all refused, no traceback, no NaN image",
               r.refused == r.checked and r.allowed_ok == r.allowed, command=COMMAND, notes=notes)


def run(quick: bool) -> list:
    """One row per parser (fuzzed) and one per NaN/inf input family."""
    n = QUICK_INPUTS if quick else FULL_INPUTS
    rows = []
    for make in TARGETS:
        target = make()
        try:
            figure = fuzz(target, n)
        finally:
            if target.cleanup:
                target.cleanup()
        print(f"fuzz {target.name}: {figure.text()} ({figure.seconds:.0f} s)", file=sys.stderr)
        rows.append(_fuzz_row(figure, target))
    rows += [_family_row(r) for r in non_finite_families()]
    return rows
