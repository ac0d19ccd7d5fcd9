"""Rendering one tile with OpenCL: scene upload, kernel specialisation, ray queries.

* :func:`upload_meshes` puts a scene's bottom levels (one flat BVH per distinct
  mesh, in the mesh's local frame), their leaf-ordered triangles and per-leaf
  albedo (one row when every leaf has the same, :func:`_one_albedo`) on the device
  once, concatenated; the farm reuses the
  :class:`SceneBuffers` for every tile. :func:`upload_scene` is the one-mesh,
  world-space form the tests and benchmarks use.
* :func:`upload_frame` puts one frame's top level and instances
  (:mod:`rayfarm.bvh_cache.tlas`) beside them, for two-level scenes.
* :func:`render_tile` renders a tile's (h·k)×(w·k) subpixels (the seed's
  "render too large, then shrink" layout) and returns float32 RGBA (then the
  error estimate and the AOV passes' channels, :mod:`rayfarm.passes`) and
  :class:`TileStats`. Without a frame's instances it walks mesh 0 alone, with the
  camera placed in that mesh's local frame in float64 (the single-level kernel).
* Kernels are specialised by one :class:`~rayfarm.kernels.features.KernelFeatures`
  value and built once per (device, source, options) by :func:`device.build_program`.
* :func:`closest_hit`, :func:`any_hit`, :func:`export_rays` and
  :func:`sample_directions` run the same device code on given rays, for the
  tests (against float64 references) and the benchmark (against Embree).
"""

import functools
import math
import pathlib
import threading
import time
from dataclasses import dataclass

import numpy as np

from rayfarm import passes as aov
from rayfarm.bvh_cache import layout, layouts
from rayfarm.bvh_cache.tlas import MeshSlot
from rayfarm.errors import JobSpecError, SceneError
from rayfarm.kernels import device as devmod
from rayfarm.kernels import adaptive, samplers, surface
from rayfarm.kernels.features import PACKET_RAYS, TRAVERSALS, KernelFeatures, stack_bucket

KERNEL_DIR = pathlib.Path(__file__).resolve().parent
KERNEL_FILES = ("intersect.cl", "wide.cl", "packets.cl", "samplers.cl", "instances.cl", "surface.cl", "render.cl")
BUILD_OPTIONS = ("-cl-std=CL1.2",)
# Work-items per group for the packet kernels (4 x 2 blocks of 4 x 4 subpixels):
# 8 per group measured fastest (Sibenik primary rays: 8 vs 32 per group, 11.0 vs 9.9
# Mrays/s per CPU second).
PACKET_LOCAL = (4, 2)
PACKET_GROUP = PACKET_LOCAL[0] * PACKET_LOCAL[1]  # the same for 1-D ray packets

NO_HIT = 0xFFFFFFFF

_kernels = {}
_program_kernels = {}  # (id of a program device.py keeps, kernel name) -> the kernel
_cell_buffers = {}
_dummy_buffers = {}
# A pyopencl Kernel holds its arguments: setting them and enqueueing must not
# interleave between threads that share the cached kernel objects.
_launch_lock = threading.Lock()


def _cl():
    """pyopencl, imported on first use so that importing this module stays cheap."""
    import pyopencl as cl

    return cl


@dataclass
class TileStats:
    """What one tile cost: rays traced by kind and wall seconds (enqueue to readback)."""

    primary_rays: int
    ao_rays: int
    seconds: float
    samples_per_hit: int  # AO samples per hit subpixel (per pass with an error target)
    passes_mean: float = None  # error target only: mean passes per output pixel

    @property
    def rays(self) -> int:
        """All rays traced."""
        return self.primary_rays + self.ao_rays

    def to_dict(self) -> dict:
        """JSON-safe dict."""
        return dict(self.__dict__)


@dataclass
class SceneBuffers:
    """A scene's bottom levels on one device: buffers uploaded once and the facts kernels need.

    Mesh ``m``'s nodes, triangles and albedo sit at ``slots[m]``'s offsets in the
    concatenated buffers; its leaf ``j`` is global leaf ``slots[m].tri_offset + j``.
    """

    device: object
    context: object
    queue: object
    nodes: object  # cl.Buffer of NODE_DTYPE (2 float4 per node), every bottom level
    triangles: object  # cl.Buffer of leaf-ordered packed triangles (3 float4 each)
    albedo: object  # cl.Buffer of float4 per global leaf (material Kd), or one float4 (one_albedo)
    n_nodes: int  # mesh 0's nodes: what the single-level kernel walks
    n_triangles: int  # all meshes
    stack_size: int  # traversal B's stack: the deepest bottom level's depth + 2, bucketed
    tri_order: np.ndarray  # global leaf g holds triangle tri_order[g] of its own mesh (one mesh: the BVH's own array)
    bounds: tuple  # (bmin, bmax) of mesh 0's root, local coordinates
    slots: list = None  # MeshSlot per mesh
    device_bytes: int = 0
    layout: str = "seed"  # what `nodes` holds (bvh_cache/layouts.py): seed nodes or wide rows
    surface: list = None  # cl.Buffers after albedo: UVs + texels + texture table, colours (surface.py)
    textured: bool = False  # the scene has UVs and textures: RF_TEXTURES
    coloured: bool = False  # the scene has vertex colours: RF_VERTEX_COLOURS
    one_albedo: bool = False  # every leaf has the Kd of albedo's one row (the kernels' albedo_step 0)

    @property
    def centre(self) -> np.ndarray:
        """Mesh 0's float64 centre: where the single-level kernel's local frame sits."""
        return self.slots[0].centre


