"""The real renderer a worker uses: scene blob -> BVH (cached) -> OpenCL buffers -> tiles.

:class:`OpenCLRenderer` implements the renderer interface of
:mod:`rayfarm.worker.loop`. The BVH comes from the three-tier
:class:`rayfarm.bvh_cache.cache.BVHCache` when that module is present, else it is
built here once per scene and kept for the worker's life.
"""

import logging
import time

from rayfarm.kernels.settings import RenderSettings
from rayfarm.scene.camera import Camera
from rayfarm.worker.loop import Prepared

log = logging.getLogger("rayfarm.worker")

# The BVH cache's event tiers, as counter names ("hits_memory", ...).
TIERS = ("memory", "disk", "redis")


def counters_from_event(event) -> dict:
    """builds / hits_<tier> / build_seconds / wait_seconds from a BVH cache event."""
    if event is None:
        return {}
    if hasattr(event, "counters"):
        return dict(event.counters())
    get = event.get if isinstance(event, dict) else (lambda name, default=None: getattr(event, name, default))
    tier = get("tier") or get("source")
    counters = {"builds": 0, "build_seconds": float(get("build_seconds", 0.0) or 0.0),
                "wait_seconds": float(get("wait_seconds", 0.0) or 0.0)}
    for name in TIERS:
        counters[f"hits_{name}"] = 1 if tier == name else 0
    if tier in ("build", "built", "miss") or get("built"):
        counters["builds"] = 1
    return counters


class OpenCLRenderer:
    """Renders tiles with :func:`rayfarm.kernels.render.render_tile` on one device."""

    def __init__(self, device=None, cache_dir=None, redis_client=None):
        from rayfarm.kernels import device as devmod

        self.device = devmod.get_device(device)
        self.queue = devmod.get_queue(self.device)
        self.cache_dir = cache_dir
        self.redis_client = redis_client
        self._cache = None
        self._cache_tried = False

    def bvh_cache(self):
        """The shared BVH cache if that part is installed, else None."""
        if not self._cache_tried:
            self._cache_tried = True
            try:
                from rayfarm.bvh_cache.cache import BVHCache
            except ImportError:
                log.info("rayfarm.bvh_cache.cache not available: building BVHs per worker")
            else:
                self._cache = BVHCache(cache_dir=self.cache_dir, redis=self.redis_client)
        return self._cache

    def prepare(self, meta: dict, blob: bytes) -> Prepared:
        """Mesh from its verified blob, BVH from the cache (or a build), uploaded once."""
        from rayfarm.kernels.render import upload_scene
        from rayfarm.scene.mesh import Mesh

        mesh = Mesh.from_blob(blob)  # verifies its own hash: CacheIntegrityError if corrupt
        builder, bins = meta["bvh"]["builder"], int(meta["bvh"]["bins"])
        cache = self.bvh_cache()
        if cache is not None:
            value, event = cache.get(mesh.triangles, builder, bins, upload=lambda bvh: upload_scene(self.queue, mesh, bvh))
            counters = counters_from_event(event)
            key = getattr(event, "key", None)
            return Prepared(value, key, counters, counters.get("build_seconds") or None)
        from rayfarm.bvh_cache.builders import build_bvh

        t0 = time.perf_counter()
        bvh = build_bvh(mesh.triangles, builder=builder, bins=bins)
        seconds = time.perf_counter() - t0
        handle = upload_scene(self.queue, mesh, bvh)
        counters = {"builds": 1, "build_seconds": seconds, "wait_seconds": 0.0}
        return Prepared(handle, f"local:{meta['bvh_field']}", counters, seconds)

    def render(self, handle, meta: dict, frame: int, tile):
        """One supersampled tile of ``frame`` and its stats."""
        from rayfarm.kernels.render import render_tile

        cam = meta["cameras"][str(frame)]
        camera = Camera(tuple(cam["position"]), tuple(cam["look_at"]), tuple(cam["up"]), float(cam["fov"]))
        settings = RenderSettings.from_dict(meta["settings"])
        return render_tile(handle, camera, settings, tile, frame=frame)

    def held_keys(self) -> list:
        """BVH keys in this worker's cache tiers (memory and disk)."""
        cache = self._cache
        if cache is None or not hasattr(cache, "held_keys"):
            return []
        try:
            return list(cache.held_keys())
        except Exception as exc:  # a listing failure must not stop the heartbeat
            log.warning("cannot list held BVH keys: %s", exc)
            return []
