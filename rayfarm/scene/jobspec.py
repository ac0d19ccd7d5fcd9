"""The TOML job spec, validated completely into a :class:`Job` (user docs: docs/jobs.md).

A job spec has six tables: ``[job]`` (name, frames, output, priority), ``[scene]``
(mesh, transform), ``[render]`` (the fields of
:class:`~rayfarm.kernels.settings.RenderSettings`, whose defaults are the defaults here),
``[bvh]`` (builder, bins), ``[camera]`` (fov, up, interpolation, keys) and ``[output]``
(exr precision, overwrite, the AOV passes: docs/jobs.md); and an array of
tables ``[[object]]`` (name, mesh, interpolation, keys), each an animated object
(:class:`~rayfarm.scene.objects.SceneObject`) whose mesh is one file or a per-frame
sequence. ``[scene].mesh`` is the static part of the scene. Required: ``[job].name``,
``[job].frames``, ``[camera].keys``, and ``[scene].mesh`` unless there is an ``[[object]]``.

:func:`parse_job` checks everything before anything is queued and reports every problem
at once in one :class:`~rayfarm.errors.JobSpecError` (exit code 2): unknown keys (with a
"did you mean"), wrong types, sizes outside their caps (the ``MAX_*`` constants below),
unknown sampler/builder/interpolation names, missing mesh files (for a sequence, every
rendered frame's file), frames outside the camera keys' span, NaN/Inf where a finite
number is needed, zero scale components, duplicate object names and key frames,
degenerate cameras on any rendered frame, and output paths that escape the operator's
output root.

:meth:`Job.mesh_refs_at` is what a renderer asks per frame: each instance's mesh files
and its object-to-world matrix (the static scene first, then the objects in spec order).

Paths: input paths (meshes) resolve against the job file's directory; output paths are
relative to ``out_root`` (``--out-root``, default the current directory) and must stay
inside it after resolving ``..`` and symlinks.
"""

import dataclasses
import difflib
import importlib
import math
import os
import re
import string
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

from rayfarm.errors import JobSpecError
from rayfarm.kernels.settings import RenderSettings
from rayfarm.scene.animation import INTERPOLATIONS, CameraKey, CameraTrack
from rayfarm.scene.camera import Camera
from rayfarm.scene.frames import MAX_FRAME_NUMBER, parse_frames
from rayfarm.scene.objects import INTERPOLATIONS as OBJECT_INTERPOLATIONS
from rayfarm.scene.objects import SEQUENCE_FIELD, ObjectKey, SceneObject, compose_affine

# Caps: one definition for the spec, the builders and the queue (rayfarm.limits).
from rayfarm.limits import (
    MAX_BINS, MAX_CAMERA_KEYS, MAX_HEIGHT, MAX_MESHES, MAX_NAME_BYTES, MAX_NAME_LENGTH, MAX_OBJECT_KEYS,
    MAX_OBJECTS, MAX_PATH_BYTES, MAX_PRIORITY, MAX_SAMPLES, MAX_SEED, MAX_SUPERSAMPLING, MAX_TILE,
    MAX_TILE_SUBPIXELS, MAX_TILES_PER_FRAME, MAX_TILES_PER_JOB, MAX_WIDTH, MIN_BINS, MIN_PRIORITY,
)

DEFAULT_OUTPUT = "out/{name}/frame_{frame:04d}"
DEFAULT_PRIORITY = 50
DEFAULT_BUILDER = "sweep"
DEFAULT_BINS = 32
DEFAULT_LAYOUT = "wide"  # rayfarm.bvh_cache.layouts.DEFAULT_LAYOUT (checked by a test)
DEFAULT_INTERPOLATION = "catmull-rom"
DEFAULT_OBJECT_INTERPOLATION = "linear"

# Used when the registries (rayfarm.kernels.samplers, rayfarm.bvh_cache.builders) are
# not importable yet; the registries are the source of truth once they exist.
FALLBACK_SAMPLERS = ("ring", "ring-jittered", "cosine", "uniform", "fibonacci", "sobol")
FALLBACK_BUILDERS = ("sweep", "binned", "median")
FALLBACK_LAYOUTS = ("wide", "seed")
TRAVERSALS = ("ordered", "skip")
EXR_PRECISIONS = ("float", "half")  # rayfarm.images.EXR_PRECISIONS (checked by a test)
# [output]: the EXR precision, and whether existing frames may be replaced.
OUTPUT_DEFAULTS = {"exr": "float", "overwrite": False}

NAME_PATTERN = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
OUTPUT_FIELDS = {"name": "x", "frame": 1}  # the fields [job].output may use, with sample values
OUTPUT_EXTENSIONS = (".exr", ".png")
# sin(angle) between up and the view direction below which the camera basis is undefined.
MIN_UP_SINE = 1e-6
MAX_REPORTED_FRAMES = 5  # per-frame problems beyond this are summarised

_BAD = object()  # marks a value that failed its check, so dependent checks are skipped


def _camera_default(name):
    """Default of a :class:`Camera` field (one source of truth for fov and up)."""
    return next(f.default for f in dataclasses.fields(Camera) if f.name == name)


def _render_defaults() -> dict:
    """Defaults of ``[render]``: the fields of :class:`RenderSettings`."""
    return {f.name: f.default for f in dataclasses.fields(RenderSettings)}


# RenderSettings fields that another table sets: [output].passes (the kernels render them).
RENDER_FROM_OUTPUT = ("passes",)
SECTION_KEYS = {
    "job": ("name", "frames", "output", "priority"),
    "scene": ("mesh", "transform", "strict"),
    "render": tuple(f.name for f in dataclasses.fields(RenderSettings) if f.name not in RENDER_FROM_OUTPUT)
    + ("quality",),
    "bvh": ("builder", "bins", "layout"),
    "camera": ("fov", "up", "interpolation", "keys"),
    "output": ("exr", "overwrite", "passes"),
}
CAMERA_KEY_KEYS = ("frame", "position", "look_at")
OBJECT_TABLE = "object"  # the array of tables [[object]], beside the SECTION_KEYS tables
OBJECT_KEYS = ("name", "mesh", "interpolation", "keys")
OBJECT_KEY_KEYS = ("frame", "translate", "rotate", "scale")
TRANSFORM_KEYS = ("translate", "rotate", "scale")  # [scene].transform, and each object key
SEQUENCE_EXAMPLE = '"sim/ball_{frame:04d}.ply"'


# --------------------------------------------------------------------------- the Job


