"""The farm's failure policy: what an error means and what it costs, in one place.

Every path that handles a failed tile asks this module (the worker loop, the
scheduler's lease reaper, the CLI's summaries). Errors fall in four kinds:

``permanent``
    The job cannot succeed as it stands: a bad spec, scene or output
    (:class:`JobSpecError`, :class:`SceneError`, :class:`OutputError`), or its scene
    blob corrupt in Redis (:class:`CacheIntegrityError` reaching the worker loop: BVH
    cache entries are rebuilt inside the cache and never get this far). The job fails
    at once with the reason; no tile attempts are burned.
``unfit``
    This worker is too small for the job: its scene's estimated peak is over the
    worker's available memory (:class:`TooSmallError`, checked before any chunk is
    read). The tile goes back to the queue uncounted and the worker leaves the job at
    once, blocklisted for it but not counted toward quarantine: a bigger worker may
    render it. When no live worker is left for the job, it fails with the reason.
``worker``
    This worker cannot render now, whatever the tile: its device
    (:class:`DeviceError`, OpenCL runtime errors), its cache directory (``OSError``),
    memory. The tile goes back to the queue *uncounted*; the failure counts against
    the worker, every time.
``transient``
    The farm hiccuped (Redis connection or timeout errors, Redis out of memory):
    retried with backoff, nothing counted.
``tile``
    Anything else: the tile may be at fault. It counts against the tile (it is
    dead-lettered on its :data:`DEFAULT_MAX_ATTEMPTS`-th start) and against the worker
    once per distinct tile, so one poisoned tile does not blocklist the workers that
    tried it, but a worker failing tile after tile is caught.

Against a worker: after :data:`BLOCKLIST_AFTER` counted failures on one job the worker
is blocklisted for that job (it takes no more of its tiles); blocklisted on
:data:`QUARANTINE_AFTER` jobs it is quarantined: it stops claiming altogether and
``status`` shows it. When every live worker is blocklisted for a job, nothing could
finish it: the job fails with the reason instead of waiting forever.

The attempt rule is written once: a tile's starts are counted when it is claimed;
:func:`is_last_attempt` says whether a failure on this start dead-letters it, and
:func:`exhausted_before_start` whether a claim arrives with nothing left.
"""

import redis

from rayfarm.errors import (CacheIntegrityError, DeviceError, JobSpecError, OutputError, SceneError, SetupError,
                            TooSmallError)

PERMANENT, UNFIT, WORKER, TRANSIENT, TILE = "permanent", "unfit", "worker", "transient", "tile"

DEFAULT_MAX_ATTEMPTS = 3  # starts of a tile before it is dead-lettered
BLOCKLIST_AFTER = 2  # worker-local failures on one job before the worker leaves that job
QUARANTINE_AFTER = 3  # jobs a worker is blocklisted on before it stops claiming
BACKOFF_BASE_S = 0.5
BACKOFF_CAP_S = 30.0
# Frame write retries (disk full, read-only volume): 1 s, 2 s, 4 s ... at most a minute
# apart; the 8th failure fails the job (about two minutes after the first, time enough
# to free a disk or remount a volume).
FRAME_RETRY_BASE_S = 1.0
FRAME_RETRY_CAP_S = 60.0
FRAME_WRITE_ATTEMPTS = 8

_PERMANENT_TYPES = (JobSpecError, SceneError, OutputError, CacheIntegrityError)
_TRANSIENT_TYPES = (redis.ConnectionError, redis.TimeoutError, redis.exceptions.BusyLoadingError,
                    redis.exceptions.OutOfMemoryError)


def _is_opencl_error(exc: BaseException) -> bool:
    """pyopencl's errors, without importing pyopencl here."""
    return type(exc).__module__.split(".")[0] == "pyopencl"


def _is_redis_oom(exc: BaseException) -> bool:
    """Redis out of memory inside a Lua script comes back as a plain ResponseError, and a
    replica being promoted refuses writes: both pass."""
    if isinstance(exc, redis.exceptions.ReadOnlyError):
        return True
    return isinstance(exc, redis.ResponseError) and "OOM command not allowed" in str(exc)


def classify(exc: BaseException) -> str:
    """The kind of an error (see the module doc)."""
    if isinstance(exc, _TRANSIENT_TYPES) or _is_redis_oom(exc):
        return TRANSIENT
    if isinstance(exc, _PERMANENT_TYPES):
        return PERMANENT
    if isinstance(exc, TooSmallError):
        return UNFIT
    if isinstance(exc, (DeviceError, SetupError, MemoryError, OSError)) or _is_opencl_error(exc):
        return WORKER
    return TILE


def frame_retry_s(attempts: int) -> float:
    """Seconds to wait before writing a frame again after ``attempts`` failed writes."""
    return backoff_s(attempts, FRAME_RETRY_BASE_S, FRAME_RETRY_CAP_S)


def is_last_attempt(attempts: int, max_attempts: int) -> bool:
    """Whether a failure on start number ``attempts`` dead-letters the tile."""
    return attempts >= max_attempts


def exhausted_before_start(attempts: int, max_attempts: int) -> bool:
    """Whether a claim on start number ``attempts`` has no attempt left to run
    (earlier starts were lost with their worker)."""
    return attempts > max_attempts


def should_blocklist(failures_on_job: int) -> bool:
    """Whether a worker with this many worker-local failures on a job leaves it."""
    return failures_on_job >= BLOCKLIST_AFTER


def should_quarantine(blocklisted_jobs: int) -> bool:
    """Whether a worker blocklisted on this many jobs stops claiming."""
    return blocklisted_jobs >= QUARANTINE_AFTER


def backoff_s(failures: int, base: float = BACKOFF_BASE_S, cap: float = BACKOFF_CAP_S) -> float:
    """Seconds to wait after ``failures`` consecutive failures: base · 2^(n-1), capped."""
    if failures <= 0:
        return 0.0
    return min(cap, base * 2.0 ** (failures - 1))