@dataclass
class FrameBuffers:
    """One frame's top level and instances on the device (two-level scenes)."""

    tlas: object  # cl.Buffer of NODE_DTYPE
    instances: object  # cl.Buffer of layout.INSTANCE_FLOAT4S float4 per instance, leaf order
    n_tlas: int
    affine: bool
    tlas_stack_size: int
    instance_of_slot: np.ndarray
    device_bytes: int = 0


# ------------------------------------------------------------------ upload


def _resolve_queue(device_or_queue):
    """(device, context, queue) from a Device, a CommandQueue, a spec string or None."""
    cl = _cl()
    if isinstance(device_or_queue, cl.CommandQueue):
        return device_or_queue.device, device_or_queue.context, device_or_queue
    dev = device_or_queue if isinstance(device_or_queue, cl.Device) else devmod.get_device(device_or_queue)
    return dev, devmod.get_context(dev), devmod.get_queue(dev)


def _check_bvh(bvh, n_triangles: int) -> int:
    """Refuse a BVH that does not match the mesh or is not a sound flat tree; its depth.

    Every node is checked (:func:`rayfarm.bvh_cache.validate.check_bvh`), so nothing
    unchecked reaches the device: a wrong tree raises ``BVHStructureError`` (a
    :class:`~rayfarm.errors.CacheIntegrityError`) instead of reading out of bounds. A
    cache hit was checked when it was read, with its triangles: its record
    (:class:`~rayfarm.bvh_cache.validate.CheckedTree`) stands for that check when it
    covers the very arrays given here.
    """
    from rayfarm.bvh_cache.validate import checked_depth

    return checked_depth(bvh, n_triangles, what="BVH to upload")


def _leaf_albedo(mesh, tri_order: np.ndarray) -> np.ndarray:
    """float32 (n, 4) Kd per leaf-ordered triangle (w 1); white without materials.

    Written into an array on the host alignment, which :func:`_device_copies` can then
    use in place instead of copying: one fill when every triangle has the same row
    (:func:`_uniform_kd`), else whole (Kd, 1) rows gathered a chunk of leaves at a time
    (no leaf-ordered material index array beside it)."""
    out = layout.aligned_zeros((len(tri_order), 4), np.float32)
    row = _uniform_kd(mesh, len(tri_order))
    if row is not None:  # whole rows copied: ``out[...] = row`` loops over 4 floats at a time, 4x slower
        rows = np.tile(np.frombuffer(row, dtype=np.float32), (min(ALBEDO_CHUNK, len(tri_order)), 1))
        for s in range(0, len(tri_order), ALBEDO_CHUNK):
            chunk = out[s:s + ALBEDO_CHUNK]
            chunk[...] = rows[:len(chunk)]
        return out
    kd = np.ones((len(mesh.materials), 4), dtype=np.float32)
    kd[:, :3] = np.array([m.kd for m in mesh.materials], dtype=np.float32).reshape(-1, 3)
    index = np.asarray(mesh.material_index)
    for s in range(0, len(tri_order), ALBEDO_CHUNK):
        # -1 or an index past the materials: taken or refused as np.take does
        np.take(kd, np.take(index, tri_order[s:s + ALBEDO_CHUNK]), axis=0, out=out[s:s + ALBEDO_CHUNK])
    return out


ALBEDO_CHUNK = 1 << 16  # leaves whose material indices are gathered in one go (256 KB)


def _one_albedo(meshes, counts):
    """The float32 (1, 4) row (Kd, 1), on the host alignment, that every leaf of every
    mesh in ``meshes`` (of ``counts`` triangles) has, or None where leaves may differ.
    "Model only what a scene requires": a scene of one material (the common case) then uploads that row, not
    16 bytes a triangle (12 % of a wide scene's device memory), and the kernels read it
    for every hit (``albedo_step`` 0, :func:`surface_args`). One read of each mesh's
    material indices."""
    rows = {_uniform_kd(mesh, n) for mesh, n in zip(meshes, counts)}
    if len(rows) != 1 or None in rows:
        return None
    out = layout.aligned_zeros((1, 4), np.float32)
    out[0] = np.frombuffer(rows.pop(), dtype=np.float32)
    return out


def _uniform_kd(mesh, n: int):
    """The bytes of the (Kd, 1) float32 row every one of the ``n`` triangles of ``mesh``
    has (white without materials; Kd[0] when every index is 0, one read of the indices),
    or None where they may differ: bytes, so that two meshes compare bit for bit."""
    materials = getattr(mesh, "materials", None) or []
    if not materials:
        return np.ones(4, np.float32).tobytes()
    index = np.asarray(mesh.material_index)
    if len(index) != n or index.any():  # -1 or another material: the gather decides
        return None
    return np.array([*np.asarray(materials[0].kd, dtype=np.float32).reshape(3), 1.0], np.float32).tobytes()


def _leaf_order(bvh) -> np.ndarray:
    """The BVH's tri_order as a signed index array: the builders' int32 array itself (a
    copy to int64 was 8 B a triangle of fresh memory), any other integer type as int64."""
    order = np.asarray(bvh.tri_order)
    return order if order.dtype in (np.int32, np.int64) else order.astype(np.int64)


def upload_scene(device_or_queue, mesh, bvh, bvh_layout: str = "seed") -> SceneBuffers:
    """Upload one mesh in world coordinates (``mesh.triangles``) and a BVH built on them.

    The tests' and benchmarks' form: rays are given in world space. The farm uses
    :func:`upload_meshes`, whose meshes sit in their own local frames.
    """
    return _upload(device_or_queue, [mesh], [bvh], world=True, bvh_layout=bvh_layout)


