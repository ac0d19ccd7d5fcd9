"""The real renderer a worker uses: mesh blobs -> bottom-level BVHs (cached) -> OpenCL -> tiles.

:class:`OpenCLRenderer` implements the renderer interface of
:mod:`rayfarm.worker.loop`. Each distinct mesh's bottom-level BVH comes from the
three-tier :class:`rayfarm.bvh_cache.cache.BVHCache` (worker memory, local disk,
Redis), keyed by the mesh's local triangles and the builder, so a mesh is built
once for the whole farm, whichever job, frame or instance uses it. The meshes'
device buffers are uploaded once per scene and kept by the worker; tiles go
through :class:`rayfarm.kernels.pipeline.PreparedScene`, the same code as
``render-still``.
"""

import logging
import time

from rayfarm.kernels.settings import RenderSettings
from rayfarm.scene.camera import Camera
from rayfarm.worker.loop import Prepared, job_bvh_layout

log = logging.getLogger("rayfarm.worker")


class OpenCLRenderer:
    """Renders tiles with :func:`rayfarm.kernels.render.render_tile` on one device."""

    def __init__(self, device=None, cache_dir=None, redis_client=None, shared_tier=True):
        from rayfarm.bvh_cache.cache import BVHCache
        from rayfarm.kernels import device as devmod

        self.device = devmod.get_device(device)
        self.queue = devmod.get_queue(self.device)
        self.cache = BVHCache(cache_dir=cache_dir, redis_client=redis_client, shared_tier=shared_tier)
        self._layouts = {}

    def prefetch_bvh(self, key: str):
        """Start reading BVH entry ``key`` from disk or Redis before :meth:`prepare` has the
        triangles: an :class:`~rayfarm.bvh_cache.cache.EarlyFetch` to pass to :meth:`prepare`
        as ``early``, or None when this worker's memory holds the key."""
        return self.cache.prefetch(key)

    def prepare(self, meta: dict, blobs: list, mesh_ids=None, early=None) -> Prepared:
        """Meshes from their verified blobs, each bottom level from the cache (or one build),
        uploaded once. The counters add up over the meshes; the affinity key is the
        largest mesh's (the build that matters). ``stages`` times the blob decode and
        check (verify), the BVH lookups (bvh: a build or a hit, ``bvh_source`` says which
        tier) and the upload; with an ``early`` read (:meth:`prefetch_bvh`) also that
        read's own seconds (``bvh_early``, on its thread, beside the decode: ``bvh`` is
        then what was left of the lookup)."""
        from rayfarm.kernels.pipeline import prepare_scene
        from rayfarm.scene.mesh import Mesh

        t0 = time.perf_counter()
        meshes = [Mesh.from_blob(b) for b in blobs]  # each verifies its hash: CacheIntegrityError
        stages = {"verify": time.perf_counter() - t0, "bvh": 0.0}
        builder, bins = meta["bvh"]["builder"], int(meta["bvh"]["bins"])
        counters, keys, tiers = {}, [], []

        def bvh_for(mesh):
            bvh, event = self.cache.get(mesh.local, builder, bins, early=early)
            stages["bvh"] += event.seconds
            tiers.append(event.tier)
            for name, value in event.counters().items():
                counters[name] = counters.get(name, 0) + value
            keys.append((len(mesh), event.key))
            return bvh

        bvhs = {id(mesh): bvh_for(mesh) for mesh in meshes}  # every lookup, then the upload
        if early is not None:
            early.close()  # before the upload: an entry nobody took is not held through it
            stages["bvh_early"] = early.seconds
        t1 = time.perf_counter()
        prepared = prepare_scene(self.queue, meshes, lambda mesh: bvhs[id(mesh)], builder, bins, mesh_ids,
                                 job_bvh_layout(meta))
        del bvhs
        stages["upload"] = time.perf_counter() - t1
        key = max(keys)[1] if keys else None
        return Prepared(prepared, key, counters, counters.get("build_seconds") or None, stages=stages,
                        bvh_source=",".join(sorted(set(tiers))) or None)

    def render(self, handle, meta: dict, frame: int, tile):
        """One supersampled tile of ``frame`` and its stats."""
        cam = meta["cameras"][str(frame)]
        camera = Camera(tuple(cam["position"]), tuple(cam["look_at"]), tuple(cam["up"]), float(cam["fov"]))
        settings = RenderSettings.from_dict(meta["settings"])
        layout = self._layout(meta)
        return handle.render(layout, camera, settings, tile, frame)

    def _layout(self, meta: dict):
        """The job's SceneLayout, decoded once per job."""
        from rayfarm.scene.instancing import SceneLayout

        cached = self._layouts.get(meta.get("id"))
        if cached is None:
            cached = SceneLayout.from_dict(meta["scene_layout"])
            self._layouts[meta.get("id")] = cached
            while len(self._layouts) > 16:
                self._layouts.pop(next(iter(self._layouts)))
        return cached

    def held_keys_by_tier(self) -> dict:
        """{"memory": [...], "disk": [...]}: BVH keys in this worker's cache tiers."""
        try:
            return {tier: list(keys) for tier, keys in self.cache.held_keys_by_tier().items()}
        except OSError as exc:  # a disk listing failure must not stop the heartbeat
            log.warning("cannot list held BVH keys: %s", exc)
            return {}

    def held_keys(self) -> list:
        """Every BVH key this worker holds (memory or disk), for affinity."""
        return sorted({k for keys in self.held_keys_by_tier().values() for k in keys})
