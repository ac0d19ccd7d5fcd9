"""The error types a user can act on, and the exit code each maps to.

Every error a user can cause is one of these. The CLI prints ``str(error)`` as one
line and exits with ``error.exit_code``; nothing else is shown unless ``--debug``.
"""


class RayfarmError(Exception):
    """Base class: a problem with a message the user can act on."""

    exit_code = 1


class SceneError(RayfarmError):
    """A mesh or material file is missing, unreadable, or holds bad geometry."""

    exit_code = 3


class JobSpecError(RayfarmError):
    """A job spec is invalid. Carries every problem found, not just the first."""

    exit_code = 2

    def __init__(self, problems, source="job spec"):
        if isinstance(problems, str):
            problems = [problems]
        self.problems = list(problems)
        self.source = source
        lines = "\n".join(f"  - {p}" for p in self.problems)
        super().__init__(f"{source}: {len(self.problems)} problem(s):\n{lines}")


class CacheIntegrityError(RayfarmError):
    """A cache entry or blob failed its hash check; it must be discarded."""

    exit_code = 4


class DeviceError(RayfarmError):
    """No usable OpenCL device, or a program failed to build (log attached)."""

    exit_code = 5


class QueueError(RayfarmError):
    """Redis is unreachable or a job/tile id does not exist."""

    exit_code = 6


class OutputError(RayfarmError):
    """An output image could not be written (OpenImageIO failed, disk full, no permission)."""

    exit_code = 7


class SetupError(RayfarmError):
    """This machine cannot run the part it was asked to (a cache directory it cannot write)."""

    exit_code = 8


class TooSmallError(SetupError):
    """This machine has too little memory for the job's scene; a bigger one may render it."""