def upload_meshes(device_or_queue, meshes, bvhs, bvh_layout: str = "seed") -> SceneBuffers:
    """Upload each distinct mesh's local triangles with its bottom-level BVH (built on
    ``mesh.local``), once, in ``bvh_layout``; instances of one mesh share its device copy."""
    return _upload(device_or_queue, meshes, bvhs, world=False, bvh_layout=bvh_layout)


def _upload(device_or_queue, meshes, bvhs, world: bool, bvh_layout: str = "seed") -> SceneBuffers:
    """Check, concatenate and upload bottom levels; the offsets go into MeshSlots."""
    cl = _cl()
    dev, ctx, queue = _resolve_queue(device_or_queue)
    if not meshes:
        raise SceneError("the scene has no meshes to render")
    if bvh_layout not in layouts.LAYOUT_NAMES:
        raise SceneError(f"unknown BVH layout {bvh_layout!r}; choose one of {', '.join(layouts.LAYOUT_NAMES)}")
    one_albedo = _one_albedo(meshes, [len(mesh.triangles if world else mesh.local) for mesh in meshes])
    nodes_all, tris_all, albedo_all, order_all, slots = [], [], [] if one_albedo is None else [one_albedo], [], []
    node_off = tri_off = stack_need = 0  # node_off counts pairs of float4 rows (one seed node)
    for mesh, bvh in zip(meshes, bvhs):
        coords = mesh.triangles if world else mesh.local
        triangles = np.asarray(coords, dtype=np.float32).reshape(-1, 3, 3)
        if len(triangles) == 0:
            raise SceneError("the scene has no triangles to render")
        bvh_depth = _check_bvh(bvh, len(triangles))
        nodes = np.ascontiguousarray(bvh.nodes)
        tri_order = _leaf_order(bvh)
        centre = np.zeros(3) if world else np.asarray(getattr(mesh, "centre", (0.0, 0.0, 0.0)), dtype=np.float64)
        packed = layout.pack_leaf_triangles(triangles, tri_order)  # the leaf order, gathered once
        tree = layouts.device_tree(bvh_layout, nodes, bvh_depth, packed.reshape(-1, 3, 4))
        slots.append(MeshSlot(node_off, tree.n_nodes, tri_off, len(triangles), nodes["bmin"][0].copy(),
                              nodes["bmax"][0].copy(), centre))
        nodes_all.append(tree.rows)
        tris_all.append(packed)
        del packed
        if one_albedo is None:
            albedo_all.append(_leaf_albedo(mesh, tri_order))
        order_all.append(tri_order)
        node_off += len(tree.rows)
        tri_off += len(triangles)
        stack_need = max(stack_need, tree.stack_need)
    paint = surface.pack_surfaces(meshes, order_all)
    host = [_joined(nodes_all), _joined(tris_all), _joined(albedo_all), *paint.arrays()]
    del nodes_all[:], tris_all[:], albedo_all[:]  # ``host`` holds the only references now
    n_nodes, stack = slots[0].n_nodes, stack_bucket(stack_need)
    device_bytes = sum(a.nbytes for a in host)
    bufs = _device_copies(cl, ctx, host, dev)
    first = slots[0]
    return SceneBuffers(
        device=dev,
        context=ctx,
        queue=queue,
        nodes=bufs[0],
        triangles=bufs[1],
        albedo=bufs[2],
        surface=bufs[3:],
        textured=paint.textured,
        coloured=paint.coloured,
        one_albedo=one_albedo is not None,
        n_nodes=n_nodes,
        n_triangles=tri_off,
        stack_size=stack,
        tri_order=_joined(order_all),
        bounds=(tuple(map(float, first.local_lo)), tuple(map(float, first.local_hi))),
        slots=slots,
        device_bytes=device_bytes,
        layout=bvh_layout,
    )


def _joined(arrays: list) -> np.ndarray:
    """The arrays end to end; one array as it is (a concatenate would copy it)."""
    return arrays[0] if len(arrays) == 1 else np.concatenate(arrays)


def _device_copies(cl, ctx, host: list, dev) -> list:
    """A read-only device buffer of each array in ``host``, emptying the list as it goes.

    A CPU device's memory is host memory (PoCL), so there a buffer uses an array itself
    (USE_HOST_PTR; pyopencl keeps the array alive with its buffer) instead of a copy
    beside it, when the array starts on the device's base address alignment (the
    kernels' vector loads need it: a BVH entry's arrays inside its bytes do not, and
    crash there). Any other array is copied and freed once copied. Either way the
    scene is held once (issue 15, "Memory")."""
    mf = cl.mem_flags
    bufs = []
    while host:
        array = host.pop(0)
        in_place = devmod.host_ptr_usable(dev, array)
        bufs.append(cl.Buffer(ctx, mf.READ_ONLY | (mf.USE_HOST_PTR if in_place else mf.COPY_HOST_PTR),
                              hostbuf=array))
        del array
    return bufs


def upload_frame(scene: SceneBuffers, frame_instances) -> FrameBuffers:
    """Upload one frame's :class:`~rayfarm.bvh_cache.tlas.FrameInstances` for ``scene``."""
    cl = _cl()
    flags = cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR
    nodes = np.ascontiguousarray(frame_instances.nodes)
    packed = np.ascontiguousarray(frame_instances.packed)
    return FrameBuffers(
        tlas=cl.Buffer(scene.context, flags, hostbuf=nodes),
        instances=cl.Buffer(scene.context, flags, hostbuf=packed),
        n_tlas=len(nodes),
        affine=bool(frame_instances.affine),
        tlas_stack_size=stack_bucket(frame_instances.depth),
        instance_of_slot=np.asarray(frame_instances.instance_of_slot),
        device_bytes=nodes.nbytes + packed.nbytes,
    )


