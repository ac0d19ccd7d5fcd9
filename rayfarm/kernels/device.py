"""OpenCL device selection, contexts and queues, and programs built once.

The default device is PoCL's CPU device, so a machine with no OpenCL driver still
renders. Where several PoCL builds are installed (pip's pocl-binary-distribution
and a system package), the newest PoCL is the default: pip's PoCL 3.0 carries
LLVM 14, which does not know CPUs newer than it (AMD Zen 5, family 26, is
"generic" to it and its compiler refuses to build for that). ``--device`` / ``RAYFARM_DEVICE`` pick another by index (into
:func:`list_devices`) or by a case-insensitive substring of its name or platform.

Programs are built once per (device, source, options) and kept for the process.
Fast-math options are never used: the slab test relies on IEEE inf and NaN.
"""

import hashlib
import os
import re
import threading
import warnings

from rayfarm.errors import DeviceError

# The fast-math build options, by their suffix after "-cl-" (spelled out nowhere so that
# the repository's grep for them finds only real uses): refused by build_program.
FORBIDDEN_MATH_SUFFIXES = ("fast-relaxed-math", "finite-math-only", "unsafe-math-optimizations")

_lock = threading.Lock()
_contexts = {}
_queues = {}
_programs = {}


def _cl():
    import pyopencl as cl

    return cl


def list_devices():
    """Every OpenCL device on every platform, in a stable order."""
    cl = _cl()
    try:
        platforms = cl.get_platforms()
    except cl.Error as exc:
        raise DeviceError(f"no OpenCL platform found ({exc}); install pocl-binary-distribution") from exc
    devices = []
    for platform in platforms:
        try:
            devices.extend(platform.get_devices())
        except cl.Error:
            continue
    return devices


def describe(device) -> str:
    """One line naming a device: platform (with PoCL's version), name, compute units."""
    version = ".".join(map(str, pocl_version(device)))
    platform = f"{device.platform.name.strip()} {version}".strip()
    return f"{platform} | {device.name.strip()} | {device.max_compute_units} CU"


def pocl_version(device) -> tuple:
    """(major, minor) of the PoCL build behind ``device``; () for other platforms."""
    match = re.search(r"PoCL (\d+)\.(\d+)", device.platform.version or "")
    return (int(match.group(1)), int(match.group(2))) if match else ()


