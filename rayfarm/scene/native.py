"""The bindings of rayfarm's C library (``native.c``, built at install as the optional
extension ``rayfarm.scene._native`` and called through ctypes): the loader's per-triangle
passes and its OBJ reader, and whether they are here.

Each is the fast copy of numpy code that stays the reference (tests/scene/test_native.py
and test_obj_native.py compare them) and the fallback: where the install found no C
compiler, where the library does not load, or where ``RAYFARM_NATIVE=0`` is set,
:func:`library` is None and the loader runs the numpy code.

* the gather, float32 zero-area bound and hashes: the bits of
  :func:`rayfarm.scene.mesh._triangle_pass_numpy`;
* the duplicate count's rounds: a subset of the hashes that holds every repeated value,
  as :func:`rayfarm.scene.mesh._thinned` is (other subsets: its buckets differ), so
  :func:`rayfarm.scene.mesh._shared_hashes` returns the same values;
* the PLY index range: :func:`rayfarm.scene.ply._index_range`'s; the positions' column
  extremes and float32 local positions: those of :func:`rayfarm.scene.mesh._used_box`'s
  argmin and argmax and of :func:`rayfarm.scene.mesh._local_positions_numpy`;
* OBJ files in the layouts exporters write: :func:`rayfarm.scene.obj._read_reference`'s
  reading (the corners as int32), or None for any other file.

Why C: numpy needs a pass over memory per operation, and the gather, the float32
zero-area bound and the hashes were ~37 ns a triangle and the duplicate count's rounds
~20 against a budget of ~38 for all of a 500 MB/s binary PLY load (issue 15); in C they
are ~10 and ~7 (4M and 16M triangles). ctypes releases the GIL during each call; none of
the calls allocates. A library whose ``rf_abi_version`` is not :data:`ABI_VERSION` (left
from an older build) is not used: the numpy code runs, with a warning to rebuild.
"""

import ctypes
import dataclasses
import importlib.util
import locale
import os
import threading
import warnings

import numpy as np

# native.c's rf_abi_version: the signatures and meaning of the functions below.
ABI_VERSION = 10
# RAYFARM_NATIVE=0: the numpy passes even where the C library is built (benchmarks, tests).
ENV_SWITCH = "RAYFARM_NATIVE"

_lock = threading.Lock()
_loaded = []  # [library or None], once per process

_P = ctypes.c_void_p
_I64 = ctypes.c_int64
_SIGNATURES = {
    "rf_index_range": (None, [_P, _I64, _I64, _I64, ctypes.c_int, _P, _P]),
    "rf_position_hashes": (None, [_P, _I64, _P]),
    "rf_triangle_pass": (_I64, [_P, _I64, _P, _P, _I64, _I64, _I64, ctypes.c_int, ctypes.c_int,
                                ctypes.c_float, ctypes.c_float, ctypes.c_float, _P, _P, _P]),
    "rf_obj_count": (None, [_P, _I64, _P]),
    "rf_obj_read": (_I64, [_P, _I64, _P, _P, ctypes.c_int, _P, _P, _P, _P, _P, _P, _P]),
    "rf_column_extremes": (None, [_P, _I64, _I64, _I64, ctypes.c_int, _P, _P]),
    "rf_local_positions": (None, [_P, _I64, _I64, _I64, ctypes.c_int, _P, _P]),
    "rf_crowded_rounds": (_I64, [_P, _P, _I64, _I64, ctypes.c_int, ctypes.c_int, _P, _P, ctypes.c_int]),
}


def library():
    """The loaded C library, or None (not built here, or switched off by ENV_SWITCH)."""
    if os.environ.get(ENV_SWITCH, "1") == "0":
        return None
    with _lock:
        if not _loaded:
            _loaded.append(_load())
    return _loaded[0]


def _load():
    spec = importlib.util.find_spec("rayfarm.scene._native")
    if spec is None or not spec.origin:
        return None
    try:
        lib = ctypes.CDLL(spec.origin)
    except OSError as exc:  # a broken build: the numpy code, not an error blamed on a mesh
        warnings.warn(f"{spec.origin} does not load ({exc}); the loader runs its numpy passes "
                      "(rebuild: pip install -e .)", RuntimeWarning, stacklevel=3)
        return None
    version = getattr(lib, "rf_abi_version", None)
    if version is None or version() != ABI_VERSION:
        warnings.warn(f"{spec.origin} is from another build of rayfarm; the loader runs its numpy passes "
                      "(rebuild: pip install -e .)", RuntimeWarning, stacklevel=3)
        return None
    for name, (restype, argtypes) in _SIGNATURES.items():
        fn = getattr(lib, name)
        fn.restype, fn.argtypes = restype, argtypes
    return lib