# ----------------------------------------------------------------- programs


def _grey_albedo(settings):
    """The one grey value when the user set ``albedo``, else None (use materials)."""
    if settings.albedo in (None, "materials"):
        return None
    try:
        return float(settings.albedo)
    except (TypeError, ValueError):
        raise JobSpecError(f"albedo must be 'materials' or a number, got {settings.albedo!r}") from None


def kernel_source(features: KernelFeatures = None) -> str:
    """The full OpenCL source for one specialisation: layout and feature defines + the .cl files."""
    features = features or KernelFeatures()
    parts = [layouts.opencl_defines(), surface.opencl_defines(), samplers.opencl_defines(features.sampler), "\n".join(features.switches()) + "\n"]
    parts += [_kernel_file(name) for name in KERNEL_FILES]
    return "\n".join(parts)


@functools.lru_cache(maxsize=None)
def _kernel_file(name: str) -> str:
    """One .cl file's text, read once per process."""
    return (KERNEL_DIR / name).read_text()


def kernel_for(device, name: str, features: KernelFeatures):
    """The kernel ``name`` for a device and specialisation, built once and kept.

    Keyed by the features rather than the source text: assembling and hashing
    ~60 KB of source on every tile cost about 1 ms, a twentieth of a small frame.
    The .cl files are read once per process, so a kernel edit needs a new process.
    The key also holds the source function itself: measurement variants
    (bench/extremes/contact.py) swap ``kernel_source`` for an edited one and must not
    get the real kernel's build.
    """
    key = (device.int_ptr, name, features, kernel_source)
    found = _kernels.get(key)
    if found is None:
        program = devmod.build_program(device, kernel_source(features), BUILD_OPTIONS)
        # features that make the same source share one program: retrieve its kernel once
        kernel = _program_kernels.get((id(program), name))
        if kernel is None:
            kernel = _program_kernels[(id(program), name)] = getattr(program, name)
        found = _kernels[key] = (program, kernel)  # keep program alive with its kernel
    return found[1]


def scene_features(scene: SceneBuffers, frame=None, **chosen) -> KernelFeatures:
    """The features a scene (and a frame's instances, if two-level) needs, plus ``chosen``."""
    shape = dict(stack_size=scene.stack_size, layout=scene.layout)
    shape["packets"] = bool(chosen.pop("packets", False)) and scene.layout == "wide" and frame is None \
        and packets_supported(scene.device)
    if not chosen.get("grey"):  # a grey albedo overrides every surface colour
        shape.update(textures=scene.textured, vertex_colours=scene.coloured)
    if frame is not None:
        shape.update(two_level=True, affine=frame.affine, tlas_stack_size=frame.tlas_stack_size)
    return KernelFeatures(**{**chosen, **shape})


def settings_features(settings) -> dict:
    """The features render settings choose (sampler, traversal, radius, grey albedo)."""
    return dict(
        sampler=settings.sampler,
        traversal=settings.traversal,
        radius_finite=math.isfinite(settings.ao_radius),
        grey=_grey_albedo(settings) is not None,
        pixel_jitter=bool(settings.pixel_jitter),
        passes=tuple(settings.passes),
        packets=bool(settings.packets),
    )


def packets_supported(device) -> bool:
    """Whether render_tile and the ray queries may use packets on ``device``: a CPU whose
    compiler builds them right (:func:`rayfarm.kernels.device.packets_problem`)."""
    return not devmod.packets_problem(device)