@dataclass(frozen=True)
class Job:
    """A validated job: everything the scheduler and workers need, JSON round-trippable."""

    name: str
    frames: list
    output_template: str
    out_root: Path
    priority: int = DEFAULT_PRIORITY
    mesh_paths: list = field(default_factory=list)
    render: RenderSettings = field(default_factory=RenderSettings)
    bvh: dict = field(default_factory=lambda: {"builder": DEFAULT_BUILDER, "bins": DEFAULT_BINS,
                                               "layout": DEFAULT_LAYOUT})
    camera: CameraTrack = None
    source: str = "job spec"
    objects: tuple = ()  # SceneObject, in spec order
    scene_transform: dict = None  # {translate, rotate, scale} as 3-lists; None is the identity
    output_options: dict = field(default_factory=lambda: dict(OUTPUT_DEFAULTS))  # [output]
    strict: bool = False  # [scene].strict: a missing material library or texture is an error

    def output_base(self, frame: int) -> Path:
        """Where ``frame`` is written, resolved under ``out_root``, without extension.

        Re-checked here too: a symlink made inside the root after validation must not
        redirect a frame outside it.
        """
        root = Path(self.out_root).resolve()
        base = (root / self.output_template.format(name=self.name, frame=frame)).resolve()
        if not base.parent.is_relative_to(root):
            raise JobSpecError([f"frame {frame}'s output {base} is outside the output root {root}"], source=self.source)
        return base

    def camera_at(self, frame) -> Camera:
        """The camera on ``frame``."""
        return self.camera.camera_at(frame)

    def has_objects(self) -> bool:
        """Whether the job has ``[[object]]`` instances (so it needs the two-level BVH)."""
        return bool(self.objects)

    def scene_affine(self):
        """Object-to-world float64 (3, 4) matrix of the static ``[scene].mesh``."""
        t = self.scene_transform or {}
        return compose_affine(t.get("translate", (0.0, 0.0, 0.0)), t.get("rotate", (0.0, 0.0, 0.0)),
                              t.get("scale", (1.0, 1.0, 1.0)))

    def mesh_refs_at(self, frame) -> list:
        """``[(ref, affine), ...]``, one per instance on ``frame``.

        ``ref`` is a tuple of absolute path strings, loaded together as one mesh: the static
        scene's ``mesh_paths`` (first, when there are any, with :meth:`scene_affine`), then
        each object's file on this frame, in spec order, with its float64 (3, 4) matrix.
        Objects naming the same file give equal refs: one mesh, one BVH, many instances.
        """
        refs = []
        if self.mesh_paths:
            refs.append((tuple(str(p) for p in self.mesh_paths), self.scene_affine()))
        for obj in self.objects:
            refs.append(((str(obj.mesh_path(frame)),), obj.affine_at(frame)))
        return refs

    def tile_count(self) -> int:
        """Tiles per frame: ceil(width / tile) * ceil(height / tile)."""
        r = self.render
        return _ceil_div(r.width, r.tile) * _ceil_div(r.height, r.tile)

    def total_tiles(self) -> int:
        """Tiles in the whole job."""
        return self.tile_count() * len(self.frames)

    def with_out_root(self, out_root) -> "Job":
        """This job writing under another output root; re-checks that outputs stay inside."""
        root = Path(out_root).resolve()
        if root == Path(self.out_root):
            return self  # validated against this root already
        problems = []
        _check_output_paths(problems, self.output_template, self.name, self.frames, root)
        if problems:
            raise JobSpecError(problems, source=self.source)
        return dataclasses.replace(self, out_root=root)

    def to_dict(self) -> dict:
        """JSON-safe dict (paths as strings, inf as "inf") for storing in Redis."""
        return {
            "name": self.name,
            "frames": list(self.frames),
            "output": self.output_template,
            "out_root": str(self.out_root),
            "priority": self.priority,
            "mesh": [str(p) for p in self.mesh_paths],
            "render": self.render.to_dict(),
            "bvh": dict(self.bvh),
            "camera": self.camera.to_dict(),
            "source": self.source,
            "objects": [o.to_dict() for o in self.objects],
            "scene_transform": _copy_transform(self.scene_transform),
            "output_options": dict(self.output_options),
        }

    @classmethod
    def from_dict(cls, d: dict) -> "Job":
        """Inverse of :meth:`to_dict`. Does not re-validate: mesh files may be elsewhere.
        Dicts from before objects existed (no ``objects``/``scene_transform``) load too."""
        return cls(
            name=d["name"],
            frames=[int(f) for f in d["frames"]],
            output_template=d["output"],
            out_root=Path(d["out_root"]),
            priority=int(d["priority"]),
            mesh_paths=[Path(p) for p in d["mesh"]],
            render=RenderSettings.from_dict(d["render"]),
            bvh=dict(d["bvh"]),
            camera=CameraTrack.from_dict(d["camera"]),
            source=d.get("source", "job spec"),
            objects=tuple(SceneObject.from_dict(o) for o in d.get("objects", ())),
            scene_transform=_copy_transform(d.get("scene_transform")),
            output_options={**OUTPUT_DEFAULTS, **d.get("output_options", {})},
        )


def _copy_transform(t):
    """A scene transform dict with fresh float lists (None stays None)."""
    if t is None:
        return None
    return {k: [float(x) for x in t[k]] for k in TRANSFORM_KEYS}


# --------------------------------------------------------------------------- entry points


def load_job(path, out_root=".") -> Job:
    """Read and validate a TOML job file; every problem goes into one ``JobSpecError``.

    Any file at all (unreadable, not UTF-8, not TOML, nested too deeply) gives a
    ``JobSpecError``, never another exception.
    """
    path = Path(path)
    source = str(path)
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise JobSpecError([f"job file not found: {path}"], source=source) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise JobSpecError([f"cannot read the job file: {exc}"], source=source) from None
    data = loads_toml(text, source)
    return parse_job(data, base_dir=path.resolve().parent, out_root=out_root, source=source)


def loads_toml(text: str, source: str) -> dict:
    """``tomllib.loads(text)``; a ``JobSpecError`` naming ``source`` if it is not TOML.

    Two failures are not TOMLDecodeErrors: tomllib parses nested arrays and inline
    tables recursively, so a few hundred levels (``x = [[[...]]]``) exhaust Python's
    stack (RecursionError), and an integer of over 4300 digits is a plain ValueError
    from ``int()`` (CPython's limit on converting digit strings).
    """
    try:
        return tomllib.loads(text)
    except ValueError as exc:  # TOMLDecodeError is a ValueError
        raise JobSpecError([f"not valid TOML: {str(exc)[:300]}"], source=source) from None
    except RecursionError:
        raise JobSpecError(["not valid TOML here: arrays or inline tables nested too deeply"], source=source) from None