def corner_layout(corners: np.ndarray):
    """``(row_stride, col_stride, index_bytes)`` of an ``(n, 3)`` corner array the C passes
    read in place (host-order int32 or int64, any strides: a PLY's records too), or None."""
    if corners.ndim != 2 or corners.shape[1] != 3 or corners.dtype.kind != "i":
        return None
    if corners.dtype.itemsize not in (4, 8) or not corners.dtype.isnative:
        return None
    return corners.strides[0], corners.strides[1], corners.dtype.itemsize


def position_layout(positions: np.ndarray):
    """``(row_stride, col_stride, is_double)`` of a non-empty ``(m, 3)`` float32 or
    float64 position array the C code reads in place (any strides and alignment: a
    binary PLY's are a view of the file), or None."""
    if positions.ndim != 2 or positions.shape[1] != 3 or not len(positions):
        return None
    if positions.dtype not in (np.dtype("=f4"), np.dtype("=f8")):
        return None
    return positions.strides[0], positions.strides[1], int(positions.dtype.itemsize == 8)


def column_extremes(lib, positions: np.ndarray) -> tuple:
    """``(argmin, argmax)`` of each column of ``positions`` (which has a
    :func:`position_layout`), as lists of three row indices: numpy's (the first of equal
    values; a column's first NaN where it has one)."""
    low, high = np.empty(3, np.int64), np.empty(3, np.int64)
    lib.rf_column_extremes(positions.ctypes.data, len(positions), *position_layout(positions),
                           low.ctypes.data, high.ctypes.data)
    return low.tolist(), high.tolist()


def local_positions(lib, positions: np.ndarray, centre) -> np.ndarray:
    """float32 ``(m, 3)``: ``positions - centre`` in float64, rounded to float32 once
    (``positions`` has a :func:`position_layout`)."""
    out = np.empty((len(positions), 3), np.float32)
    c = np.asarray(centre, dtype=np.float64)
    lib.rf_local_positions(positions.ctypes.data, len(positions), *position_layout(positions), c.ctypes.data,
                           out.ctypes.data)
    return out


def index_range(lib, corners: np.ndarray) -> tuple:
    """``(min, max)`` corner index (:func:`rayfarm.scene.ply._index_range`); ``corners``
    must have a :func:`corner_layout`."""
    row, col, size = corner_layout(corners)
    low, high = ctypes.c_int64(), ctypes.c_int64()
    lib.rf_index_range(corners.ctypes.data, len(corners), row, col, size, ctypes.byref(low), ctypes.byref(high))
    return low.value, high.value


def position_hashes(lib, positions32: np.ndarray) -> np.ndarray:
    """:func:`rayfarm.scene.mesh._position_hashes` of C-contiguous float32 ``(m, 3)``."""
    positions32 = _contiguous(positions32, np.float32)
    out = np.empty(len(positions32), np.uint64)
    lib.rf_position_hashes(positions32.ctypes.data, len(positions32), out.ctypes.data)
    return out


def triangle_pass(lib, local_positions: np.ndarray, corners: np.ndarray, abc) -> tuple:
    """``(local, maybe, hashes)``: float32 ``(n, 3, 3)`` ``local_positions[corners]``, bool
    ``(n,)`` not proved kept by :func:`rayfarm.scene.area_bound.surely_kept` for ``abc``
    (all True where ``abc`` is None), and each triangle's summed position hash
    (:func:`rayfarm.scene.mesh._summed_hashes`). ``corners`` must have a
    :func:`corner_layout` and indices inside ``local_positions`` (ValueError otherwise)."""
    local_positions = _contiguous(local_positions, np.float32)
    per_position = position_hashes(lib, local_positions)
    row, col, size = corner_layout(corners)
    n = len(corners)
    local = np.empty((n, 3, 3), np.float32)
    maybe = np.empty(n, np.uint8)
    hashes = np.empty(n, np.uint64)
    alpha, beta, gamma = (0.0, 0.0, 0.0) if abc is None else (float(x) for x in abc)
    count = lib.rf_triangle_pass(local_positions.ctypes.data, len(local_positions), per_position.ctypes.data,
                                 corners.ctypes.data, n, row, col, size, int(abc is not None),
                                 alpha, beta, gamma, local.ctypes.data, hashes.ctypes.data, maybe.ctypes.data)
    if count < 0:
        raise ValueError("a corner index is outside the positions")
    return local, maybe.view(bool), hashes


