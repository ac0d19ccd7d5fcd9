"""The optional C part of rayfarm: rayfarm/scene/native.c, the loader's per-triangle passes
(rayfarm/scene/native.py loads it with ctypes). Optional: where no C compiler is found the
install goes on and the loader runs its numpy passes, which compute the same bits.
Everything else is in pyproject.toml."""

from setuptools import Extension, setup

setup(
    ext_modules=[
        Extension(
            "rayfarm.scene._native",
            sources=["rayfarm/scene/native.c"],
            # IEEE float32 as written: the zero-area prefilter is a proof about its roundings
            extra_compile_args=["-O3", "-ffp-contract=off", "-fno-fast-math", "-std=c99"],
            optional=True,
        )
    ]
)
