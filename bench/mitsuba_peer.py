"""Mitsuba 3 as a peer renderer for bench/bench_mitsuba.py: install checks, the scene, renders.

Mitsuba renders the AO image rayfarm does when it is given

* its ``path`` integrator with ``max_depth = 2`` (camera ray, then one bounce: direct
  light only) and ``hide_emitters`` (a camera ray that escapes is black, and its
  alpha 0, as rayfarm's default background);
* a ``constant`` emitter of radiance 1 (the uniform white sky of ``ao_radius = inf``);
* ``twosided(diffuse)`` BSDFs with rayfarm's albedo as reflectance, so a hit pixel is
  albedo × ∫ V(ω) cos θ / π dω, the cosine-weighted visibility rayfarm's AO estimates;
* or, where rayfarm's AO has a finite radius (Mitsuba has no AO integrator), this
  module's ``rf_ao`` integrator (:func:`register_ao`): a 15-line Python plugin on Mitsuba's
  own ray tracing, one cosine-distributed visibility ray of length ``radius`` per camera
  sample, value = reflectance where it escapes. At ``radius = inf`` it estimates the
  same image as ``path`` (checked by the benchmark), with one ray fewer per sample;
* the same triangles, written as binary PLY from the loaded :class:`~rayfarm.scene.mesh.Mesh`
  (world float32 corners, three unshared vertices per triangle, face normals);
* a ``perspective`` sensor with ``fov_axis = "y"`` (rayfarm's fov is vertical), the
  camera's ``look_at`` frame, a ``box`` reconstruction filter (each sample lands in its
  own pixel: the pixel-area average, what rayfarm's k×k subpixel mean approximates) and
  the ``independent`` sampler.

Mitsuba's LLVM variants need a shared libLLVM. Debian's libLLVM 15 crashes Dr.Jit 1.5
("Cannot select ... fminimum"), libLLVM 19 works. :func:`prepare_environment` points
``DRJIT_LIBLLVM_PATH`` at the newest libLLVM ≥ 16 it finds (unless it is set), and
:func:`probe` renders a tiny scene in a subprocess, so a crash becomes a clear message
(:data:`INSTALL_HELP`), not a dead benchmark.
"""

import glob
import math
import os
import re
import subprocess
import sys

import numpy as np

MIN_LLVM = 16  # Dr.Jit 1.5 miscompiles on 15 (the fminimum selection crash)
LIB_DIRS = ("/usr/lib/x86_64-linux-gnu", "/usr/lib/aarch64-linux-gnu", "/usr/lib64", "/usr/lib",
            "/usr/local/lib")
INSTALL_HELP = """\
Mitsuba 3 with a working LLVM backend is needed for this benchmark. Install it with:
    .venv/bin/pip install -e '.[peer]'        # the mitsuba and drjit wheels (~200 MB installed)
    apt-get install -y libllvm19              # Dr.Jit's LLVM backend (libLLVM 15 crashes it)
and, if libLLVM is somewhere unusual,
    export DRJIT_LIBLLVM_PATH=/usr/lib/x86_64-linux-gnu/libLLVM.so.19.1"""


class PeerUnavailable(RuntimeError):
    """Mitsuba or its LLVM backend cannot be used here; the message says how to fix it."""


# ------------------------------------------------------------------ install


def find_libllvm() -> str | None:
    """The newest shared libLLVM with major version ≥ MIN_LLVM in the usual library folders."""
    found = []
    for folder in LIB_DIRS:
        for path in glob.glob(os.path.join(folder, "libLLVM*.so*")):
            match = re.search(r"libLLVM(?:-|\.so\.)(\d+)", os.path.basename(path))
            if match and int(match.group(1)) >= MIN_LLVM and os.path.isfile(path):
                found.append((int(match.group(1)), os.path.realpath(path)))
    return max(found)[1] if found else None


def prepare_environment() -> str:
    """Set DRJIT_LIBLLVM_PATH (unless set) before mitsuba is imported; the path used."""
    if os.environ.get("DRJIT_LIBLLVM_PATH"):
        return os.environ["DRJIT_LIBLLVM_PATH"]
    path = find_libllvm()
    if path is None:
        raise PeerUnavailable(f"no libLLVM >= {MIN_LLVM} found in {', '.join(LIB_DIRS)}.\n{INSTALL_HELP}")
    os.environ["DRJIT_LIBLLVM_PATH"] = path
    return path


PROBE = """
import mitsuba as mi, numpy as np
mi.set_variant({variant!r})
scene = mi.load_dict({{"type": "scene", "s": {{"type": "sphere"}}, "e": {{"type": "constant"}},
    "i": {{"type": "path", "max_depth": 2}},
    "c": {{"type": "perspective", "to_world": mi.ScalarTransform4f().look_at(origin=[0, 0, 4], target=[0, 0, 0], up=[0, 1, 0]),
          "film": {{"type": "hdrfilm", "width": 4, "height": 4}}}}}})
print(float(np.mean(np.array(mi.render(scene, spp=4)))), mi.__version__)
"""