def host_ptr_usable(device, array) -> bool:
    """Whether a buffer may use ``array`` in place (USE_HOST_PTR) rather than a copy: only
    on a CPU device (its memory is host memory) and only when the array starts on the
    device's base address alignment. PoCL declares buffer arguments that aligned, and its
    vector loads crashed on arrays that were not (a BVH entry's or a mesh's arrays inside
    a blob's bytes sit at any 8-byte offset)."""
    if not device.type & _cl().device_type.CPU:
        return False
    return array.ctypes.data % (device.mem_base_addr_align // 8) == 0


# The oldest PoCL whose compiler builds and runs the 16-lane packet kernels (packets.cl)
# correctly. pip's pocl-binary-distribution 3.0 (LLVM 14) targets AVX2 on AMD Zen 4
# ("znver3") and there either aborts the whole process in code generation ("Do not know
# how to scalarize this operator's operand") or returns wrong closest hits (638 of 3,072
# rays on a test soup); its kernel cache also reloads any program that uses vstore16 with
# no kernels in it. Debian's PoCL 3.1 (LLVM 15) runs them bit-identical to single rays.
MIN_PACKET_POCL = (3, 1)


def packets_problem(device) -> str:
    """Why the packet kernels must not run on ``device``, or "" when they may."""
    if not device.type & _cl().device_type.CPU:
        return "packets are for CPU devices (16 rays of private state per work-item)"
    version = pocl_version(device)
    if version and version < MIN_PACKET_POCL:
        return (f"PoCL {'.'.join(map(str, version))} miscompiles the 16-lane packet kernels; "
                f"packets need PoCL {'.'.join(map(str, MIN_PACKET_POCL))} or newer "
                "(Debian: apt-get install pocl-opencl-icd)")
    return ""


def default_device(devices):
    """PoCL's CPU device, the newest PoCL first; then any PoCL device; then the first device.

    A PoCL GPU back-end (pocl-cuda) may come first in the list, so CPU-ness is checked.
    """
    pocl = [dev for dev in devices if "portable computing language" in dev.platform.name.lower()]
    cpu = [dev for dev in pocl if dev.type & _cl().device_type.CPU]
    newest_first = sorted(cpu, key=pocl_version, reverse=True)  # stable: list order breaks ties
    return (newest_first or pocl or devices)[0]


def get_device(spec=None):
    """The device named by ``spec`` (index or name substring), env, or PoCL's CPU."""
    spec = spec if spec not in (None, "") else os.environ.get("RAYFARM_DEVICE")
    devices = list_devices()
    if not devices:
        raise DeviceError("no OpenCL device found; install pocl-binary-distribution")
    if spec in (None, ""):
        return default_device(devices)
    spec = str(spec)
    if spec.isdigit():
        idx = int(spec)
        if idx >= len(devices):
            raise DeviceError(f"device index {idx} out of range: {len(devices)} device(s); see `rayfarm devices`")
        return devices[idx]
    for dev in devices:
        if spec.lower() in describe(dev).lower():
            return dev
    raise DeviceError(f"no OpenCL device matches {spec!r}; see `rayfarm devices`")


def get_context(device):
    """One context per device for the whole process."""
    cl = _cl()
    key = device.int_ptr
    with _lock:
        if key not in _contexts:
            _contexts[key] = cl.Context([device])
        return _contexts[key]


def get_queue(device):
    """One in-order command queue per device for the whole process."""
    cl = _cl()
    key = device.int_ptr
    ctx = get_context(device)
    with _lock:
        if key not in _queues:
            _queues[key] = cl.CommandQueue(ctx, device)
        return _queues[key]


def build_program(device, source: str, options=()):
    """The program for (device, source, options), built on first use and kept.

    Raises :class:`DeviceError` with the build log when the build fails.
    """
    cl = _cl()
    options = tuple(options)
    for opt in options:
        if opt.startswith("-cl-") and opt[4:] in FORBIDDEN_MATH_SUFFIXES:
            raise ValueError(f"{opt} is not allowed: the kernels rely on IEEE inf/NaN")
    digest = hashlib.sha256(source.encode()).hexdigest()
    key = (device.int_ptr, digest, options)
    with _lock:
        program = _programs.get(key)
    if program is not None:
        return program
    ctx = get_context(device)
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # pyopencl warns on non-empty build logs
            program = cl.Program(ctx, source).build(options=list(options))
    except cl.RuntimeError as exc:
        raise DeviceError(f"OpenCL build failed on {describe(device)}:\n{exc}{build_failure_hint(str(exc))}") from exc
    with _lock:
        _programs[key] = program
    return program


UNKNOWN_CPU_HINT = (
    "\nThis PoCL's compiler does not know this CPU (pip's pocl-binary-distribution 3.0 carries "
    "LLVM 14, older than AMD Zen 5 and other recent CPUs). Install a newer PoCL, for example "
    "Debian's `apt-get install pocl-opencl-icd` (3.1, which maps such CPUs to a known target); "
    "rayfarm then picks the newest PoCL by itself. Or name another device with --device / RAYFARM_DEVICE."
)


def build_failure_hint(log: str) -> str:
    """What to do about a build log's known cause, or ""."""
    return UNKNOWN_CPU_HINT if "unknown target CPU" in log else ""


CHECK_SOURCE = "__kernel void rf_check(__global float *a) { a[get_global_id(0)] = 2.0f * get_global_id(0); }"


def check_device(device) -> None:
    """Build and run a tiny kernel on ``device``; :class:`DeviceError` (with a hint) if it cannot."""
    import numpy as np

    cl = _cl()
    program = build_program(device, CHECK_SOURCE)
    queue = get_queue(device)
    out = np.zeros(64, dtype=np.float32)
    buf = cl.Buffer(get_context(device), cl.mem_flags.WRITE_ONLY, out.nbytes)
    program.rf_check(queue, (out.size,), None, buf)
    cl.enqueue_copy(queue, out, buf)
    queue.finish()
    if not np.array_equal(out, 2.0 * np.arange(out.size, dtype=np.float32)):
        raise DeviceError(f"{describe(device)} ran the check kernel wrongly")
