"""The one render pipeline, shared by ``render-still`` and the farm's workers.

``prepare_scene(device, meshes, bvh_for)`` uploads a scene's distinct
meshes with their bottom-level BVHs once (``bvh_for(mesh)`` is where they come
from: a plain build, or the worker's BVH cache). The :class:`PreparedScene` then
renders any tile of any frame of a :class:`~rayfarm.scene.instancing.SceneLayout`:

* single-level layouts (one untransformed or translated mesh): the mesh's
  translation is folded into the float64 camera offset, nothing is built per frame;
* two-level layouts: the frame's top level over its instances is built once per
  frame (camera-relative, :func:`rayfarm.bvh_cache.tlas.frame_instances`) and kept
  for the frame's other tiles; ``tlas_builds`` counts those builds.

``render_tiles`` renders a whole frame tile by tile into the supersampled image:
``render-still`` uses it, workers render one tile at a time with
:meth:`PreparedScene.render`; both end in the same kernel call.
"""

import threading
from collections import OrderedDict

import numpy as np

from rayfarm.bvh_cache.layouts import DEFAULT_LAYOUT
from rayfarm.bvh_cache.tlas import frame_instances
from rayfarm.errors import SceneError
from rayfarm.kernels import render
from rayfarm.tileformat import channels_for
from rayfarm.tiling import split_tiles

FRAMES_KEPT = 4  # top levels kept per prepared scene (tiles of a frame arrive together)


class PreparedScene:
    """A scene's bottom levels on a device; renders tiles of any frame of any layout over
    the same meshes (two jobs with the same meshes and other motion share one)."""

    def __init__(self, buffers, builder="sweep", bins=32, mesh_ids=None):
        self.buffers = buffers
        # layout mesh index -> index into buffers.slots (identity when every mesh is held)
        ids = range(len(buffers.slots)) if mesh_ids is None else mesh_ids
        self.slot_of = {int(m): i for i, m in enumerate(ids)}
        self.builder = builder
        self.bins = bins
        self.tlas_builds = 0
        self.tlas_build_seconds = 0.0
        self._frames = OrderedDict()
        self._lock = threading.Lock()

    def frame_setup(self, layout, frame: int, camera):
        """(FrameBuffers or None, translate or None) for ``frame`` of ``layout`` seen from
        ``camera``; top levels are kept per (placement, camera position), which is all
        a top level depends on."""
        placement = layout.placement(frame)
        if not layout.two_level:
            return None, placement.translate[0]
        key = (placement.digest, tuple(map(float, camera.position)))
        with self._lock:
            if key in self._frames:
                self._frames.move_to_end(key)
                return self._frames[key], None
            setup = frame_instances(self.buffers.slots, self._slots(placement.mesh), placement.linear,
                                    placement.translate, camera.position, self.builder, self.bins)
            buffers = render.upload_frame(self.buffers, setup)
            self.tlas_builds += 1
            self.tlas_build_seconds += setup.build_seconds
            self._frames[key] = buffers
            while len(self._frames) > FRAMES_KEPT:
                self._frames.popitem(last=False)
            return buffers, None

    def _slots(self, meshes) -> list:
        """Layout mesh indices as indices into the uploaded slots."""
        try:
            return [self.slot_of[int(m)] for m in meshes]
        except KeyError as exc:
            raise SceneError(f"mesh {exc.args[0]} of this frame is not in the prepared scene") from None

    def render(self, layout, camera, settings, tile, frame: int):
        """One supersampled tile of ``frame``: (float32 (h·k, w·k, C), TileStats), the
        channels of :func:`rayfarm.passes.channel_names` for ``settings``."""
        instances, translate = self.frame_setup(layout, frame, camera)
        return render.render_tile(self.buffers, camera, settings, tile, frame, instances=instances,
                                  translate=translate)

    def device_bytes(self) -> int:
        """Bytes on the device: bottom levels plus the kept top levels."""
        return self.buffers.device_bytes + sum(f.device_bytes for f in self._frames.values())


def prepare_scene(device_or_queue, meshes, bvh_for, builder="sweep", bins=32, mesh_ids=None,
                  bvh_layout=DEFAULT_LAYOUT) -> PreparedScene:
    """Upload ``meshes`` with ``bvh_for(mesh)`` bottom levels in ``bvh_layout`` (``seed`` or
    ``wide``). ``mesh_ids`` are their indices in the layout (default: all of the layout's
    meshes, in order)."""
    bvhs = [bvh_for(mesh) for mesh in meshes]
    buffers = render.upload_meshes(device_or_queue, meshes, bvhs, bvh_layout)
    return PreparedScene(buffers, builder, bins, mesh_ids)


def render_tiles(prepared: PreparedScene, layout, camera, settings, frame: int = 0):
    """Every tile of a frame assembled: (supersampled (H·k, W·k, C) image, TileStats list);
    the channels are :func:`rayfarm.passes.channel_names` of the settings (RGBA; the
    error estimate with an error target; the AOV passes). :func:`rayfarm.passes.downsample`
    takes it to output pixels."""
    k = settings.supersampling
    image = np.empty((settings.height * k, settings.width * k, channels_for(settings.target_error, settings.passes)),
                     dtype=np.float32)
    stats = []
    for tile in split_tiles(settings.width, settings.height, settings.tile):
        rgba, st = prepared.render(layout, camera, settings, tile, frame)
        image[tile.y0 * k:(tile.y0 + tile.h) * k, tile.x0 * k:(tile.x0 + tile.w) * k] = rgba
        stats.append(st)
    return image, stats
