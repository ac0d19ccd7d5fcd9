#!/usr/bin/env bash
# Make sure the default OpenCL device builds and runs a kernel; used by `make` and CI.
#
# pip's pocl-binary-distribution (PoCL 3.0, LLVM 14) cannot compile for CPUs newer
# than LLVM 14 (AMD Zen 5 reads as "generic" and the compiler refuses it). Where that
# happens and this is a Debian-like machine run as root, install Debian's PoCL, which
# maps such CPUs to a known target; rayfarm picks the newest PoCL by itself. PoCL 3.0
# also miscompiles the 16-ray packet kernels where it does build (AMD Zen 4), so a
# device without packets gets the same install; it still renders with single rays if
# the install is not possible. Anywhere else, print what `rayfarm devices --check`
# says and fail when the device cannot build kernels at all.
set -uo pipefail
BIN=${1:-.venv/bin}

if "$BIN/rayfarm" devices --check --packets >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "ensure-opencl: the default OpenCL device cannot build kernels, or not the packet kernels; installing Debian's pocl-opencl-icd" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q pocl-opencl-icd >/dev/null \
        || { apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q pocl-opencl-icd >/dev/null; }
fi
"$BIN/rayfarm" devices --check
