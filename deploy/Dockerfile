# One image for the scheduler and the workers. PoCL's CPU device comes with the
# pocl-binary-distribution wheel, so no OpenCL driver is needed on the host. That
# PoCL (3.0, LLVM 14) cannot compile for CPUs newer than LLVM 14 (AMD Zen 5), so the
# image also carries Debian's PoCL 3.1, which rayfarm prefers as the newer one.
FROM python:3.11-slim
RUN apt-get update && apt-get install -y --no-install-recommends pocl-opencl-icd \
    && rm -rf /var/lib/apt/lists/*
RUN useradd --create-home --uid 1000 rayfarm  # the uid deploy/k8s runs as
WORKDIR /opt/rayfarm
COPY pyproject.toml setup.py README.md ./
COPY rayfarm ./rayfarm
# gcc only for the build of the loader's C passes (rayfarm/scene/native.c), removed after.
# Not libc6-dev: Debian's PoCL needs it (pocl-opencl-icd -> libpocl2 -> clang-15 -> libc6-dev),
# so purging it would take the PoCL 3.1 above with it; --auto-remove keeps what PoCL needs.
RUN apt-get update && apt-get install -y --no-install-recommends gcc \
    && pip install --no-cache-dir . \
    && apt-get purge -y --auto-remove gcc && rm -rf /var/lib/apt/lists/*
USER rayfarm
ENTRYPOINT ["rayfarm"]
