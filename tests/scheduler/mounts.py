"""A small tmpfs for tests of full and read-only filesystems (needs root and mount).

``small_tmpfs(path, size)`` mounts one and unmounts it on exit; where mounting is not
permitted (not root, a container without CAP_SYS_ADMIN, no ``mount``) the test is
skipped with the reason. :class:`Tmpfs` fills it, frees it and remounts it read-only.
"""

import contextlib
import os
import shutil
import subprocess
from pathlib import Path

import pytest

PAGE = 4096  # tmpfs allocates whole pages


def pages(nbytes: int) -> int:
    """Bytes that ``nbytes`` of file data take on a tmpfs (whole pages)."""
    return -(-int(nbytes) // PAGE) * PAGE


class Tmpfs:
    """A mounted tmpfs at ``path``."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.filler = self.path / ".filler"

    def free(self) -> int:
        """Bytes free now."""
        st = os.statvfs(self.path)
        return st.f_bavail * st.f_frsize

    def fill(self, leave: int = 0) -> None:
        """Take all but ``leave`` bytes (rounded up to whole pages) with a filler file."""
        size = self.free() - pages(leave)
        with open(self.filler, "wb") as f:
            f.write(b"\0" * max(size, 0))
        assert self.free() == pages(leave), (self.free(), leave)

    def unfill(self) -> None:
        """Delete the filler: the space is free again."""
        self.filler.unlink()

    def remount(self, mode: str) -> None:
        """Remount ``ro`` or ``rw``."""
        _mount(["-o", f"remount,{mode}", str(self.path)])


def _mount(args) -> None:
    proc = subprocess.run(["mount", *args], capture_output=True, text=True, timeout=30)
    if proc.returncode != 0:
        raise OSError(f"mount {' '.join(args)}: {proc.stderr.strip() or proc.returncode}")


@contextlib.contextmanager
def small_tmpfs(path, size: int):
    """Mount a ``size``-byte tmpfs at ``path`` for the block; skip the test if not permitted."""
    path = Path(path)
    path.mkdir(parents=True, exist_ok=True)
    if shutil.which("mount") is None or shutil.which("umount") is None:
        pytest.skip("needs mount/umount to make a small tmpfs; not installed")
    try:
        _mount(["-t", "tmpfs", "-o", f"size={int(size)},mode=0755", "tmpfs", str(path)])
    except OSError as exc:
        pytest.skip(f"cannot mount a tmpfs here (needs root with mount permission): {exc}")
    try:
        yield Tmpfs(path)
    finally:
        proc = subprocess.run(["umount", str(path)], capture_output=True, timeout=30)
        if proc.returncode != 0:
            subprocess.run(["umount", "-l", str(path)], capture_output=True, timeout=30)