def probe(variant: str) -> str:
    """Render a tiny scene with ``variant`` in a subprocess; Mitsuba's version, or PeerUnavailable."""
    llvm = prepare_environment()
    try:
        done = subprocess.run([sys.executable, "-c", PROBE.format(variant=variant)], capture_output=True,
                              text=True, timeout=300)
    except subprocess.TimeoutExpired:
        raise PeerUnavailable(f"a 4x4 Mitsuba test render did not finish in 300 s.\n{INSTALL_HELP}") from None
    if done.returncode != 0:
        tail = (done.stderr or done.stdout).strip().splitlines()[-3:]
        if any("No module named 'mitsuba'" in line for line in tail):
            raise PeerUnavailable(f"mitsuba is not installed in {sys.executable}.\n{INSTALL_HELP}")
        raise PeerUnavailable(f"a 4x4 Mitsuba {variant} test render failed (exit {done.returncode}, "
                              f"DRJIT_LIBLLVM_PATH={llvm}):\n    " + "\n    ".join(tail) + f"\n{INSTALL_HELP}")
    return done.stdout.split()[-1]


def import_mitsuba(variant: str):
    """mitsuba with ``variant`` set (after :func:`probe` said it works)."""
    prepare_environment()
    import mitsuba as mi

    mi.set_variant(variant)
    if variant not in _REGISTERED:
        register_ao(mi)
        _REGISTERED.add(variant)
    return mi


_REGISTERED = set()  # variants whose rf_ao integrator is registered


# -------------------------------------------------------------------- scene


def write_ply(path, triangles) -> None:
    """Binary little-endian PLY of float32 (n, 3, 3) corners, three unshared vertices each."""
    tris = np.ascontiguousarray(triangles, dtype="<f4").reshape(-1, 3, 3)
    n = len(tris)
    header = (f"ply\nformat binary_little_endian 1.0\nelement vertex {3 * n}\n"
              "property float x\nproperty float y\nproperty float z\n"
              f"element face {n}\nproperty list uchar int vertex_indices\nend_header\n")
    faces = np.zeros(n, dtype=[("count", "u1"), ("index", "<i4", 3)])
    faces["count"] = 3
    faces["index"] = np.arange(3 * n, dtype="<i4").reshape(n, 3)
    with open(path, "wb") as out:
        out.write(header.encode("ascii"))
        out.write(tris.tobytes())
        out.write(faces.tobytes())


def mesh_parts(mesh, folder, grey=True):
    """[(PLY path, RGB albedo)]: one part with albedo 1 (``grey``), or one per material's Kd."""
    tris = mesh.triangles
    if grey or not mesh.materials:
        path = os.path.join(folder, "mesh.ply")
        write_ply(path, tris)
        return [(path, (1.0, 1.0, 1.0))]
    parts = []
    index = np.asarray(mesh.material_index)
    for m, material in enumerate(mesh.materials):
        chosen = index == m
        if chosen.any():
            path = os.path.join(folder, f"material_{m:03d}.ply")
            write_ply(path, tris[chosen])
            parts.append((path, tuple(float(c) for c in material.kd)))
    return parts


def sensor_dict(mi, camera, width, height, spp, mono):
    """Mitsuba's perspective sensor for a rayfarm Camera: vertical fov, box filter, independent sampler."""
    fmt = "luminance_alpha" if mono else "rgba"
    return {
        "type": "perspective",
        "fov": float(camera.fov),
        "fov_axis": "y",
        "near_clip": 1e-4,
        "far_clip": 1e8,
        "to_world": mi.ScalarTransform4f().look_at(origin=list(map(float, camera.position)),
                                                   target=list(map(float, camera.look_at)),
                                                   up=list(map(float, camera.up))),
        "film": {"type": "hdrfilm", "width": int(width), "height": int(height), "rfilter": {"type": "box"},
                 "pixel_format": fmt, "component_format": "float32"},
        "sampler": {"type": "independent", "sample_count": int(spp)},
    }


def register_ao(mi) -> None:
    """Register ``rf_ao``: ambient occlusion of radius ``radius`` with Mitsuba's ray queries.

    Per camera sample: the closest hit, its geometric normal turned to face the ray (two
    sides, as rayfarm), one cosine-distributed direction from the sampler, and a shadow
    ray up to ``radius`` (``spawn_ray``: Mitsuba's own offset); the value is the BSDF's
    diffuse reflectance if that ray escapes, else 0. A miss is black with alpha 0.
    """
    import drjit as dr

    class AmbientOcclusion(mi.SamplingIntegrator):
        """Cosine-weighted visibility within ``radius``, times the diffuse reflectance."""

        def __init__(self, props):
            super().__init__(props)
            self.radius = float(props.get("radius", float("inf")))

        def sample(self, scene, sampler, ray, medium=None, active=True):
            si = scene.ray_intersect(ray, active)
            hit = active & si.is_valid()
            n = dr.select(dr.dot(si.n, ray.d) > 0, -si.n, si.n)
            d = mi.Frame3f(n).to_world(mi.warp.square_to_cosine_hemisphere(sampler.next_2d(hit)))
            shadow = si.spawn_ray(d)
            shadow.maxt = self.radius
            visible = hit & ~scene.ray_test(shadow, hit)
            albedo = si.bsdf().eval_diffuse_reflectance(si, hit)
            return dr.select(visible, albedo, 0.0), hit, []

    mi.register_integrator("rf_ao", lambda props: AmbientOcclusion(props))