def tile_launch(features: KernelFeatures, ws: int, hs: int):
    """render_tile's (global, local) sizes for a (ws x hs) subpixel tile: one work-item
    per subpixel, or with packets one per 4 x 4 block in groups of PACKET_LOCAL (PoCL's
    own group size for that kernel crashed its pthread device)."""
    if not features.packets:
        return (ws, hs), None
    lx, ly = PACKET_LOCAL
    bx, by = -(-ws // 4), -(-hs // 4)
    return (-(-bx // lx) * lx, -(-by // ly) * ly), PACKET_LOCAL


def ray_query(device, query: str, features: KernelFeatures, n: int):
    """(kernel, global size, local size) of ray query ``query`` ("closest_hit" or
    "any_hit") over n rays: ``<query>_rays``, one ray per work-item, or with packets
    ``<query>_packets``, 16 rays per work-item in groups of PACKET_GROUP."""
    if not features.packets:
        return kernel_for(device, f"{query}_rays", features), (n,), None
    items = -(-n // PACKET_RAYS)
    size = (max(1, -(-items // PACKET_GROUP)) * PACKET_GROUP,)
    return kernel_for(device, f"{query}_packets", features), size, (PACKET_GROUP,)


def _dummy(context):
    """A small read-only buffer standing in for the top level of a single-level scene."""
    cl = _cl()
    key = context.int_ptr
    if key not in _dummy_buffers:
        zeros = np.zeros((layout.INSTANCE_FLOAT4S, 4), dtype=np.float32)
        _dummy_buffers[key] = cl.Buffer(context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=zeros)
    return _dummy_buffers[key]


def scene_args(scene: SceneBuffers, frame=None) -> list:
    """The RF_SCENE_PARAMS arguments every kernel starts with."""
    if frame is None:
        dummy = _dummy(scene.context)
        return [scene.nodes, scene.triangles, np.uint32(scene.n_nodes), dummy, dummy, np.uint32(0)]
    return [scene.nodes, scene.triangles, np.uint32(scene.n_nodes), frame.tlas, frame.instances,
            np.uint32(frame.n_tlas)]


def surface_args(scene: SceneBuffers, grey: bool) -> list:
    """The RF_SURFACE_PARAMS arguments: albedo and its step (0: the one row every leaf
    has), then the surface buffers the features (:func:`scene_features`) compile in;
    none of them with a grey albedo."""
    return [scene.albedo, np.uint32(0 if scene.one_albedo else 1)] + ([] if grey else list(scene.surface or []))


def _cells_buffer(context, sampler: str, samples: int):
    """The sampler's ring cell table on the device (a dummy for other samplers)."""
    cl = _cl()
    key = (context.int_ptr, samplers.get_sampler(sampler).name, int(samples))
    if key not in _cell_buffers:
        table = samplers.cell_table(sampler, samples)
        _cell_buffers[key] = cl.Buffer(context, cl.mem_flags.READ_ONLY | cl.mem_flags.COPY_HOST_PTR, hostbuf=table)
    return _cell_buffers[key]


# -------------------------------------------------------------------- tiles


def camera_vectors(camera, width: int, height: int, origin=None):
    """float32 (o, f, r·tan·W/H, u·tan) as float4s for the kernels.

    ``origin`` is the camera position in the kernel's frame, computed by the caller
    in float64 (default: the world position).
    """
    f, r, u = camera.basis()
    h = math.tan(math.radians(camera.fov) / 2.0)
    o = np.asarray(camera.position if origin is None else origin, dtype=np.float64)
    vecs = [o, f, r * h * (width / height), u * h]
    return [np.array([*v, 0.0], dtype=np.float32) for v in vecs]


def kernel_origin(scene: SceneBuffers, camera, frame=None, translate=None):
    """The camera position in the kernel's frame, in float64.

    Two-level: world space is camera-relative, so the camera sits at 0. Single-level:
    the frame is mesh 0's local one, placed at ``centre + translate`` in the world.
    """
    if frame is not None:
        return np.zeros(3)
    offset = scene.centre if translate is None else scene.centre + np.asarray(translate, dtype=np.float64)
    return np.asarray(camera.position, dtype=np.float64) - offset


def aov_origin(scene: SceneBuffers, camera, frame=None, translate=None) -> np.ndarray:
    """float32 float4: the world position of the kernel frame's origin (camera minus its
    kernel-frame position, in float64), which the ``position`` pass adds to hit points."""
    world = np.asarray(camera.position, dtype=np.float64) - kernel_origin(scene, camera, frame, translate)
    return np.array([*world, 0.0], dtype=np.float32)


def background_colour(settings) -> np.ndarray:
    """float32 float4: the background RGB and, in w, the alpha of a miss."""
    return np.array([*map(float, settings.background), float(settings.background_alpha)], dtype=np.float32)


def _aov_buffers(scene: SceneBuffers, camera, settings, subpixels: int, frame=None, translate=None):
    """(host array (subpixels, F), its device buffer, kernel arguments) for the settings'
    AOV passes; (None, None, []) without passes (the kernels then take no AOV arguments)."""
    floats = aov.aov_floats(settings.passes)
    if not floats:
        return None, None, []
    host = np.empty((subpixels, floats), dtype=np.float32)
    buf = _cl().Buffer(scene.context, _cl().mem_flags.WRITE_ONLY, host.nbytes)
    return host, buf, [buf, aov_origin(scene, camera, frame, translate)]


def check_settings(settings):
    """Raise :class:`JobSpecError` listing every bad render setting."""
    problems = []
    for name in ("width", "height", "supersampling", "samples"):
        value = getattr(settings, name)
        if not isinstance(value, (int, np.integer)) or value < 1:
            problems.append(f"{name} must be a positive integer, got {value!r}")
    if settings.sampler not in samplers.SAMPLERS:
        problems.append(f"unknown sampler {settings.sampler!r}; choose one of {', '.join(samplers.SAMPLERS)}")
    if settings.traversal not in TRAVERSALS:
        problems.append(f"unknown traversal {settings.traversal!r}; choose one of {', '.join(TRAVERSALS)}")
    radius = settings.ao_radius
    if not isinstance(radius, (int, float)) or math.isnan(radius) or radius <= 0:
        problems.append(f"ao_radius must be > 0 (or inf), got {radius!r}")
    if len(tuple(settings.background)) != 3:
        problems.append(f"background must be 3 numbers, got {settings.background!r}")
    if not 0.0 <= settings.background_alpha <= 1.0:
        problems.append(f"background_alpha must be in [0, 1], got {settings.background_alpha!r}")
    problems += [f"unknown pass {name!r}; the passes are {', '.join(aov.PASS_NAMES)}"
                 for name in aov.unknown(settings.passes)]
    if problems:
        raise JobSpecError(problems, source="render settings")
    _grey_albedo(settings)


def _check_tile(settings, tile):
    """A tile must be non-empty and inside the frame."""
    if tile.w < 1 or tile.h < 1 or tile.x0 < 0 or tile.y0 < 0:
        raise JobSpecError(f"tile {tile} is empty or has a negative origin")
    if tile.x0 + tile.w > settings.width or tile.y0 + tile.h > settings.height:
        raise JobSpecError(f"tile {tile} lies outside the {settings.width}x{settings.height} frame")


def _frame_args(scene, camera, settings, tile, frame, origin):
    """The camera/tile/sampling arguments render_tile and export_rays share."""
    k = settings.supersampling
    cam = camera_vectors(camera, settings.width, settings.height, origin)
    n = np.uint32
    return [
        _cells_buffer(scene.context, settings.sampler, settings.samples),
        n(samplers.samples_used(settings.sampler, settings.samples)),
        *cam,
        n(tile.x0 * k), n(tile.y0 * k), n(tile.w * k), n(tile.h * k),
        n(settings.width * k), n(settings.height * k), n(k),
        n(settings.seed % 2**32), n(frame % 2**32),
        np.float32(settings.ao_radius if math.isfinite(settings.ao_radius) else 0.0),
    ]


def render_tile(scene: SceneBuffers, camera, settings, tile, frame: int = 0, instances: FrameBuffers = None,
                translate=None):
    """Render one tile: float32 (h·k, w·k, C) subpixels and :class:`TileStats`; the
    channels are :func:`rayfarm.passes.channel_names` of the settings.

    Alpha is 1 where the primary ray hits and ``settings.background_alpha`` where it
    misses. With ``settings.target_error`` the tile is rendered in passes to that error
    (:mod:`rayfarm.kernels.adaptive`) and carries a fifth channel, each pixel's
    standard error estimate. The AOV passes of ``settings.passes`` follow.

    ``instances``: the frame's top level (two-level); without it mesh 0 is rendered
    alone, translated by ``translate`` (world units, default none).
    Subpixel values depend only on (scene, camera, settings, frame, subpixel
    position): the same pixel is bit-identical whichever tile renders it.
    """
    cl = _cl()
    check_settings(settings)
    _check_tile(settings, tile)
    if settings.target_error > 0:
        return _render_to_error(scene, camera, settings, tile, frame, instances, translate)
    k = settings.supersampling
    ws, hs = tile.w * k, tile.h * k
    start = time.perf_counter()
    features = scene_features(scene, instances, **settings_features(settings))
    kernel = kernel_for(scene.device, "render_tile", features)
    rgba = np.empty((hs, ws, 4), dtype=np.float32)
    hits = np.empty((hs, ws), dtype=np.uint8)
    out_buf = cl.Buffer(scene.context, cl.mem_flags.WRITE_ONLY, rgba.nbytes)
    hit_buf = cl.Buffer(scene.context, cl.mem_flags.WRITE_ONLY, hits.nbytes)
    grey = _grey_albedo(settings)
    aovs, aov_buf, aov_args = _aov_buffers(scene, camera, settings, ws * hs, instances, translate)
    args = scene_args(scene, instances) + surface_args(scene, grey is not None)
    args += _frame_args(scene, camera, settings, tile, frame, kernel_origin(scene, camera, instances, translate))
    args += [np.float32(1.0 if grey is None else grey), background_colour(settings), out_buf, hit_buf, *aov_args]
    with _launch_lock:
        kernel(scene.queue, *tile_launch(features, ws, hs), *args)
    cl.enqueue_copy(scene.queue, rgba, out_buf)
    cl.enqueue_copy(scene.queue, hits, hit_buf)
    if aovs is not None:
        cl.enqueue_copy(scene.queue, aovs, aov_buf)
    scene.queue.finish()
    if aovs is not None:
        rgba = np.concatenate([rgba, aovs.reshape(hs, ws, -1)], axis=2)
    used = samplers.samples_used(settings.sampler, settings.samples)
    stats = TileStats(
        primary_rays=ws * hs,
        ao_rays=int(np.count_nonzero(hits)) * used,
        seconds=time.perf_counter() - start,
        samples_per_hit=used,
    )
    return rgba, stats


def _render_to_error(scene, camera, settings, tile, frame, instances, translate):
    """render_tile with a target: ``ao_pass`` after ``ao_pass`` until every pixel of the
    tile is done (adaptive.PixelPasses); the primary hits come from ``primary_pass``,
    once, or every pass with pixel jitter. float32 (h·k, w·k, 5 + AOV channels) and
    TileStats. The surface passes are pass 0's primary hit; ``ao`` is each subpixel's
    mean AO over its passes."""
    cl = _cl()
    k = settings.supersampling
    ws, hs = tile.w * k, tile.h * k
    start = time.perf_counter()
    features = scene_features(scene, instances, **settings_features(settings))
    primary_kernel = kernel_for(scene.device, "primary_pass", features)
    ao_kernel = kernel_for(scene.device, "ao_pass", features)
    used = samplers.samples_used(settings.sampler, settings.samples)
    passes = adaptive.PixelPasses(tile.h, tile.w, k, settings.target_error,
                                  adaptive.max_passes(used, settings.max_samples), used)
    mf = cl.mem_flags
    subpixels = ws * hs
    origins, normals, colours = (cl.Buffer(scene.context, mf.READ_WRITE, subpixels * 16) for _ in range(3))
    out_buf = cl.Buffer(scene.context, mf.WRITE_ONLY, subpixels * 16 * adaptive.BLOCKS)
    items_buf = cl.Buffer(scene.context, mf.READ_ONLY, subpixels * 4)
    hit_w = np.empty((subpixels, 4), dtype=np.float32)
    grey = _grey_albedo(settings)
    aovs, aov_buf, aov_args = _aov_buffers(scene, camera, settings, subpixels, instances, translate)
    cam = camera_vectors(camera, settings.width, settings.height, kernel_origin(scene, camera, instances, translate))
    n = np.uint32
    where = [n(tile.x0 * k), n(tile.y0 * k), n(ws)]
    keys = [n(settings.seed % 2**32), n(frame % 2**32)]
    radius = np.float32(settings.ao_radius if math.isfinite(settings.ao_radius) else 0.0)
    head = scene_args(scene, instances)
    primary_args = head + [*surface_args(scene, grey is not None), *cam, *where, n(settings.width * k), n(settings.height * k), n(k), *keys,
                           np.float32(1.0 if grey is None else grey), background_colour(settings)]
    ao_args = head + [_cells_buffer(scene.context, settings.sampler, settings.samples), n(used), *where, n(k), *keys,
                      radius]
    # One launch per round of BLOCKS passes (the active set changes only between rounds);
    # with pixel jitter every pass has its own primary rays, so one launch per pass.
    batch = 1 if settings.pixel_jitter else adaptive.BLOCKS
    primary = ao = 0
    for start_pass in range(0, passes.limit, batch):
        if passes.active.size == 0:
            break
        items = passes.items()
        cl.enqueue_copy(scene.queue, items_buf, items)
        count, first = len(items), n(start_pass * used)
        out = np.empty((count, batch, 4), dtype=np.float32)
        retrace = start_pass == 0 or settings.pixel_jitter
        with _launch_lock:
            if retrace:
                primary_kernel(scene.queue, (count,), None, *primary_args, first, items_buf, n(count), origins,
                               normals, colours, *aov_args)
            ao_kernel(scene.queue, (count,), None, *ao_args, first, n(batch), items_buf, n(count), origins,
                      normals, colours, out_buf)
        if retrace:
            cl.enqueue_copy(scene.queue, hit_w, origins)
            primary += count
        if start_pass == 0 and aovs is not None:
            cl.enqueue_copy(scene.queue, aovs, aov_buf)  # every subpixel is active in pass 0
        cl.enqueue_copy(scene.queue, out, out_buf)
        scene.queue.finish()
        hit = hit_w[items, 3] > 0
        ao += int(np.count_nonzero(hit)) * used * batch
        alpha = np.where(hit, 1.0, float(settings.background_alpha))
        for p in range(batch):
            passes.add(start_pass + p, out[:, p], alpha)
    stats = TileStats(primary_rays=primary, ao_rays=ao, seconds=time.perf_counter() - start,
                      samples_per_hit=used, passes_mean=float(passes.n.mean()))
    if aovs is None:
        return passes.image(), stats
    if "ao" in settings.passes:
        aovs[:, aov.aov_offsets(settings.passes)["ao"]] = passes.ao_means()
    return np.concatenate([passes.image(), aovs.reshape(hs, ws, -1)], axis=2), stats


# --------------------------------------------------------------- ray queries


def _float4(a, w=0.0):
    """(n, 3) or (n, 4) → contiguous float32 (n, 4); w fills a missing 4th column."""
    a = np.asarray(a, dtype=np.float32)
    if a.shape[-1] == 4:
        return np.ascontiguousarray(a)
    out = np.empty((len(a), 4), dtype=np.float32)
    out[:, :3] = a
    out[:, 3] = w
    return out


def closest_hit(scene: SceneBuffers, origins, dirs, traversal="ordered", instances: FrameBuffers = None,
                with_instance=False, packets=False):
    """Closest hits: (t float32, leaf uint32, input triangle int64 or -1) per ray.

    Rays are in the kernel's frame (world for :func:`upload_scene`; camera-relative
    with ``instances``). ``with_instance`` adds the instance index (-1 on a miss).
    ``packets``: trace rays 16 g .. 16 g + 15 as one packet (kernels/packets.cl) where
    the kernels can (a wide single-level scene on a CPU), else one by one.
    """
    cl = _cl()
    o, d = _float4(origins), _float4(dirs)
    n = len(o)
    t = np.empty(n, dtype=np.float32)
    leaf = np.empty(n, dtype=np.uint32)
    mf = cl.mem_flags
    o_buf = cl.Buffer(scene.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=o)
    d_buf = cl.Buffer(scene.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=d)
    t_buf = cl.Buffer(scene.context, mf.WRITE_ONLY, max(t.nbytes, 4))
    l_buf = cl.Buffer(scene.context, mf.WRITE_ONLY, max(leaf.nbytes, 4))
    slot = np.empty(n, dtype=np.uint32)
    s_buf = cl.Buffer(scene.context, mf.WRITE_ONLY, max(slot.nbytes, 4))
    features = scene_features(scene, instances, traversal=traversal, packets=packets)
    kernel, size, local = ray_query(scene.device, "closest_hit", features, n)
    with _launch_lock:
        kernel(scene.queue, size, local, *scene_args(scene, instances), o_buf, d_buf, np.uint32(n), t_buf, l_buf,
               s_buf)
    cl.enqueue_copy(scene.queue, t, t_buf)
    cl.enqueue_copy(scene.queue, leaf, l_buf)
    cl.enqueue_copy(scene.queue, slot, s_buf)
    scene.queue.finish()
    tri = np.where(leaf == NO_HIT, np.int64(-1), scene.tri_order[np.minimum(leaf, scene.n_triangles - 1)])
    if not with_instance:
        return t, leaf, tri
    if instances is None:
        inst = np.where(leaf == NO_HIT, -1, 0)
    else:
        inst = np.where(leaf == NO_HIT, -1, instances.instance_of_slot[np.minimum(slot, len(instances.instance_of_slot) - 1)])
    return t, leaf, tri, inst


def any_hit(scene: SceneBuffers, origins, dirs, tmax=np.inf, traversal="skip", instances: FrameBuffers = None,
            packets=False):
    """Any hit in (0, tmax]: bool per ray, by traversal A (``skip``, the renderer's) or B.

    ``origins`` given as (n, 4) carry tmax in w. ``packets``: rays 16 g .. 16 g + 15 as
    one packet where the kernels can (see :func:`closest_hit`).
    """
    cl = _cl()
    o = _float4(origins)
    if np.asarray(origins).shape[-1] == 3:
        o[:, 3] = np.broadcast_to(np.asarray(tmax, dtype=np.float32), (len(o),))
    d = _float4(dirs)
    n = len(o)
    hit = np.empty(n, dtype=np.uint8)
    mf = cl.mem_flags
    o_buf = cl.Buffer(scene.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=o)
    d_buf = cl.Buffer(scene.context, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=d)
    h_buf = cl.Buffer(scene.context, mf.WRITE_ONLY, max(hit.nbytes, 4))
    features = scene_features(scene, instances, any_traversal=traversal, packets=packets)
    kernel, size, local = ray_query(scene.device, "any_hit", features, n)
    with _launch_lock:
        kernel(scene.queue, size, local, *scene_args(scene, instances), o_buf, d_buf, np.uint32(n), h_buf)
    cl.enqueue_copy(scene.queue, hit, h_buf)
    scene.queue.finish()
    return hit.astype(bool)


def export_rays(scene: SceneBuffers, camera, settings, tile, frame: int = 0, instances: FrameBuffers = None,
                translate=None):
    """The exact rays render_tile traces for a tile, in the kernel's frame.

    Returns dict: ``primary_origin`` (3,), ``primary_dir`` (m, 3), ``ao_origin``
    (q, 3), ``ao_dir`` (q, 3), ``ao_tmax`` (q,) for the subpixels that hit.
    """
    cl = _cl()
    check_settings(settings)
    _check_tile(settings, tile)
    k = settings.supersampling
    ws, hs = tile.w * k, tile.h * k
    used = samplers.samples_used(settings.sampler, settings.samples)
    prim = np.empty((ws * hs, 4), dtype=np.float32)
    ao_o = np.empty((ws * hs * used, 4), dtype=np.float32)
    ao_d = np.empty((ws * hs * used, 4), dtype=np.float32)
    mf = cl.mem_flags
    bufs = [cl.Buffer(scene.context, mf.WRITE_ONLY, a.nbytes) for a in (prim, ao_o, ao_d)]
    chosen = settings_features(settings)
    chosen.pop("grey")
    chosen.pop("passes")  # export_rays writes no passes
    chosen.pop("packets")  # nor traces packets
    kernel = kernel_for(scene.device, "export_rays", scene_features(scene, instances, **chosen))
    origin = kernel_origin(scene, camera, instances, translate)
    args = scene_args(scene, instances) + _frame_args(scene, camera, settings, tile, frame, origin) + bufs
    with _launch_lock:
        kernel(scene.queue, (ws, hs), None, *args)
    for host, buf in zip((prim, ao_o, ao_d), bufs):
        cl.enqueue_copy(scene.queue, host, buf)
    scene.queue.finish()
    keep = ao_o[:, 3] >= 0
    return {
        "primary_origin": np.asarray(origin, dtype=np.float32),
        "primary_dir": prim[:, :3].copy(),
        "ao_origin": ao_o[keep, :3].copy(),
        "ao_dir": ao_d[keep, :3].copy(),
        "ao_tmax": ao_o[keep, 3].copy(),
    }


def sample_directions(scene_or_device, sampler: str, samples: int, normals, keys):
    """Device sampler output: world (dir, weight) float32 (items, n_used, 4)."""
    cl = _cl()
    if isinstance(scene_or_device, SceneBuffers):
        dev, ctx, queue = scene_or_device.device, scene_or_device.context, scene_or_device.queue
    else:
        dev, ctx, queue = _resolve_queue(scene_or_device)
    normals = _float4(normals)
    keys = np.ascontiguousarray(keys, dtype=np.uint32)
    used = samplers.samples_used(sampler, samples)
    out = np.empty((len(normals), used, 4), dtype=np.float32)
    mf = cl.mem_flags
    n_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=normals)
    k_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=keys)
    o_buf = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
    kernel = kernel_for(dev, "sample_dirs", KernelFeatures(sampler=sampler))
    cells = _cells_buffer(ctx, sampler, samples)
    with _launch_lock:
        kernel(queue, (len(normals),), None, n_buf, k_buf, np.uint32(len(normals)), cells, np.uint32(used), o_buf)
    cl.enqueue_copy(queue, out, o_buf)
    queue.finish()
    return out


def device_pixel_keys(device_spec, rows):
    """Device rf_pixel_key for (n, 5) uint32 rows (seed, frame, px, py, sub)."""
    cl = _cl()
    dev, ctx, queue = _resolve_queue(device_spec)
    rows = np.ascontiguousarray(rows, dtype=np.uint32)
    out = np.empty(len(rows), dtype=np.uint32)
    mf = cl.mem_flags
    r_buf = cl.Buffer(ctx, mf.READ_ONLY | mf.COPY_HOST_PTR, hostbuf=rows)
    o_buf = cl.Buffer(ctx, mf.WRITE_ONLY, out.nbytes)
    kernel = kernel_for(dev, "pixel_keys", KernelFeatures())
    with _launch_lock:
        kernel(queue, (len(rows),), None, r_buf, np.uint32(len(rows)), o_buf)
    cl.enqueue_copy(queue, out, o_buf)
    queue.finish()
    return out