def parse_job(data: dict, base_dir, out_root=".", source="job spec") -> Job:
    """Validate a parsed job spec; raise one ``JobSpecError`` naming every problem."""
    problems = []
    tables = _top_level(problems, data)
    job_t, scene_t, render_t, bvh_t, camera_t, output_t = (tables[s] for s in SECTION_KEYS)
    object_ts = _object_tables(problems, data)

    name = _job_name(problems, job_t)
    frames = _job_frames(problems, job_t)
    priority = _job_priority(problems, job_t)
    template = _job_output(problems, job_t)
    has_objects = bool(data.get(OBJECT_TABLE)) if isinstance(data, dict) else False
    meshes = _scene_meshes(problems, scene_t, Path(base_dir), has_objects)
    transform = _scene_transform(problems, scene_t)
    strict = _check_bool(problems, "[scene].strict", scene_t.get("strict", False))
    objects, object_meshes = _scene_objects(problems, object_ts, Path(base_dir))
    render = _render_settings(problems, render_t)
    bvh = _bvh_settings(problems, bvh_t)
    track = _camera_track(problems, camera_t)
    output_options = _output_options(problems, output_t)
    passes = _check_passes(problems, "[output].passes", output_t.get("passes", []))
    if render is not _BAD and passes is not _BAD:
        render = dataclasses.replace(render, passes=passes)
    root = Path(out_root).resolve()

    if render is not _BAD:
        _check_tiling(problems, render)
        if frames is not _BAD:
            _check_job_tiles(problems, render, frames)
    if frames is not _BAD and track is not _BAD:
        _check_frames_in_span(problems, frames, track)
    elif frames is not _BAD:  # e.g. a bad fov: the keys may still be fine, so check their span too
        keys = _camera_keys([], camera_t)  # its own problems were reported by _camera_track
        if keys is not _BAD:
            _frames_outside(problems, frames, min(k.frame for k in keys), max(k.frame for k in keys))
    if template is not _BAD and name is not _BAD and frames is not _BAD:
        _check_output_paths(problems, template, name, frames, root)
    _check_object_meshes(problems, object_meshes, frames)
    if frames is not _BAD:
        _check_object_scales(problems, objects, frames)
    if problems:
        raise JobSpecError(problems, source=source)
    return Job(
        name=name,
        frames=frames,
        output_template=template,
        out_root=root,
        priority=priority,
        mesh_paths=meshes,
        render=render,
        bvh=bvh,
        camera=track,
        source=source,
        objects=tuple(objects),
        scene_transform=transform,
        output_options=output_options,
        strict=strict,
    )


# --------------------------------------------------------------------------- tables and keys


def _top_level(problems, data) -> dict:
    """The tables of SECTION_KEYS (empty where absent); unknown tables and non-tables are problems."""
    if not isinstance(data, dict):
        problems.append(f"the job spec must be a TOML table, not {_type_name(data)}")
        data = {}
    for key in data:
        if key not in SECTION_KEYS and key != OBJECT_TABLE:
            problems.append(f"unknown table [{key}]" + _section_suggestion(key))
    tables = {}
    for section in SECTION_KEYS:
        value = data.get(section, {})
        if not isinstance(value, dict):
            problems.append(f"[{section}] must be a table, not {_type_name(value)}")
            value = {}
        _unknown_keys(problems, value, SECTION_KEYS[section], f"[{section}].")
        tables[section] = value
    return tables


def _section_suggestion(key) -> str:
    """'; did you mean ...?' for an unknown top-level table, or the tables allowed."""
    names = (*SECTION_KEYS, OBJECT_TABLE)
    close = difflib.get_close_matches(key, names, n=1, cutoff=0.6)
    if close:
        return "; did you mean [[object]]?" if close[0] == OBJECT_TABLE else f"; did you mean [{close[0]}]?"
    elsewhere = [s for s, keys in SECTION_KEYS.items() if key in keys]
    if elsewhere:
        return f"; did you mean [{elsewhere[0]}].{key}?"
    return f" (allowed: {', '.join(SECTION_KEYS)}) or [[object]]"


def _unknown_keys(problems, table, allowed, prefix) -> None:
    """Report keys of ``table`` not in ``allowed``, suggesting the likely intended one."""
    for key in table:
        if key not in allowed:
            problems.append(f"unknown key {prefix}{key}" + _suggestion(key, allowed, prefix))


def _suggestion(key, allowed, prefix) -> str:
    """'; did you mean ...?' from a close spelling here or the same key in another table."""
    close = difflib.get_close_matches(key, list(allowed), n=1, cutoff=0.6)
    if close:
        return f"; did you mean {prefix}{close[0]}?"
    elsewhere = [s for s, keys in SECTION_KEYS.items() if key in keys and f"[{s}]." != prefix]
    if elsewhere:
        return f"; did you mean [{elsewhere[0]}].{key}?"
    return f" (allowed: {', '.join(allowed)})"


# --------------------------------------------------------------------------- value checks


def _type_name(value) -> str:
    """A TOML-ish type name for messages."""
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(value), type(value).__name__)


def _check_int(problems, where, value, lo, hi, cap=None):
    """An integer (not a bool) in lo..hi, or ``_BAD``."""
    if isinstance(value, bool) or not isinstance(value, int):
        problems.append(f"{where} must be an integer, not {_type_name(value)} {value!r}")
        return _BAD
    if not lo <= value <= hi:
        limit = f" ({cap})" if cap else ""
        problems.append(f"{where} = {value} is out of range: allowed {lo}..{hi}{limit}")
        return _BAD
    return value


def _check_number(problems, where, value, lo=-math.inf, hi=math.inf, lo_open=False, hi_open=False):
    """A finite int/float in the given interval, or ``_BAD``."""
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        problems.append(f"{where} must be a number, not {_type_name(value)} {value!r}")
        return _BAD
    try:
        value = float(value)
    except OverflowError:  # TOML integers have no size limit
        problems.append(f"{where} = {_short(value)} is too large for a number")
        return _BAD
    if not math.isfinite(value):
        problems.append(f"{where} must be a finite number, not {value}")
        return _BAD
    too_low = value <= lo if lo_open else value < lo
    too_high = value >= hi if hi_open else value > hi
    if too_low or too_high:
        left, right = "(" if lo_open else "[", ")" if hi_open else "]"
        problems.append(f"{where} = {value:g} is out of range: allowed {left}{lo:g}, {hi:g}{right}")
        return _BAD
    return value


def option_number(flag: str, value, source: str, lo=-math.inf, lo_open=False) -> float:
    """A number from the command line checked by the spec's rules: finite (argparse's
    ``float()`` takes 'nan' and 'inf') and at least ``lo`` (above it, with ``lo_open``);
    else a ``JobSpecError`` (exit 2) naming ``flag``."""
    problems = []
    checked = _check_number(problems, flag, value, lo=lo, lo_open=lo_open)
    if problems:
        raise JobSpecError(problems, source=source)
    return checked


def _check_vec3(problems, where, value, nonnegative=False):
    """Three finite numbers as a tuple of floats, or ``_BAD``."""
    if not isinstance(value, list) or len(value) != 3:
        problems.append(f"{where} must be an array of 3 numbers, not {_type_name(value)} {value!r}")
        return _BAD
    lo = 0.0 if nonnegative else -math.inf
    out = [_check_number(problems, f"{where}[{i}]", x, lo=lo) for i, x in enumerate(value)]
    return _BAD if _BAD in out else tuple(out)


