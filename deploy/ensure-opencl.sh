#!/usr/bin/env bash
# Make sure the default OpenCL device builds and runs a kernel; used by `make` and CI.
#
# pip's pocl-binary-distribution (PoCL 3.0, LLVM 14) cannot compile for CPUs newer
# than LLVM 14 (AMD Zen 5 reads as "generic" and the compiler refuses it). Where that
# happens and this is a Debian-like machine run as root, install Debian's PoCL, which
# maps such CPUs to a known target; rayfarm picks the newest PoCL by itself. Anywhere
# else, print what `rayfarm devices --check` says and fail.
set -uo pipefail
BIN=${1:-.venv/bin}

if "$BIN/rayfarm" devices --check >/dev/null 2>&1; then
    exit 0
fi
if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null 2>&1; then
    echo "ensure-opencl: the default OpenCL device cannot build kernels; installing Debian's pocl-opencl-icd" >&2
    DEBIAN_FRONTEND=noninteractive apt-get install -y -q pocl-opencl-icd >/dev/null \
        || { apt-get update -q >/dev/null && DEBIAN_FRONTEND=noninteractive apt-get install -y -q pocl-opencl-icd >/dev/null; }
fi
"$BIN/rayfarm" devices --check
