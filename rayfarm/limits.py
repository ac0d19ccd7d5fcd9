"""Every limit that more than one part of the farm checks, defined once.

The job spec rejects a value past one of these before anything is queued; the
builders, the queue and the scheduler enforce the same numbers, so a job that
passes validation never fails later on a stricter cap (``bins = 512`` used to pass
the spec's 2..1024 and then fail every tile on the builder's 2..256).

A value beyond a cap is a typo or would exhaust memory, not a render.
"""

# Frame and sampling sizes (the job spec and render-still).
MAX_WIDTH = 16384  # output pixels
MAX_HEIGHT = 16384
MAX_SUPERSAMPLING = 16  # k; k*k subpixels per output pixel
MAX_SAMPLES = 4096  # AO samples per subpixel
MAX_SEED = 2**32 - 1  # the seed feeds a 32-bit counter-based hash

# Tiles (the job spec, the scheduler's expansion and the tile format).
MAX_TILE = 4096  # tile edge in output pixels
MAX_TILES_PER_FRAME = 16384  # tiles one frame splits into
MAX_TILE_SUBPIXELS = 2048 * 2048  # subpixels in one tile's buffer (64 MiB of float32 RGBA)
MAX_TILES_PER_JOB = 1_000_000  # tiles one job expands into (frames x tiles per frame)
MAX_QUEUED_TILES = 4_000_000  # tiles of all unfinished jobs together: admission at submit
EXPAND_BATCH = 10_000  # tiles written to Redis per expansion step (no giant MULTI)

# BVH builders (the job spec's [bvh], the builders, the CLI's --bins).
MIN_BINS, MAX_BINS = 2, 256  # SAH bins of the binned builder

# Scenes (the job spec, submit and the queue).
MAX_MESHES = 64  # mesh files in [scene].mesh
MAX_OBJECTS = 100_000  # [[object]] tables per job
MAX_OBJECT_KEYS = 10_000  # keys per object
MAX_CAMERA_KEYS = 10_000
# Triangles in one scene. Kernels index nodes and triangles with 32-bit ints, and a
# binary tree of n triangles has 2n - 1 nodes, so n must stay below 2**30.
MAX_SCENE_TRIANGLES = 2**30 - 1
MAX_MESH_FILE_BYTES = 8 * 2**30  # a mesh file, checked before it is read
# Texels in one texture, checked before it is decoded: 8192 x 8192 is 1 GiB of float32 RGBA.
MAX_TEXTURE_TEXELS = 2**26
# A scene's size is limited by memory, not by Redis: its blob is stored in chunks
# (rayfarm/queue/scenes.py). Submit refuses a blob that would not fit the Redis server's
# maxmemory; a worker refuses, before fetching it, a scene whose estimated peak (the blob
# plus this many bytes a triangle: BVH build, cache entry, upload, render) is over the
# memory available to it (rayfarm/worker/scenes.py). Measured peak RSS of a `rayfarm
# worker` (PoCL CPU device, sweep, wide layout) through `rayfarm render`, per triangle
# (the slope between sizes, so the idle worker is left out): 303-324 B with the blob,
# 263-284 B above it, between 1M, 4M and 16M triangles in two runs
# (bench/bench_scale.py); the largest rounded up by ~12% (docs/farm.md, "Scene size").
# Before the builder, collapse and upload stopped holding their temporaries beside
# their results (issue 15, "Memory") it was 474-498 B (560).
WORKER_BYTES_PER_TRIANGLE = 320

# Names and paths.
MIN_PRIORITY, MAX_PRIORITY = 0, 100  # higher runs first
MAX_NAME_LENGTH = 64
MAX_NAME_BYTES = 255  # one path component, the usual filesystem limit (NAME_MAX)
MAX_PATH_BYTES = 4096  # a whole output path (PATH_MAX)


def check_scene_triangles(triangles: int, what: str) -> None:
    """A SceneError naming ``what`` (a file, a scene) when ``triangles`` is past
    :data:`MAX_SCENE_TRIANGLES`. Loaders call this as soon as a header tells the count,
    before the geometry is read."""
    from rayfarm.errors import SceneError

    if triangles > MAX_SCENE_TRIANGLES:
        raise SceneError(f"{what}: {triangles:,} triangles is over the {MAX_SCENE_TRIANGLES:,} "
                         "MAX_SCENE_TRIANGLES limit (32-bit node and triangle indices)")
