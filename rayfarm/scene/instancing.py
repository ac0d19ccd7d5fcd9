"""From a validated job to what the farm renders: distinct meshes and each frame's placements.

``load_scene(job) -> (meshes, SceneLayout)``. Every mesh file (or the static
scene's list of files) is loaded once and meshes are deduplicated by content, so
several objects naming the same mesh, or a sequence repeating a file, share one
bottom-level BVH and one device copy (instancing).

A :class:`SceneLayout` is plain JSON data in the job's metadata: the content
hashes of the distinct meshes, the distinct *placements* (which meshes, with which
float64 object-to-world affines) and which placement each frame uses. A static
scene has one placement for every frame. Workers compute nothing from the
animation curves: every worker reads the same float64 numbers, so tiles stay
bit-identical across workers and hosts.

The layout also decides what the kernels must model: the single-level kernel
when every frame shows one instance of one mesh, at most translated (a static
mesh, or a lone object that only moves), with the translation folded into the
camera offset; else ``two_level``; ``affine`` when any instance is rotated or scaled.
"""

import hashlib
from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from rayfarm.errors import SceneError

IDENTITY_AFFINE = np.hstack([np.eye(3), np.zeros((3, 1))])


@dataclass(frozen=True)
class Placement:
    """One frame's instances: mesh index per instance and float64 (m, 3, 4) affines."""

    mesh: tuple
    affine: np.ndarray

    def to_dict(self) -> dict:
        """JSON-safe: floats round-trip exactly through JSON's repr."""
        return {"mesh": [int(i) for i in self.mesh], "affine": [[float(x) for x in a.reshape(12)] for a in self.affine]}

    @classmethod
    def from_dict(cls, d: dict) -> "Placement":
        """Inverse of :meth:`to_dict`."""
        affine = np.asarray(d["affine"], dtype=np.float64).reshape(-1, 3, 4)
        return cls(tuple(int(i) for i in d["mesh"]), affine)

    @cached_property
    def digest(self) -> str:
        """sha256 of the mesh indices and the affines' bytes: equal digests, equal placements."""
        h = hashlib.sha256(repr(self.mesh).encode())
        h.update(np.ascontiguousarray(self.affine, dtype="<f8").tobytes())
        return h.hexdigest()

    def same_as(self, other: "Placement") -> bool:
        """Equal meshes and bit-equal affines."""
        return self.mesh == other.mesh and np.array_equal(self.affine, other.affine)

    @property
    def linear(self) -> np.ndarray:
        """(m, 3, 3) linear parts."""
        return self.affine[:, :, :3]

    @property
    def translate(self) -> np.ndarray:
        """(m, 3) translations."""
        return self.affine[:, :, 3]


@dataclass
class SceneLayout:
    """Distinct meshes (by content hash), distinct placements, and each frame's placement."""

    meshes: list
    placements: list
    frame_placement: dict  # frame (int) -> index into placements
    two_level: bool = False
    affine: bool = False
    mesh_triangles: list = field(default_factory=list)  # triangles per mesh, for estimates

    def meshes_for(self, frame: int) -> tuple:
        """The sorted distinct mesh indices ``frame`` uses."""
        return tuple(sorted(set(self.placement(frame).mesh)))

    @property
    def per_frame_meshes(self) -> bool:
        """Whether frames use different sets of meshes (a mesh sequence): workers then
        upload each frame's set, not every mesh of the job at once."""
        return len({tuple(sorted(set(p.mesh))) for p in self.placements}) > 1

    def placement(self, frame: int) -> Placement:
        """The placement of ``frame``; a frame outside the job is an error."""
        try:
            return self.placements[self.frame_placement[int(frame)]]
        except KeyError:
            raise SceneError(f"frame {frame} is not part of this job's scene layout") from None

    def to_dict(self) -> dict:
        """JSON-safe dict for the job metadata."""
        return {
            "meshes": list(self.meshes),
            "placements": [p.to_dict() for p in self.placements],
            "frames": {str(f): i for f, i in self.frame_placement.items()},
            "two_level": bool(self.two_level),
            "affine": bool(self.affine),
            "mesh_triangles": [int(n) for n in self.mesh_triangles],
        }

    @classmethod
    def from_dict(cls, d: dict) -> "SceneLayout":
        """Inverse of :meth:`to_dict`."""
        return cls(
            meshes=list(d["meshes"]),
            placements=[Placement.from_dict(p) for p in d["placements"]],
            frame_placement={int(f): int(i) for f, i in d["frames"].items()},
            two_level=bool(d["two_level"]),
            affine=bool(d["affine"]),
            mesh_triangles=list(d.get("mesh_triangles", [])),
        )

    @classmethod
    def single(cls, mesh_hash: str, frames=(0,), n_triangles: int = 0) -> "SceneLayout":
        """One static mesh, untransformed, on every frame: the single-level scene."""
        placement = Placement((0,), IDENTITY_AFFINE[None].copy())
        return cls([mesh_hash], [placement], {int(f): 0 for f in frames}, False, False, [n_triangles])


def needs_two_level(placements) -> bool:
    """Anything but one instance of one mesh, translated only, on every frame."""
    meshes = {p.mesh for p in placements}
    if len(meshes) != 1 or len(next(iter(meshes))) != 1:
        return True
    return any(not np.array_equal(p.linear[0], np.eye(3)) for p in placements)


def layout_for(mesh_hashes: list, frame_instances: dict, mesh_triangles=(), force_two_level=False) -> SceneLayout:
    """The layout of ``frame_instances``: frame -> [(mesh index, (3, 4) affine)]."""
    placements, frame_placement = [], {}
    for frame in sorted(frame_instances):
        items = frame_instances[frame]
        if not items:
            raise SceneError(f"frame {frame} has no objects to render")
        placement = Placement(tuple(i for i, _ in items), np.stack([np.asarray(a, dtype=np.float64) for _, a in items]))
        for index, known in enumerate(placements):
            if known.same_as(placement):
                break
        else:
            index = len(placements)
            placements.append(placement)
        frame_placement[int(frame)] = index
    two_level = force_two_level or needs_two_level(placements)
    affine = two_level and any(np.any(p.linear != np.eye(3)) for p in placements)
    return SceneLayout(list(mesh_hashes), placements, frame_placement, two_level, affine, list(mesh_triangles))


def load_scene(job, force_two_level=False, strict=False):
    """``(meshes, layout)`` for a validated job: each distinct file set loaded once, meshes
    deduplicated by content hash; SceneError (naming the file) on any bad mesh, and with
    ``strict`` (or the job's ``[scene].strict``) on a missing material library or texture
    too (else a warning)."""
    from rayfarm.scene.mesh import load_mesh

    strict = strict or bool(getattr(job, "strict", False))

    by_ref, by_hash, meshes, frames = {}, {}, [], {}
    for frame in job.frames:
        items = []
        for ref, affine in job.mesh_refs_at(frame):
            if ref not in by_ref:
                mesh = load_mesh(list(ref), strict=strict)
                digest = mesh.content_hash()
                if digest not in by_hash:
                    by_hash[digest] = len(meshes)
                    meshes.append(mesh)
                by_ref[ref] = by_hash[digest]
            items.append((by_ref[ref], affine))
        frames[int(frame)] = items
    hashes = [m.content_hash() for m in meshes]
    layout = layout_for(hashes, frames, [len(m) for m in meshes], force_two_level)
    return meshes, layout