def _check_choice(problems, where, value, names):
    """One of ``names``, or ``_BAD`` (with a did-you-mean)."""
    if not isinstance(value, str):
        problems.append(f"{where} must be a string, not {_type_name(value)} {value!r}")
        return _BAD
    if value not in names:
        close = difflib.get_close_matches(value, list(names), n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        problems.append(f"{where} = {value!r} is not one of: {', '.join(names)}{hint}")
        return _BAD
    return value


def _registry_names(module_name, attr, fallback) -> tuple:
    """Names registered in ``module_name.attr``; ``fallback`` while the module is absent."""
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name is not None and module_name.startswith(exc.name):
            return tuple(fallback)
        raise
    registry = getattr(module, attr, None)
    return tuple(registry) if registry else tuple(fallback)


def sampler_names() -> tuple:
    """Valid ``[render].sampler`` values."""
    return _registry_names("rayfarm.kernels.samplers", "SAMPLERS", FALLBACK_SAMPLERS)


def builder_names() -> tuple:
    """Valid ``[bvh].builder`` values."""
    return _registry_names("rayfarm.bvh_cache.builders", "BUILDERS", FALLBACK_BUILDERS)


def layout_names() -> tuple:
    """Valid ``[bvh].layout`` values."""
    return _registry_names("rayfarm.bvh_cache.layouts", "LAYOUT_NAMES", FALLBACK_LAYOUTS)


# --------------------------------------------------------------------------- [job]


def _required(problems, table, section, key, example):
    """The value of a required key, or ``_BAD`` with a message showing an example."""
    if key not in table:
        problems.append(f"[{section}].{key} is required, e.g. {key} = {example}")
        return _BAD
    return table[key]


def _job_name(problems, t):
    """``[job].name``: a short identifier that is safe inside a path."""
    value = _required(problems, t, "job", "name", '"orbit"')
    if value is _BAD:
        return _BAD
    return _check_name(problems, "[job].name", value, "it becomes part of output paths")


def _check_name(problems, where, value, why):
    """A short identifier (NAME_PATTERN, at most MAX_NAME_LENGTH), or ``_BAD``."""
    if not isinstance(value, str):
        problems.append(f"{where} must be a string, not {_type_name(value)} {value!r}")
        return _BAD
    if not NAME_PATTERN.match(value) or len(value) > MAX_NAME_LENGTH:
        problems.append(
            f"{where} = {_short(value)}: use 1..{MAX_NAME_LENGTH} letters, digits, '.', '_' or '-', "
            f"starting with a letter or digit ({why})"
        )
        return _BAD
    return value


def _job_frames(problems, t):
    """``[job].frames`` as a sorted list of ints."""
    value = _required(problems, t, "job", "frames", '"1-48"')
    if value is _BAD:
        return _BAD
    try:
        return parse_frames(value)
    except ValueError as exc:
        problems.append(f"[job].frames: {exc}")
        return _BAD


def _job_priority(problems, t):
    """``[job].priority``, default 50; higher-priority jobs' tiles are taken first."""
    value = t.get("priority", DEFAULT_PRIORITY)
    return _check_int(problems, "[job].priority", value, MIN_PRIORITY, MAX_PRIORITY)


def _job_output(problems, t):
    """``[job].output``: a path template with only {name} and {frame}, no extension."""
    value = t.get("output", DEFAULT_OUTPUT)
    if not isinstance(value, str) or not value.strip():
        problems.append(f"[job].output must be a non-empty string, not {_short(value)}")
        return _BAD
    if "\0" in value:  # no filesystem takes it; it used to pass here and crash the scheduler
        problems.append(f"[job].output = {_short(value)} holds a NUL character")
        return _BAD
    reason = _template_problem(value, OUTPUT_FIELDS, "use {name} and {frame}")
    if reason:
        problems.append(f"[job].output = {_short(value)}{reason}")
        return _BAD
    if value.lower().endswith(OUTPUT_EXTENSIONS):
        problems.append(f"[job].output = {_short(value)}: give the base path without extension; .exr and .png are added")
        return _BAD
    return value


def _template_problem(value, samples, use):
    """Why ``value`` is not a path template naming only the fields in ``samples``, or None.

    The reason starts with its own separator, to follow ``where = value``. Formatting is
    tried with every sample value and with each frame field at 0 and MAX_FRAME_NUMBER, so
    a spec that fails only for some frames (``{frame:c}``) is caught here.
    """
    try:
        parsed = [(f, spec) for _, f, spec, _ in string.Formatter().parse(value) if f is not None]
        unknown = sorted({f for f, _ in parsed if f not in samples})
        if unknown:
            return f": unknown field(s) {unknown}; {use}"
        if any(re.search(r"\d{3,}", spec or "") for _, spec in parsed):  # "{frame:999999999d}"
            return ": a field width of 100 or more is not a file name"
        trials = [samples] + [{**samples, "frame": f} for f in (0, MAX_FRAME_NUMBER) if "frame" in samples]
        for trial in trials:
            value.format(**trial)
    except (ValueError, KeyError, IndexError, OverflowError) as exc:
        return f" is not a valid template: {exc}"
    return None


# --------------------------------------------------------------------------- [scene]


def _scene_meshes(problems, t, base_dir, has_objects=False):
    """``[scene].mesh``: one path or a list, resolved against the job file's directory.

    Optional when the job has ``[[object]]`` tables (then absent means ``[]``).
    """
    if "mesh" not in t and has_objects:
        return []
    value = _required(problems, t, "scene", "mesh", '"teapot.obj", or give at least one [[object]]')
    if value is _BAD:
        return _BAD
    items = value if isinstance(value, list) else [value]
    if not items or not all(isinstance(x, str) and x.strip() for x in items):
        problems.append(f"[scene].mesh must be a path or a non-empty array of paths, not {value!r}")
        return _BAD
    if len(items) > MAX_MESHES:
        problems.append(f"[scene].mesh lists {len(items)} files; at most {MAX_MESHES} (MAX_MESHES)")
        return _BAD
    paths, ok = [], True
    for item in items:
        try:
            path = (base_dir / item).resolve()
        except (OSError, ValueError) as exc:  # e.g. an embedded NUL byte
            problems.append(f"[scene].mesh: {item!r} is not a usable path: {exc}")
            ok = False
            continue
        if not _is_file(path):
            problems.append(f"[scene].mesh: file not found: {item!r} (looked for {path})")
            ok = False
        paths.append(path)
    return paths if ok else _BAD


def _scene_transform(problems, t):
    """``[scene].transform``: a static {translate, rotate, scale} for the scene mesh, or None."""
    if "transform" not in t:
        return None
    value = t["transform"]
    if not isinstance(value, dict):
        problems.append(
            f"[scene].transform must be a table like {{ translate = [0.0, 0.0, 0.0], rotate = [0.0, 90.0, 0.0], "
            f"scale = 1.0 }}, not {_type_name(value)} {_short(value)}"
        )
        return _BAD
    if "mesh" not in t:
        problems.append("[scene].transform is given but [scene].mesh is not; it places that mesh")
    _unknown_keys(problems, value, TRANSFORM_KEYS, "[scene].transform.")
    channels = _transform_channels(problems, "[scene].transform", value)
    return _BAD if channels is _BAD else {k: list(v) for k, v in zip(TRANSFORM_KEYS, channels)}


def _transform_channels(problems, where, t):
    """(translate, rotate, scale) of a transform or key table, defaults 0, 0, 1; or ``_BAD``."""
    translate = _check_vec3(problems, f"{where}.translate", t.get("translate", [0.0, 0.0, 0.0]))
    rotate = _check_vec3(problems, f"{where}.rotate", t.get("rotate", [0.0, 0.0, 0.0]))
    scale = _check_scale(problems, f"{where}.scale", t.get("scale", 1.0))
    return _BAD if _BAD in (translate, rotate, scale) else (translate, rotate, scale)


def _check_scale(problems, where, value):
    """One number (uniform) or 3, finite and non-zero (negative mirrors), as 3 floats; or ``_BAD``."""
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        number = _check_number(problems, where, value)
        scale = _BAD if number is _BAD else (number,) * 3
    elif isinstance(value, list):
        scale = _check_vec3(problems, where, value)
    else:
        problems.append(f"{where} must be a number or an array of 3 numbers, not {_type_name(value)} {_short(value)}")
        return _BAD
    if scale is not _BAD and 0.0 in scale:
        problems.append(f"{where} = {value!r}: a scale component of 0 flattens the object to nothing "
                        "(negative values mirror; 0 is not allowed)")
        return _BAD
    return scale


# --------------------------------------------------------------------------- [[object]]


def _object_tables(problems, data) -> list:
    """The raw ``[[object]]`` tables (``[]`` when absent), or ``_BAD``."""
    value = data.get(OBJECT_TABLE, []) if isinstance(data, dict) else []
    if isinstance(value, dict):
        problems.append("[object] must be an array of tables: write [[object]] (double brackets) before each object")
        return _BAD
    if not isinstance(value, list):
        problems.append(f"[[object]] must be an array of tables, not {_type_name(value)} {_short(value)}")
        return _BAD
    if len(value) > MAX_OBJECTS:
        problems.append(f"the job has {len(value)} [[object]] tables; at most {MAX_OBJECTS} (MAX_OBJECTS)")
        return _BAD
    return value


def _scene_objects(problems, tables, base_dir) -> tuple:
    """(objects, meshes): every ``[[object]]`` as a :class:`SceneObject` in spec order
    (``_BAD`` where it has a problem), and ``(index, absolute template)`` for every valid
    mesh value, so its files are checked even when the rest of its object is not valid."""
    if tables is _BAD:
        return [], []
    parsed = [_scene_object(problems, i, t, base_dir) for i, t in enumerate(tables)]
    objects = [obj for obj, _ in parsed]
    meshes = [(i, mesh) for i, (_, mesh) in enumerate(parsed) if mesh is not _BAD]
    named = {}
    for i, t in enumerate(tables):
        if isinstance(t, dict) and isinstance(t.get("name"), str):
            named.setdefault(t["name"], []).append(f"[[object]][{i}]")
    for name, wheres in named.items():
        if len(wheres) > 1:
            problems.append(f"[[object]] names must be unique: {name!r} is used by {', '.join(wheres)}")
    return objects, meshes


def _scene_object(problems, i, t, base_dir) -> tuple:
    """One ``[[object]]`` table: (object, absolute mesh template), each ``_BAD`` on a problem."""
    where = f"[[object]][{i}]"
    if not isinstance(t, dict):
        problems.append(f'{where} must be a table like {{ name = "ball", mesh = "ball.obj" }}, not {_type_name(t)}')
        return _BAD, _BAD
    for key in t:
        if key in TRANSFORM_KEYS:  # a channel written on the object, not in a key
            problems.append(f"unknown key {where}.{key}; channels go in keys, "
                            f"e.g. keys = [{{ frame = 1, {key} = [0.0, 0.0, 0.0] }}]")
    _unknown_keys(problems, {k: v for k, v in t.items() if k not in TRANSFORM_KEYS}, OBJECT_KEYS, f"{where}.")
    name = _required_in(problems, t, where, "name", '"ball"')
    if name is not _BAD:
        name = _check_name(problems, f"{where}.name", name, "it names the object in messages")
    mesh = _required_in(problems, t, where, "mesh", f'"ball.obj" or a sequence {SEQUENCE_EXAMPLE}')
    if mesh is not _BAD:
        mesh = _object_mesh(problems, f"{where}.mesh", mesh, base_dir)
    interpolation = _check_choice(problems, f"{where}.interpolation",
                                  t.get("interpolation", DEFAULT_OBJECT_INTERPOLATION), OBJECT_INTERPOLATIONS)
    keys = _object_keys(problems, where, t.get("keys", []))
    if _BAD in (name, mesh, interpolation, keys):
        return _BAD, mesh
    return SceneObject(name=name, mesh=mesh, interpolation=interpolation, keys=keys), mesh


def _required_in(problems, t, where, key, example):
    """The value of a required key of a nested table, or ``_BAD`` with an example."""
    if key not in t:
        problems.append(f"{where}.{key} is required, e.g. {key} = {example}")
        return _BAD
    return t[key]


def _object_mesh(problems, where, value, base_dir):
    """An object's mesh: a path or a ``{frame}`` sequence template, made absolute; or ``_BAD``.

    Only the syntax is checked here; the files are checked by :func:`_check_object_meshes`.
    """
    if not isinstance(value, str) or not value.strip():
        problems.append(f"{where} must be a path or a sequence template like {SEQUENCE_EXAMPLE}, not {_short(value)}")
        return _BAD
    reason = _template_problem(value, {SEQUENCE_FIELD: 1}, f"a sequence names its frame as {{frame}}, e.g. {SEQUENCE_EXAMPLE} "
                                                    "(write {{ and }} for literal braces)")
    if reason:
        problems.append(f"{where} = {_short(value)}{reason}")
        return _BAD
    try:
        return _absolute_template(base_dir, value)
    except (OSError, ValueError) as exc:  # e.g. an embedded NUL byte
        problems.append(f"{where}: {value!r} is not a usable path: {exc}")
        return _BAD


def _is_file(path: Path) -> bool:
    """``path.is_file()``, False for a path no filesystem takes (``is_file`` raises
    ENAMETOOLONG for a name over 255 bytes)."""
    try:
        return path.is_file()
    except (OSError, ValueError):
        return False


def _absolute_template(base_dir: Path, template: str) -> str:
    """``template`` made absolute against ``base_dir``.

    The directories before the first component with a brace are resolved (symlinks and
    ``..``, as for ``[scene].mesh``); the rest is kept as written, since it names no file
    until formatted. Braces in the resolved part are doubled so they stay literal.
    """
    if "\0" in template:
        raise ValueError("embedded null byte")
    parts = Path(template).parts
    k = next((j for j, part in enumerate(parts) if "{" in part or "}" in part), len(parts))
    head = str((base_dir / Path(*parts[:k])).resolve()).replace("{", "{{").replace("}", "}}")
    return os.path.join(head, *parts[k:])


def _object_keys(problems, where, value):
    """``keys`` of an object: an array of {frame, translate, rotate, scale}, distinct frames."""
    example = "[{ frame = 1, translate = [0.0, 0.0, 0.0], rotate = [0.0, 0.0, 0.0], scale = 1.0 }]"
    if not isinstance(value, list):
        problems.append(f"{where}.keys must be an array of tables, e.g. keys = {example}")
        return _BAD
    if len(value) > MAX_OBJECT_KEYS:
        problems.append(f"{where}.keys has {len(value)} keys; at most {MAX_OBJECT_KEYS} (MAX_OBJECT_KEYS)")
        return _BAD
    keys = [_object_key(problems, f"{where}.keys[{i}]", item) for i, item in enumerate(value)]
    if _BAD in keys:
        return _BAD
    frames = [k.frame for k in keys]
    dupes = sorted({f for f in frames if frames.count(f) > 1})
    if dupes:
        problems.append(f"{where}.keys: more than one key on frame(s) {dupes}")
        return _BAD
    return tuple(keys)


def _object_key(problems, where, item):
    """One object key table, or ``_BAD``."""
    if not isinstance(item, dict):
        problems.append(f"{where} must be a table like {{ frame = 1, translate = [...], rotate = [...], scale = 1.0 }}")
        return _BAD
    _unknown_keys(problems, item, OBJECT_KEY_KEYS, f"{where}.")
    if "frame" not in item:
        problems.append(f"{where}.frame is required")
        frame = _BAD
    else:
        frame = _check_int(problems, f"{where}.frame", item["frame"], -MAX_FRAME_NUMBER, MAX_FRAME_NUMBER)
    channels = _transform_channels(problems, where, item)
    if _BAD in (frame, channels):
        return _BAD
    translate, rotate, scale = channels
    return ObjectKey(frame=frame, translate=translate, rotate=rotate, scale=scale)


def _check_object_meshes(problems, meshes, frames) -> None:
    """Every object's mesh file exists; for a sequence, on every rendered frame.

    ``meshes`` is ``[(object index, absolute template), ...]``. Each distinct file or
    template is looked at once, however many objects share it. Sequences need valid
    ``frames`` and are skipped otherwise (that problem is reported).
    """
    users = {}
    for i, mesh in meshes:
        users.setdefault(mesh, []).append(i)
    for mesh, indices in users.items():
        obj = SceneObject(name=f"object {indices[0]}", mesh=mesh)  # for its mesh_path()
        where = f"[[object]][{indices[0]}].mesh"
        shared = f" (used by {len(indices)} objects)" if len(indices) > 1 else ""
        if not obj.is_sequence:
            if not _is_file(obj.mesh_path(0)):
                problems.append(f"{where}: file not found: {obj.mesh_path(0)}{shared}")
        elif frames is not _BAD:
            missing = [f for f in frames if not _is_file(obj.mesh_path(f))]
            if missing:
                problems.append(
                    f"{where}: sequence {mesh!r} has no file for {len(missing)} of the {len(frames)} "
                    f"rendered frames: {_frame_ranges(missing)} (e.g. {obj.mesh_path(missing[0])}){shared}"
                )


def _check_object_scales(problems, objects, frames) -> None:
    """No object's interpolated scale is 0 in any component on a rendered frame.

    Keys are checked for 0 already; between keys a linear scale crosses 0 where it changes
    sign, and a Catmull-Rom one may overshoot through 0. The affine would be singular.
    """
    for i, obj in enumerate(objects):
        if obj is _BAD or not _scale_may_cross_zero(obj):
            continue
        first, last = obj.keys[0].frame, obj.keys[-1].frame
        flat = [f for f in frames if first < f < last and 0.0 in obj.channels_at(f)[2]]
        if flat:
            problems.append(
                f"[[object]][{i}] ({obj.name!r}): the interpolated scale is 0 in some component on frame(s) "
                f"{_frame_ranges(flat)}, which flattens the object; move or add keys so it does not cross 0 there"
            )


def _scale_may_cross_zero(obj) -> bool:
    """Whether ``obj``'s scale can be 0 between keys (so its frames need evaluating)."""
    scales = [k.scale for k in obj.keys]
    if obj.interpolation == "step" or len(set(scales)) <= 1:
        return False
    if obj.interpolation == "linear":
        return any(a * b < 0 for s0, s1 in zip(scales, scales[1:]) for a, b in zip(s0, s1))
    return True  # catmull-rom can overshoot


# --------------------------------------------------------------------------- [render]


def _render_ao_radius(problems, where, value):
    """A positive radius in scene units; inf (float or "inf") means sky light."""
    if value == "inf" or (isinstance(value, float) and value == math.inf):
        return math.inf
    if isinstance(value, float) and math.isnan(value):
        problems.append(f'{where} = nan: use a positive number of scene units, or "inf" for sky light')
        return _BAD
    return _check_number(problems, where, value, lo=0.0, lo_open=True)


def _render_albedo(problems, where, value):
    """"materials" (each material's Kd) or one grey value in [0, 1]."""
    if value == "materials":
        return value
    if isinstance(value, str):
        problems.append(f'{where} = {value!r}: use "materials" or a number in [0, 1]')
        return _BAD
    return _check_number(problems, where, value, lo=0.0, hi=1.0)


def _check_bool(problems, where, value):
    """true or false, or ``_BAD``."""
    if not isinstance(value, bool):
        problems.append(f"{where} must be true or false, not {_type_name(value)} {value!r}")
        return _BAD
    return value


RENDER_CHECKS = {
    "width": lambda p, w, v: _check_int(p, w, v, 1, MAX_WIDTH, "MAX_WIDTH"),
    "height": lambda p, w, v: _check_int(p, w, v, 1, MAX_HEIGHT, "MAX_HEIGHT"),
    "supersampling": lambda p, w, v: _check_int(p, w, v, 1, MAX_SUPERSAMPLING, "MAX_SUPERSAMPLING"),
    "tile": lambda p, w, v: _check_int(p, w, v, 1, MAX_TILE, "MAX_TILE"),
    "samples": lambda p, w, v: _check_int(p, w, v, 1, MAX_SAMPLES, "MAX_SAMPLES"),
    "sampler": lambda p, w, v: _check_choice(p, w, v, sampler_names()),
    "ao_radius": _render_ao_radius,
    "albedo": _render_albedo,
    "background": lambda p, w, v: _check_vec3(p, w, v, nonnegative=True),
    "seed": lambda p, w, v: _check_int(p, w, v, 0, MAX_SEED, "MAX_SEED"),
    "traversal": lambda p, w, v: _check_choice(p, w, v, TRAVERSALS),
    "pixel_jitter": _check_bool,
    "packets": _check_bool,
    "background_alpha": lambda p, w, v: _check_number(p, w, v, lo=0.0, hi=1.0),
    "passes": lambda p, w, v: _check_passes(p, w, v),
    "target_error": lambda p, w, v: _check_number(p, w, v, lo=0.0, hi=1.0),
    "max_samples": lambda p, w, v: _check_int(p, w, v, 1, MAX_SAMPLES, "MAX_SAMPLES"),
}


def _with_preset(problems, t, labels):
    """``t`` with its ``quality`` preset expanded (explicit keys win) and the defaults
    an error target implies (the ``sobol`` sampler, PASS_SAMPLES per pass); None if
    the preset name is bad."""
    from rayfarm.kernels.adaptive import PASS_SAMPLES, QUALITY_PRESETS

    t = dict(t)
    if "quality" in t:
        where = (labels or {}).get("quality", "[render].quality")
        name = _check_choice(problems, where, t.pop("quality"), QUALITY_PRESETS)
        if name is _BAD:
            return None
        t = {**QUALITY_PRESETS[name], **t}
    target = t.get("target_error")
    if isinstance(target, (int, float)) and not isinstance(target, bool) and target > 0:
        t.setdefault("sampler", "sobol")
        t.setdefault("samples", PASS_SAMPLES)
    return t


def _check_error_target(problems, settings, given, labels) -> None:
    """The combinations an error target rules out (each is a spec error)."""
    from rayfarm.kernels.adaptive import BLOCKS
    from rayfarm.kernels.samplers import SAMPLERS

    def name(key):
        return (labels or {}).get(key, f"[render].{key}")

    if settings.target_error == 0:
        if "max_samples" in given:
            problems.append(f"{name('max_samples')} caps a render to an error target: set "
                            f"{name('target_error')} or {name('quality')}, or drop it")
        return
    sampler = SAMPLERS.get(settings.sampler)
    if sampler is not None and not sampler.extensible:
        why = ("is deterministic: its error is a bias that passes cannot estimate" if not sampler.random
               else "is fixed by its sample count, so passes cannot continue it")
        problems.append(f"{name('sampler')} = {settings.sampler!r} {why}; with an error target use "
                        f"sobol (the default with a target), cosine or uniform")
    if settings.max_samples < settings.samples * BLOCKS:
        problems.append(f"{name('max_samples')} = {settings.max_samples} is below one round of {BLOCKS} passes of "
                        f"{settings.samples} samples ({settings.samples * BLOCKS}): raise it or lower "
                        f"{name('samples')}")


def _render_settings(problems, t, labels=None):
    """``[render]`` into :class:`RenderSettings`; absent keys take its defaults.

    ``labels`` maps a key to the name problems call it by (default ``[render].key``).
    """
    given = t
    t = _with_preset(problems, t, labels)
    if t is None:
        return _BAD
    values, ok = {}, True
    for key, default in _render_defaults().items():
        if key not in t:
            values[key] = default
            continue
        check = RENDER_CHECKS.get(key)
        where = (labels or {}).get(key, f"[render].{key}")
        value = check(problems, where, t[key]) if check else t[key]
        ok = ok and value is not _BAD
        values[key] = value
    if not ok:
        return _BAD
    settings = RenderSettings(**values)
    _check_error_target(problems, settings, given, labels)
    return settings


def render_settings(table: dict, labels=None, source="render settings") -> RenderSettings:
    """A ``[render]``-style dict checked by the job spec's own rules (``render-still``
    uses this, so a still and a farm job accept the same values); else JobSpecError."""
    problems = []
    settings = _render_settings(problems, table, labels)
    if settings is not _BAD:
        _check_tiling(problems, settings)
    if problems:
        raise JobSpecError(problems, source=source)
    return settings


def _check_tiling(problems, render) -> None:
    """Tile count per frame and one tile's subpixel buffer within their caps."""
    count = _ceil_div(render.width, render.tile) * _ceil_div(render.height, render.tile)
    if count > MAX_TILES_PER_FRAME:
        problems.append(
            f"[render].tile = {render.tile} splits a {render.width}x{render.height} frame into {count} tiles; "
            f"at most {MAX_TILES_PER_FRAME} (MAX_TILES_PER_FRAME): use a larger tile"
        )
    k = render.supersampling
    sub = min(render.tile, render.width) * min(render.tile, render.height) * k * k
    if sub > MAX_TILE_SUBPIXELS:
        problems.append(
            f"[render].tile = {render.tile} with supersampling {k} gives {sub} subpixels per tile; "
            f"at most {MAX_TILE_SUBPIXELS} (MAX_TILE_SUBPIXELS): use a smaller tile"
        )


def _check_job_tiles(problems, render, frames) -> None:
    """The whole job's tile count within MAX_TILES_PER_JOB (expansion memory and Redis)."""
    per_frame = _ceil_div(render.width, render.tile) * _ceil_div(render.height, render.tile)
    total = per_frame * len(frames)
    if total > MAX_TILES_PER_JOB:
        problems.append(
            f"the job expands into {total:,} tiles ({len(frames)} frames x {per_frame} tiles); "
            f"at most {MAX_TILES_PER_JOB:,} (MAX_TILES_PER_JOB): use a larger tile or split the job"
        )


def _ceil_div(a: int, b: int) -> int:
    """ceil(a / b) for positive ints."""
    return -(-a // b)


# --------------------------------------------------------------------------- [bvh]


def _bvh_settings(problems, t):
    """``[bvh]``: builder name from the registry, the bin count and the device layout."""
    builder = _check_choice(problems, "[bvh].builder", t.get("builder", DEFAULT_BUILDER), builder_names())
    bins = _check_int(problems, "[bvh].bins", t.get("bins", DEFAULT_BINS), MIN_BINS, MAX_BINS, "MAX_BINS")
    layout = _check_choice(problems, "[bvh].layout", t.get("layout", DEFAULT_LAYOUT), layout_names())
    if _BAD in (builder, bins, layout):
        return _BAD
    return {"builder": builder, "bins": bins, "layout": layout}


# --------------------------------------------------------------------------- [output]


def _check_passes(problems, where, value):
    """A list of AOV pass names (:mod:`rayfarm.passes`), each once: their canonical tuple,
    or ``_BAD`` naming the valid ones."""
    from rayfarm.passes import PASS_NAMES, canonical, unknown

    if not isinstance(value, list) or not all(isinstance(v, str) for v in value):
        problems.append(f"{where} must be a list of pass names ({', '.join(PASS_NAMES)}), not {_short(value)}")
        return _BAD
    bad = unknown(value)
    for name in bad:
        close = difflib.get_close_matches(name, PASS_NAMES, n=1)
        hint = f"; did you mean {close[0]!r}?" if close else ""
        problems.append(f"{where}: unknown pass {name!r}; the passes are {', '.join(PASS_NAMES)}{hint}")
    twice = sorted({v for v in value if value.count(v) > 1})
    if twice:
        problems.append(f"{where} names {', '.join(map(repr, twice))} more than once")
    return _BAD if bad or twice else canonical(value)


def _output_options(problems, t) -> dict:
    """``[output]``: ``exr`` ("float" or "half") and ``overwrite`` (true or false)."""
    options = dict(OUTPUT_DEFAULTS)
    checks = {"exr": lambda v: _check_choice(problems, "[output].exr", v, EXR_PRECISIONS),
              "overwrite": lambda v: _check_bool(problems, "[output].overwrite", v)}
    for key, check in checks.items():
        if key in t and check(t[key]) is not _BAD:
            options[key] = t[key]
    return options


# --------------------------------------------------------------------------- [camera]


def _camera_track(problems, t):
    """``[camera]`` into a :class:`CameraTrack`."""
    fov = _check_number(problems, "[camera].fov", t.get("fov", _camera_default("fov")),
                        lo=0.0, hi=180.0, lo_open=True, hi_open=True)
    up = _check_vec3(problems, "[camera].up", t.get("up", list(_camera_default("up"))))
    if up is not _BAD and not any(up):
        problems.append("[camera].up must not be the zero vector")
        up = _BAD
    interpolation = _check_choice(
        problems, "[camera].interpolation", t.get("interpolation", DEFAULT_INTERPOLATION), INTERPOLATIONS
    )
    keys = _camera_keys(problems, t)
    if _BAD in (fov, up, interpolation, keys):
        return _BAD
    return CameraTrack(keys=keys, fov=fov, up=up, interpolation=interpolation)


def _camera_keys(problems, t):
    """``[camera].keys``: an array of {frame, position, look_at} tables, distinct frames."""
    example = "[{ frame = 1, position = [0.0, 110.0, 220.0], look_at = [5.0, 35.0, 0.0] }]"
    value = _required(problems, t, "camera", "keys", example)
    if value is _BAD:
        return _BAD
    if not isinstance(value, list) or not value:
        problems.append(f"[camera].keys must be a non-empty array of tables, e.g. keys = {example}")
        return _BAD
    if len(value) > MAX_CAMERA_KEYS:
        problems.append(f"[camera].keys has {len(value)} keys; at most {MAX_CAMERA_KEYS} (MAX_CAMERA_KEYS)")
        return _BAD
    keys = [_camera_key(problems, i, item) for i, item in enumerate(value)]
    if _BAD in keys:
        return _BAD
    frames = [k.frame for k in keys]
    dupes = sorted({f for f in frames if frames.count(f) > 1})
    if dupes:
        problems.append(f"[camera].keys: more than one key on frame(s) {dupes}")
        return _BAD
    return tuple(keys)


def _camera_key(problems, i, item):
    """One key table, or ``_BAD``."""
    where = f"[camera].keys[{i}]"
    if not isinstance(item, dict):
        problems.append(f"{where} must be a table like {{ frame = 1, position = [...], look_at = [...] }}")
        return _BAD
    _unknown_keys(problems, item, CAMERA_KEY_KEYS, f"{where}.")
    missing = [k for k in CAMERA_KEY_KEYS if k not in item]
    for k in missing:
        problems.append(f"{where}.{k} is required")
    if missing:
        return _BAD
    frame = _check_int(problems, f"{where}.frame", item["frame"], -MAX_FRAME_NUMBER, MAX_FRAME_NUMBER)
    position = _check_vec3(problems, f"{where}.position", item["position"])
    look_at = _check_vec3(problems, f"{where}.look_at", item["look_at"])
    if _BAD in (frame, position, look_at):
        return _BAD
    return CameraKey(frame=frame, position=position, look_at=look_at)


def _check_frames_in_span(problems, frames, track) -> None:
    """Every rendered frame inside the keys' span, with a usable camera on it."""
    if _frames_outside(problems, frames, *track.span):
        return
    degenerate = []
    for frame in frames:
        reason = camera_problem(track.camera_at(frame))
        if reason:
            degenerate.append((frame, reason))
    for frame, reason in degenerate[:MAX_REPORTED_FRAMES]:
        problems.append(f"[camera] on frame {frame}: {reason}")
    if len(degenerate) > MAX_REPORTED_FRAMES:
        problems.append(f"[camera]: {len(degenerate) - MAX_REPORTED_FRAMES} more frames with a degenerate camera")


def _frames_outside(problems, frames, first, last) -> bool:
    """Report the frames outside the keys' span ``first..last``; whether there were any."""
    outside = [f for f in frames if not first <= f <= last]
    if outside:
        problems.append(
            f"[job].frames: {_frame_list(outside)} outside the camera keys' span {first}..{last}; "
            "add camera keys or shorten the frame range"
        )
    return bool(outside)


def camera_problem(camera: Camera):
    """Why ``camera`` has no well-defined basis (a message), or None when it is fine."""
    p = [float(x) for x in camera.position]
    look = [float(x) for x in camera.look_at]
    f = [a - b for a, b in zip(look, p)]
    f_len = math.sqrt(sum(x * x for x in f))
    if not math.isfinite(f_len):  # NaN, Inf, or an interpolated key overflowing float64
        return f"position {tuple(p)} to look_at {tuple(look)} is not a finite distance"
    if f_len == 0.0:
        return f"position {tuple(p)} equals look_at, so there is no view direction"
    up = [float(x) for x in camera.up]
    cross = [f[1] * up[2] - f[2] * up[1], f[2] * up[0] - f[0] * up[2], f[0] * up[1] - f[1] * up[0]]
    up_len = math.sqrt(sum(x * x for x in up))
    if math.sqrt(sum(x * x for x in cross)) <= MIN_UP_SINE * f_len * up_len:
        return f"up {tuple(up)} is parallel to the view direction; pick another up vector"
    if not 0.0 < float(camera.fov) < 180.0:
        return f"fov {camera.fov} is outside (0, 180)"
    return None


def _frame_ranges(frames) -> str:
    """Every frame of a sorted list, compactly in the ``[job].frames`` syntax: '3-4, 7, 10-20x2'."""
    pieces, i = [], 0
    while i < len(frames):
        j = i + 1
        if j < len(frames):
            step = frames[j] - frames[i]
            while j + 1 < len(frames) and frames[j + 1] - frames[j] == step:
                j += 1
        if j - i >= 2:  # three or more evenly spaced frames
            pieces.append(f"{frames[i]}-{frames[j]}" + (f"x{step}" if step != 1 else ""))
            i = j + 1
        else:
            pieces.append(str(frames[i]))
            i += 1
    return ", ".join(pieces)


def _frame_list(frames) -> str:
    """'frames 49, 50' or 'frames 49, 50, 51, ... (12 frames)'."""
    shown = ", ".join(str(f) for f in frames[:MAX_REPORTED_FRAMES])
    more = f", ... ({len(frames)} frames)" if len(frames) > MAX_REPORTED_FRAMES else ""
    return f"frame{'s' if len(frames) > 1 else ''} {shown}{more} {'are' if len(frames) > 1 else 'is'}"


# --------------------------------------------------------------------------- output paths


def _check_output_paths(problems, template, name, frames, root: Path) -> None:
    """Every frame's output inside ``root`` after resolution, one distinct file per frame."""
    rels = [template.format(name=name, frame=f) for f in frames]
    if len(set(rels)) != len(rels):
        problems.append(
            f"[job].output = {_short(template)} gives the same file for several frames; include {{frame}}"
        )
        return
    absolute = [r for r in rels if os.path.isabs(r) or Path(r).drive]
    if absolute:
        problems.append(f"[job].output = {_short(template)} is absolute; output paths are relative to the output root {root}")
        return
    if Path(rels[0]).name in ("", ".", ".."):
        problems.append(f"[job].output = {_short(template)} must end in a file name")
        return
    if root.exists() and not root.is_dir():
        problems.append(f"the output root {root} is not a directory")
        return
    too_long = [r for r in (rels[0], rels[-1]) if _path_too_long(root / r)]
    if too_long:
        problems.append(
            f"[job].output = {_short(template)} gives a path too long for the filesystem: {_short(too_long[0])} "
            f"(at most {MAX_NAME_BYTES} bytes per name with its extension, {MAX_PATH_BYTES} in all)"
        )
        return
    parents = {}
    for rel in rels:  # resolve each distinct directory once: symlinks count, not just ".."
        parent = str(Path(rel).parent)
        if parent not in parents:
            parents[parent] = (root / parent).resolve()
    escaping = sorted(p for p, resolved in parents.items() if not resolved.is_relative_to(root))
    if escaping:
        problems.append(
            f"[job].output = {_short(template)} leaves the output root {root} (via {escaping[0]!r}); "
            "output paths must stay inside --out-root"
        )


def _path_too_long(base: Path) -> bool:
    """Whether ``base`` + the longest extension breaks the name or path length limit."""
    longest_ext = max(len(e) for e in OUTPUT_EXTENSIONS)
    parts = list(base.parts)
    parts[-1] += "x" * longest_ext
    if any(len(p.encode("utf-8")) > MAX_NAME_BYTES for p in parts):
        return True
    return len(str(base).encode("utf-8")) + longest_ext > MAX_PATH_BYTES


def _short(value, limit=80) -> str:
    """repr of ``value``, cut in the middle when long, for one-line messages."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[:limit // 2]}...{text[-limit // 2:]}"