def integrator_dict(integrator: str, radius: float) -> dict:
    """``path`` (max_depth 2, emitters hidden from the camera) or ``rf_ao`` of ``radius``."""
    if integrator == "path":
        if math.isfinite(radius):
            raise ValueError("Mitsuba's path integrator has no AO radius: use the rf_ao integrator")
        return {"type": "path", "max_depth": 2, "hide_emitters": True}
    if integrator == "ao":
        return {"type": "rf_ao", "radius": float(radius) if math.isfinite(radius) else 1e30}
    raise ValueError(f"unknown integrator {integrator!r}: path | ao")


def scene_dict(mi, parts, camera, width, height, spp=1, mono=True, integrator="path", radius=math.inf):
    """The whole Mitsuba scene: parts as twosided diffuse PLYs, constant sky, the integrator."""
    scene = {
        "type": "scene",
        "integrator": integrator_dict(integrator, radius),
        "sky": {"type": "constant", "radiance": {"type": "rgb", "value": [1.0, 1.0, 1.0]} if not mono else 1.0},
        "camera": sensor_dict(mi, camera, width, height, spp, mono),
    }
    for i, (path, albedo) in enumerate(parts):
        reflectance = float(albedo[0]) if mono else {"type": "rgb", "value": list(albedo)}
        scene[f"part_{i:03d}"] = {
            "type": "ply", "filename": path, "face_normals": True,
            "bsdf": {"type": "twosided", "material": {"type": "diffuse", "reflectance": reflectance}},
        }
    return scene


def scene_xml(parts, camera, width, height, spp, variant_mono=True) -> str:
    """The same scene as Mitsuba XML, for the ``mitsuba`` command line (fixed-cost check)."""
    def vec(v):
        return ", ".join(f"{float(x):.9g}" for x in v)

    shapes = "".join(
        f'  <shape type="ply"><string name="filename" value="{path}"/><boolean name="face_normals" value="true"/>'
        f'<bsdf type="twosided"><bsdf type="diffuse"><rgb name="reflectance" value="{vec(albedo)}"/></bsdf></bsdf></shape>\n'
        for path, albedo in parts)
    return f"""<scene version="3.0.0">
  <integrator type="path"><integer name="max_depth" value="2"/><boolean name="hide_emitters" value="true"/></integrator>
  <emitter type="constant"><rgb name="radiance" value="1, 1, 1"/></emitter>
  <sensor type="perspective">
    <float name="fov" value="{float(camera.fov):.9g}"/><string name="fov_axis" value="y"/>
    <float name="near_clip" value="1e-4"/><float name="far_clip" value="1e8"/>
    <transform name="to_world"><lookat origin="{vec(camera.position)}" target="{vec(camera.look_at)}" up="{vec(camera.up)}"/></transform>
    <film type="hdrfilm"><integer name="width" value="{width}"/><integer name="height" value="{height}"/>
      <rfilter type="box"/></film>
    <sampler type="independent"><integer name="sample_count" value="{spp}"/></sampler>
  </sensor>
{shapes}</scene>
"""


# ------------------------------------------------------------------ renders


class MitsubaView:
    """One loaded Mitsuba scene (one view, one size): renders and the camera's rays."""

    def __init__(self, mi, parts, camera, width, height, mono=True, integrator="path", radius=math.inf):
        self.mi = mi
        self.mono = mono
        self.integrator = integrator
        self.width, self.height = width, height
        self.scene = mi.load_dict(scene_dict(mi, parts, camera, width, height, 1, mono, integrator, radius))

    def render(self, spp: int, seed: int) -> np.ndarray:
        """float64 (H, W, C + 1): value channel(s) then alpha (the pixel's hit fraction)."""
        return self.render_float32(spp, seed).astype(np.float64)

    def render_float32(self, spp: int, seed: int) -> np.ndarray:
        """The film as Mitsuba leaves it, float32 in host memory (what an equal-time render is timed to)."""
        return np.array(self.mi.render(self.scene, spp=int(spp), seed=int(seed)))

    def camera_rays(self, s, t):
        """(origins, unit directions) float64 of Mitsuba's primary rays at film points (s, t) ∈ [0, 1]²."""
        mi = self.mi
        sensor = self.scene.sensors()[0]
        pos = mi.Point2f(np.asarray(s, dtype=np.float32), np.asarray(t, dtype=np.float32))
        ray, _ = sensor.sample_ray(0.0, 0.5, pos, mi.Point2f(0.5, 0.5))
        o = np.stack([np.array(ray.o.x), np.array(ray.o.y), np.array(ray.o.z)], axis=-1).astype(np.float64)
        d = np.stack([np.array(ray.d.x), np.array(ray.d.y), np.array(ray.d.z)], axis=-1).astype(np.float64)
        return o, d / np.linalg.norm(d, axis=-1, keepdims=True)
