"""The top level of a two-level scene: one frame's instances, camera-relative, and their BVH.

A frame places instances: (bottom-level mesh, float64 world affine ``[L | t]``,
``p_world = L p_object + t``). A mesh's bottom level lives in float32 *local*
coordinates, relative to its float64 ``centre``. For the kernels this module
folds both into one float64 affine per instance, **relative to the camera**::

    p_kernel = L p_local + (L centre + t - camera)

and only then rounds to float32. So the float32 numbers the kernels see are small
wherever the scene sits in the world: an object 1e7 from the origin next to the
camera is as exact as one at the origin (the precision tests render from inside
closed spheres at 1e7).

:func:`frame_instances` returns the frame's :class:`FrameInstances`: the top-level
nodes (the flat layout of :mod:`layout`, leaves are instances, built by the job's
SAH builder over the instances' world boxes) and the instance records in the top
level's leaf order (:func:`layout.pack_instances`). Static scenes keep their one
instance and bottom level; only the camera offset changes per frame.
"""

import time
from dataclasses import dataclass

import numpy as np

from rayfarm.bvh_cache import layout
from rayfarm.bvh_cache.builders import build_bvh_boxes
from rayfarm.bvh_cache.sah import tree_depth
from rayfarm.errors import SceneError

# Boxes are rounded outward to float32 and then padded by this share of their
# magnitude: the kernels transform rays with float32 inverses, a few ulps off the
# float64 transform the box was computed with.
BOX_PAD = 2.0**-20


@dataclass
class MeshSlot:
    """Where one bottom level sits in the concatenated device arrays, and its frame."""

    node_offset: int
    n_nodes: int
    tri_offset: int
    n_triangles: int
    local_lo: np.ndarray  # float32 (3,): the bottom level's root box, local coordinates
    local_hi: np.ndarray
    centre: np.ndarray  # float64 (3,)


@dataclass
class FrameInstances:
    """One frame's top level, ready to upload."""

    nodes: np.ndarray  # NODE_DTYPE, the top-level BVH
    packed: np.ndarray  # float32 (m, 7, 4), layout.pack_instances, in leaf order
    instance_of_slot: np.ndarray  # int64 (m,): leaf slot j holds instance instance_of_slot[j]
    affine: bool  # any instance with rotation or scale
    depth: int
    build_seconds: float

    @property
    def count(self) -> int:
        """Instances in the frame."""
        return len(self.instance_of_slot)


def kernel_affines(linear_world, translate_world, centres, camera_position) -> np.ndarray:
    """float64 (m, 3, 4) local-to-camera-relative affines (see the module doc)."""
    L = np.asarray(linear_world, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(translate_world, dtype=np.float64).reshape(-1, 3)
    c = np.asarray(centres, dtype=np.float64).reshape(-1, 3)
    cam = np.asarray(camera_position, dtype=np.float64).reshape(3)
    out = np.empty((len(L), 3, 4), dtype=np.float64)
    out[:, :, :3] = L
    out[:, :, 3] = np.einsum("mij,mj->mi", L, c) + t - cam
    return out


def invert_affines(affines) -> np.ndarray:
    """float64 (m, 3, 4) inverses of (m, 3, 4) affines; a singular one is a SceneError."""
    A = np.asarray(affines, dtype=np.float64)
    L = A[:, :, :3]
    det = np.linalg.det(L)
    if not np.all(np.isfinite(det)) or np.any(det == 0.0):
        raise SceneError("an instance transform is singular (a zero scale?)")
    inv = np.linalg.inv(L)
    out = np.empty_like(A)
    out[:, :, :3] = inv
    out[:, :, 3] = -np.einsum("mij,mj->mi", inv, A[:, :, 3])
    return out


def world_boxes(local_lo, local_hi, affines):
    """float32 (m, 3) lo/hi: the affine image of each local box, rounded outward and padded."""
    lo = np.asarray(local_lo, dtype=np.float64).reshape(-1, 3)
    hi = np.asarray(local_hi, dtype=np.float64).reshape(-1, 3)
    A = np.asarray(affines, dtype=np.float64)
    centre = (lo + hi) * 0.5
    half = (hi - lo) * 0.5
    mid = np.einsum("mij,mj->mi", A[:, :, :3], centre) + A[:, :, 3]
    ext = np.einsum("mij,mj->mi", np.abs(A[:, :, :3]), half)
    wlo, whi = mid - ext, mid + ext
    pad = BOX_PAD * (np.abs(wlo) + np.abs(whi) + (whi - wlo))
    lo32 = np.nextafter((wlo - pad).astype(np.float32), np.float32(-np.inf))
    hi32 = np.nextafter((whi + pad).astype(np.float32), np.float32(np.inf))
    return lo32, hi32


def is_affine(linear_world) -> bool:
    """Whether any instance's linear part is not exactly the identity."""
    L = np.asarray(linear_world, dtype=np.float64).reshape(-1, 3, 3)
    return bool(np.any(L != np.eye(3)))


def frame_instances(slots, mesh_of_instance, linear_world, translate_world, camera_position,
                    builder="sweep", bins=32) -> FrameInstances:
    """The frame's top level over instances ``i`` of ``slots[mesh_of_instance[i]]``."""
    start = time.perf_counter()
    mesh_of_instance = np.asarray(mesh_of_instance, dtype=np.int64).reshape(-1)
    if len(mesh_of_instance) == 0:
        raise SceneError("the frame has no instances to render")
    chosen = [slots[int(i)] for i in mesh_of_instance]
    centres = np.array([s.centre for s in chosen], dtype=np.float64)
    A = kernel_affines(linear_world, translate_world, centres, camera_position)
    inverse = invert_affines(A)
    lo, hi = world_boxes([s.local_lo for s in chosen], [s.local_hi for s in chosen], A)
    if not (np.isfinite(lo).all() and np.isfinite(hi).all()):
        raise SceneError("an instance's box overflows float32 relative to the camera")
    bvh = build_bvh_boxes(lo, hi, builder, bins)
    order = np.asarray(bvh.tri_order, dtype=np.int64)
    # the fourth word is the instance's index in the frame: the `instance` pass's id
    mesh_rows = np.array([[s.node_offset, s.n_nodes, s.tri_offset, i] for i, s in enumerate(chosen)],
                         dtype=np.uint32)
    packed = layout.pack_instances(inverse[order], A[order], mesh_rows[order])
    return FrameInstances(
        nodes=bvh.nodes,
        packed=packed,
        instance_of_slot=order,
        affine=is_affine(linear_world),
        depth=tree_depth(bvh.nodes),
        build_seconds=time.perf_counter() - start,
    )