# Bits of bucket above log2(hashes left): 8 buckets a hash keep ~12 % of the distinct
# hashes a round (1 - e^-1/8), where one a hash keeps ~63 %.
SPARE_BITS = 3
MAX_BITS = 32  # a cap on the bucket bits: partitions keep them near 19 (PARTITION_HASHES)
# About this many hashes a partition: its bitsets (8 buckets a hash) are then 128 KB and
# stay in the second-level cache, where one table for all of 16M hashes (32 MB) sent
# every access to memory (23 ns a hash against 7 at 4M).
PARTITION_HASHES = 1 << 16


def crowded_rounds(lib, hashes: np.ndarray, stop_below: int) -> np.ndarray:
    """A subset of uint64 ``hashes`` that keeps every repeated value, thinned round after
    round to those whose bucket holds another (:func:`rayfarm.scene.mesh._thinned`), in
    cache-sized partitions by their top bits where there are many; a new array, at most
    about ``stop_below`` long unless the rounds stop thinning (a round keeps over 7/8)."""
    hashes = _contiguous(hashes, np.uint64)
    n = len(hashes)
    left = np.empty(n, np.uint64)
    partition_bits = max(int(n // PARTITION_HASHES).bit_length() - 1, 0) if n > stop_below else 0
    bits = min(max(int(max(n >> partition_bits, 1) - 1).bit_length() + SPARE_BITS, 6), MAX_BITS)
    table = np.empty(2 << (bits - 6), np.uint64)
    counts = np.empty((1 << partition_bits) + 1, np.int64)
    kept = lib.rf_crowded_rounds(hashes.ctypes.data, left.ctypes.data, n, stop_below, SPARE_BITS, bits,
                                 table.ctypes.data, counts.ctypes.data, partition_bits)
    return left[:kept]


# rf_obj_count's slots (native.c's KW_ enum): lines by their first word, and corners.
OBJ_V, OBJ_VT, OBJ_F, OBJ_USEMTL, OBJ_MTLLIB, OBJ_CORNERS, OBJ_COUNTS = 2, 3, 4, 5, 6, 7, 8
# rf_obj_read's state from block to block (native.c's S_ enum).
S_V, S_VT, S_F, S_CORNER, S_USEMTL, S_MTLLIB, S_FIRST_UV, OBJ_STATE = 1, 2, 3, 4, 5, 6, 7, 8
# The OBJ reader reads a file a block of lines at a time into one buffer, twice (counts,
# then values): no copy of the file in memory (a 16M-triangle exporter's OBJ is 1.7 GB,
# all of it fresh pages), and each block is parsed while the cache still holds it.
OBJ_BLOCK_BYTES = 1 << 22
# A line longer than this (the buffer grows to hold one) is not in the reader's layout.
MAX_OBJ_LINE_BYTES = 1 << 26


class _LongLine(Exception):
    """A line longer than MAX_OBJ_LINE_BYTES."""


def _line_blocks(path):
    """``(buffer, size)`` of each block of whole lines of the file (the last may end
    without a newline), read into one reused bytearray of OBJ_BLOCK_BYTES (grown to hold
    a longer line): the next block overwrites it."""
    buf, start = bytearray(OBJ_BLOCK_BYTES), 0  # start: the bytes of a line carried over
    with open(path, "rb") as f:
        while True:
            with memoryview(buf) as view:
                end = start + f.readinto(view[start:])
            if end == start:  # the end of the file
                if start:
                    yield buf, start
                return
            cut = buf.rfind(b"\n", 0, end) + 1
            if cut == 0:  # no line ends yet: the buffer holds part of one line
                if end == len(buf):
                    if len(buf) >= MAX_OBJ_LINE_BYTES:
                        raise _LongLine
                    buf.extend(bytes(len(buf)))
                start = end
                continue
            yield buf, cut
            buf[:end - cut] = buf[cut:end]
            start = end - cut


def _buffer_address(buf: bytearray) -> int:
    """The address of a bytearray's bytes, valid until it is resized."""
    head = ctypes.c_char.from_buffer(buf)
    try:
        return ctypes.addressof(head)
    finally:
        del head  # releases the export, so that _line_blocks may grow the buffer


def obj_counts(lib, path) -> np.ndarray:
    """int64 counts of an OBJ file's lines by their first word, at ``OBJ_V`` ...
    ``OBJ_MTLLIB``, and ``OBJ_CORNERS``, the words of every ``f`` line after the ``f``:
    what :func:`obj_read` will fill, if the file is in its layout; None for a line over
    MAX_OBJ_LINE_BYTES."""
    counts = np.zeros(OBJ_COUNTS, np.int64)
    try:
        for buf, size in _line_blocks(path):
            lib.rf_obj_count(_buffer_address(buf), size, counts.ctypes.data)
    except _LongLine:
        return None
    return counts


@dataclasses.dataclass
class ObjRead:
    """What the C reader makes of an OBJ file (native.c's rf_obj_read says which files)."""

    positions: np.ndarray  # float64 (v, 3): every "v" line, each the nearest double to its decimal
    uv_table: np.ndarray  # float64 (vt, 2): every "vt" line's u and v (0 where it has no v)
    corners: np.ndarray  # int32 (corners,): each face corner's zero-based position, checked
    uv_corners: np.ndarray | None  # int32 (corners,): its vt row, -1 for none; None: no vt lines
    sizes: np.ndarray | None  # int32 (faces,): corners a face; None: every face a triangle
    first_uv_corner: int  # the first corner of the first face after a vt line; -1: none
    usemtl_faces: np.ndarray  # int64 (k,): the faces before each usemtl line
    usemtl_text: list  # bytes: each usemtl line's text after the keyword
    mtllib_text: list  # bytes: each mtllib line's text after the keyword


def obj_read(lib, path, counts: np.ndarray) -> "ObjRead | None":
    """An OBJ file in the layouts exporters write (``v``, ``vt``, polygon faces of
    ``p``, ``p/t``, ``p/t/n`` or ``p//n`` corners with negative indices, ``usemtl``,
    ``mtllib``, the statements the reference reads past, comments; native.c's rf_obj_read
    says exactly which), with ``counts`` from :func:`obj_counts`; None for any other file,
    and for one that changed since it was counted (the numpy readers of
    :mod:`rayfarm.scene.obj` then read it, and word any error). int32 corners: 12 bytes a
    triangle less to touch than int64, and no file under the size limit has 2^31 positions."""
    n_v, n_vt, n_f, n_corners = (int(counts[k]) for k in (OBJ_V, OBJ_VT, OBJ_F, OBJ_CORNERS))
    positions = np.empty((n_v, 3), np.float64)
    uv_table = np.empty((n_vt, 2), np.float64)
    corners = np.empty(n_corners, np.int32)
    uv_corners = np.empty(n_corners, np.int32) if n_vt else None
    # every face has three corners or more, so as many corners as 3 a face means triangles
    sizes = None if n_corners == 3 * n_f else np.empty(n_f, np.int32)
    usemtl = np.empty((int(counts[OBJ_USEMTL]), 3), np.int64)
    mtllib = np.empty((int(counts[OBJ_MTLLIB]), 2), np.int64)
    state = np.zeros(OBJ_STATE, np.int64)
    state[S_FIRST_UV] = -1
    usemtl_text, mtllib_text = [], []
    strtod_ok = int(locale.localeconv()["decimal_point"] == ".")  # strtod reads as float() does
    try:
        for buf, size in _line_blocks(path):
            u, m = int(state[S_USEMTL]), int(state[S_MTLLIB])
            if lib.rf_obj_read(_buffer_address(buf), size, counts.ctypes.data, state.ctypes.data, strtod_ok,
                               positions.ctypes.data, uv_table.ctypes.data, corners.ctypes.data,
                               _address(uv_corners), _address(sizes), usemtl.ctypes.data, mtllib.ctypes.data) != 0:
                return None
            # the text's bounds are in this block's bytes: taken now, before the next block
            usemtl_text += [bytes(buf[a:b]) for a, b in usemtl[u:int(state[S_USEMTL]), 1:].tolist()]
            mtllib_text += [bytes(buf[a:b]) for a, b in mtllib[m:int(state[S_MTLLIB])].tolist()]
    except _LongLine:
        return None
    read = [state[k] for k in (S_V, S_VT, S_F, S_CORNER, S_USEMTL, S_MTLLIB)]
    if read != [counts[k] for k in (OBJ_V, OBJ_VT, OBJ_F, OBJ_CORNERS, OBJ_USEMTL, OBJ_MTLLIB)]:
        return None  # the file changed between the passes
    return ObjRead(positions, uv_table, corners, uv_corners, sizes, int(state[S_FIRST_UV]), usemtl[:, 0],
                   usemtl_text, mtllib_text)


def _address(array):
    """An array's data pointer for C, or None (NULL) for no array."""
    return None if array is None else array.ctypes.data


def _contiguous(array: np.ndarray, dtype) -> np.ndarray:
    """``array`` as C-contiguous and aligned ``dtype`` (a copy only where it is not): what
    the C code reads with plain loads."""
    return np.require(array, dtype=dtype, requirements=["C", "A"])
