"""Device selection and the program cache's refusal of fast-math build options."""

import pytest

from rayfarm.errors import DeviceError
from rayfarm.kernels import device

SOURCE = "__kernel void k(__global float *a) { a[get_global_id(0)] = 1.0f; }"


@pytest.mark.parametrize("suffix", ["fast-relaxed-math", "finite-math-only", "unsafe-math-optimizations"])
def test_fast_math_options_are_refused(suffix):
    """The slab test needs IEEE inf/NaN, so no build may drop them."""
    with pytest.raises(ValueError, match="not allowed"):
        device.build_program(device.get_device(), SOURCE, ("-cl-" + suffix,))


def test_ordinary_options_build():
    program = device.build_program(device.get_device(), SOURCE, ("-cl-std=CL1.2",))
    assert program.k is not None


def test_a_name_that_matches_no_device_is_a_device_error():
    with pytest.raises(DeviceError, match="no OpenCL device matches"):
        device.get_device("no-such-device-name-xyz")


def test_default_device_is_pocl_cpu(monkeypatch):
    monkeypatch.delenv("RAYFARM_DEVICE", raising=False)
    dev = device.get_device()
    assert "portable computing language" in dev.platform.name.lower()


class _Platform:
    def __init__(self, name, version):
        self.name, self.version = name, version


class _Device:
    """Only what default_device reads: the platform's name and version, and the type."""

    def __init__(self, label, platform, version, cpu=True):
        import pyopencl as cl

        self.label = label
        self.platform = _Platform(platform, version)
        self.type = cl.device_type.CPU if cpu else cl.device_type.GPU


POCL = "Portable Computing Language"


def test_the_newest_pocl_cpu_is_the_default_whatever_the_order():
    """pip's PoCL 3.0 (LLVM 14) cannot build on CPUs newer than LLVM 14; a system 3.1 beside it wins."""
    pip = _Device("pip", POCL, "OpenCL 3.0 PoCL 3.0-rc2  Linux, Release, RELOC, LLVM 14.0.6")
    system = _Device("system", POCL, "OpenCL 3.0 PoCL 3.1+debian  Linux, None+Asserts, LLVM 15.0.6")
    assert device.default_device([pip, system]).label == "system"
    assert device.default_device([system, pip]).label == "system"


def test_a_pocl_gpu_backend_or_another_vendor_listed_first_is_not_the_default():
    gpu = _Device("pocl-cuda", POCL, "OpenCL 3.0 PoCL 6.0  CUDA", cpu=False)
    vendor = _Device("vendor", "NVIDIA CUDA", "OpenCL 3.0 CUDA 13.0")
    cpu = _Device("cpu", POCL, "OpenCL 3.0 PoCL 3.0-rc2")
    assert device.default_device([vendor, gpu, cpu]).label == "cpu"
    assert device.default_device([vendor]).label == "vendor"


def test_pocl_version_is_read_from_the_platform_version():
    assert device.pocl_version(_Device("a", POCL, "OpenCL 3.0 PoCL 3.1+debian  Linux")) == (3, 1)
    assert device.pocl_version(_Device("b", "NVIDIA CUDA", "OpenCL 3.0 CUDA 13.0.48")) == ()


def test_an_unknown_cpu_build_failure_says_what_to_install():
    log = "Build on <pyopencl.Device 'pthread-AMD EPYC'>:\n\nerror: unknown target CPU 'generic'\n"
    assert "pocl-opencl-icd" in device.build_failure_hint(log)
    assert device.build_failure_hint("error: use of undeclared identifier 'x'") == ""


def test_the_default_device_passes_the_check(monkeypatch):
    monkeypatch.delenv("RAYFARM_DEVICE", raising=False)
    device.check_device(device.get_device())
