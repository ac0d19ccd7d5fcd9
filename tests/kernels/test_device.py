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
