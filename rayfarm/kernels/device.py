"""OpenCL device selection, contexts and queues, and programs built once.

The default device is PoCL's CPU device, so a machine with no OpenCL driver still
renders. ``--device`` / ``RAYFARM_DEVICE`` pick another by index (into
:func:`list_devices`) or by a case-insensitive substring of its name or platform.

Programs are built once per (device, source, options) and kept for the process.
Fast-math options are never used: the slab test relies on IEEE inf and NaN.
"""

import hashlib
import os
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
    """One line naming a device: platform, name, compute units."""
    return f"{device.platform.name.strip()} | {device.name.strip()} | {device.max_compute_units} CU"


def get_device(spec=None):
    """The device named by ``spec`` (index or name substring), env, or PoCL's CPU."""
    spec = spec if spec not in (None, "") else os.environ.get("RAYFARM_DEVICE")
    devices = list_devices()
    if not devices:
        raise DeviceError("no OpenCL device found; install pocl-binary-distribution")
    if spec in (None, ""):
        pocl = [dev for dev in devices if "portable computing language" in dev.platform.name.lower()]
        # PoCL's CPU device, not a PoCL GPU back-end (pocl-cuda) that may come first
        cpu = [dev for dev in pocl if dev.type & _cl().device_type.CPU]
        return (cpu or pocl or devices)[0]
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
        raise DeviceError(f"OpenCL build failed on {describe(device)}:\n{exc}") from exc
    with _lock:
        _programs[key] = program
    return program
