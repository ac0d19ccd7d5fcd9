"""The ``rayfarm devices`` and ``rayfarm render-still`` subcommands.

``render-still`` renders one frame in-process, tile by tile through the same
:func:`~rayfarm.kernels.render.render_tile` the farm uses, then downsamples (each
channel by its rule, :func:`rayfarm.passes.downsample`, as workers do) and writes one
EXR (with the ``--passes`` as extra channels) or PNG. The camera comes from ``--position/--look-at`` or from
a named entry of a cameras TOML (``--camera NAME --cameras FILE``, the format of
``shared/scenes/cameras.toml``, whose mesh paths are relative to the folder that
holds ``scenes/``). A camera entry's ``mesh`` and ``ao_radius`` are used unless
SCENE and ``--radius`` are given.
"""

import math
import os
import tomllib
from pathlib import Path

from rayfarm.bvh_cache.layouts import DEFAULT_LAYOUT, LAYOUT_NAMES
from rayfarm.errors import JobSpecError, SceneError
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.passes import PASS_NAMES
from rayfarm.scene.materials import STRICT_HELP

DEFAULTS = RenderSettings()


def register(subparsers) -> None:
    """Add ``devices`` and ``render-still`` to the CLI."""
    dev = subparsers.add_parser("devices", help="list OpenCL devices (index | platform | name | CUs)")
    dev.add_argument("--check", action="store_true",
                     help="also build and run a tiny kernel on the default device; exit 5 if it cannot")
    dev.add_argument("--packets", action="store_true",
                     help="with --check, also require the 16-ray packet kernels on it; exit 5 if it cannot run them")
    dev.set_defaults(func=cmd_devices)

    p = subparsers.add_parser("render-still", help="render one still image in-process")
    p.add_argument("scene", nargs="*", help="mesh file(s); default: the --camera entry's mesh")
    p.add_argument("--camera", help="camera name in --cameras FILE")
    p.add_argument("--cameras", help="cameras TOML (format of shared/scenes/cameras.toml)")
    p.add_argument("--position", type=float, nargs=3, metavar=("X", "Y", "Z"))
    p.add_argument("--look-at", type=float, nargs=3, metavar=("X", "Y", "Z"))
    p.add_argument("--up", type=float, nargs=3, metavar=("X", "Y", "Z"))
    p.add_argument("--fov", type=float, help="vertical field of view, degrees")
    p.add_argument("--width", type=int, default=DEFAULTS.width)
    p.add_argument("--height", type=int, default=DEFAULTS.height)
    p.add_argument("--supersampling", type=int, default=DEFAULTS.supersampling)
    p.add_argument("--samples", type=int, help=f"AO samples per subpixel (per pass with a target; "
                                                f"default {DEFAULTS.samples})")
    p.add_argument("--sampler", help=f"ring | ring-jittered | cosine | uniform | fibonacci | sobol "
                                     f"(default {DEFAULTS.sampler}, sobol with a target)")
    p.add_argument("--quality", help="draft | preview | final: an error target (docs/jobs.md)")
    p.add_argument("--target-error", type=float, help="render each pixel to this standard error (AO units)")
    p.add_argument("--max-samples", type=int, help="cap on AO samples per subpixel with a target")
    p.add_argument("--pixel-jitter", action="store_true", help="primary rays at random points of each subpixel")
    p.add_argument("--radius", type=float, help="AO radius in scene units (inf = sky light)")
    p.add_argument("--albedo", help="one grey value for everything (default: material Kd)")
    p.add_argument("--background", type=float, nargs=3, metavar=("R", "G", "B"), default=DEFAULTS.background)
    p.add_argument("--background-alpha", type=float,
                   help=f"alpha of pixels that miss, in [0, 1] (default {DEFAULTS.background_alpha:g}: "
                        "alpha is coverage; 1: opaque)")
    p.add_argument("--passes", help=f"AOV passes as extra EXR channels, comma-separated: {','.join(PASS_NAMES)}")
    p.add_argument("--seed", type=int, default=DEFAULTS.seed)
    p.add_argument("--frame", type=int, default=0, help="frame number (feeds the random hash)")
    p.add_argument("--tile", type=int, default=DEFAULTS.tile, help="tile edge in output pixels")
    p.add_argument("--traversal", default=DEFAULTS.traversal, help="closest-hit traversal: ordered | skip")
    p.add_argument("--no-packets", dest="packets", action="store_false",
                   help="trace one primary ray per work-item instead of 4x4 packets (the same image; for comparison)")
    p.add_argument("--device", help="OpenCL device index or name substring (default: PoCL CPU)")
    p.add_argument("--builder", default="sweep", help="BVH builder: sweep | binned | median")
    p.add_argument("--layout", default=DEFAULT_LAYOUT,
                   help=f"device BVH layout: {' | '.join(LAYOUT_NAMES)} (default {DEFAULT_LAYOUT}; seed: the "
                        "presentation's flat binary tree, walked by --traversal)")
    p.add_argument("-o", "--output", required=True, help="OUT.exr or OUT.png")
    p.add_argument("--strict", action="store_true", help=STRICT_HELP)
    p.add_argument("--exr", choices=("float", "half"), default="float",
                   help="EXR precision (default float; half clamps values beyond +-65504)")
    p.add_argument("--overwrite", action="store_true", help="replace OUT if it exists; default: refuse (exit 7)")
    p.set_defaults(func=cmd_render_still)


def cmd_devices(args) -> int:
    """Print one line per OpenCL device, marking the default (RAYFARM_DEVICE or PoCL's CPU)."""
    from rayfarm.errors import DeviceError
    from rayfarm.kernels import device as devmod

    devices = devmod.list_devices()
    try:
        default, problem = devmod.get_device(None), None
    except DeviceError as exc:  # a bad RAYFARM_DEVICE: still list what there is, then say so
        default, problem = None, exc
    for i, dev in enumerate(devices):
        mark = "*" if default is not None and dev.int_ptr == default.int_ptr else " "
        print(f"{mark} {i}: {devmod.describe(dev)}")
    if problem is not None:
        raise problem
    if args.check:
        devmod.check_device(default)
        print(f"check passed on {devmod.describe(default)}")
        problem = devmod.packets_problem(default)
        print(f"packets: {'off, ' + problem if problem else 'on'}")
        if problem and args.packets:
            raise DeviceError(problem)
    return 0


def load_camera_entry(cameras_file, name: str) -> dict:
    """The named entry of a cameras TOML, with ``mesh`` resolved to an absolute path.

    Raises :class:`JobSpecError` for anything wrong with the file or the entry, never
    another exception: unreadable or not UTF-8, not TOML, no such camera, or a key that
    is not what it should be (``position``, ``look_at``, ``up``: 3 finite numbers;
    ``fov``: a finite number; ``ao_radius``: a positive number or ``inf``, never NaN;
    ``mesh``: a path).
    """
    from rayfarm.scene.jobspec import loads_toml

    path = Path(cameras_file)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise JobSpecError(f"cannot read cameras file {path}: {exc}") from None
    table = loads_toml(text, source=f"cameras file {path}")
    if name not in table:
        raise JobSpecError(f"camera {name!r} is not in {path}; it has: {', '.join(table) or 'nothing'}")
    if not isinstance(table[name], dict):
        raise JobSpecError(f"camera {name!r} in {path} must be a table ([{name}]), not {table[name]!r}")
    entry = dict(table[name])
    missing = [k for k in ("position", "look_at") if k not in entry]
    if missing:
        raise JobSpecError(f"camera {name!r} in {path} lacks {', '.join(missing)}")
    wrong = _entry_problems(entry)
    if wrong:
        raise JobSpecError(wrong, source=f"camera {name!r} in {path}")
    if "mesh" in entry:
        # mesh paths are relative to the folder that holds scenes/, i.e. two up
        try:
            entry["mesh"] = str((path.resolve().parent.parent / entry["mesh"]).resolve())
        except (OSError, ValueError) as exc:  # e.g. an embedded NUL byte
            raise JobSpecError(f"mesh {entry['mesh']!r} is not a usable path: {exc}",
                               source=f"camera {name!r} in {path}") from None
    return entry


def _entry_problems(entry: dict) -> list:
    """What is wrong with a camera entry's values (TOML writes ``nan`` and ``inf`` too)."""
    from rayfarm.scene.jobspec import _short

    wrong = [f"{k} must be 3 numbers, got {_short(entry[k])}" for k in ("position", "look_at", "up")
             if k in entry and not _is_vec3(entry[k])]
    wrong += [f"{k} must be 3 finite numbers, got {entry[k]!r}" for k in ("position", "look_at", "up")
              if k in entry and _is_vec3(entry[k]) and not all(map(_is_finite, entry[k]))]
    if "fov" in entry and not (_is_number(entry["fov"]) and _is_finite(entry["fov"])):
        wrong.append(f"fov must be a number of degrees (finite), got {_short(entry['fov'])}")
    radius = entry.get("ao_radius", 1.0)
    if radius != "inf" and not (_is_number(radius) and radius > 0):  # NaN > 0 is false
        wrong.append(f'ao_radius must be a positive number, or inf (or "inf") for sky light, got {_short(radius)}')
    if "mesh" in entry and not (isinstance(entry["mesh"], str) and entry["mesh"].strip()):
        wrong.append(f"mesh must be a path, got {_short(entry['mesh'])}")
    return wrong


def _is_finite(value) -> bool:
    """A number that is a finite float (an integer too large for a float is not)."""
    try:
        return math.isfinite(value)
    except OverflowError:
        return False


def _is_number(value) -> bool:
    """An int or float (TOML's numbers), not a bool."""
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _is_vec3(value) -> bool:
    """A list of three numbers."""
    return isinstance(value, list) and len(value) == 3 and all(map(_is_number, value))


def _camera_and_entry(args):
    """(Camera, camera entry or {}) from --camera/--cameras or --position/--look-at."""
    from rayfarm.scene.camera import Camera

    _check_finite_options(args)
    entry = {}
    if args.camera:
        if not args.cameras:
            raise JobSpecError("--camera NAME needs --cameras FILE (e.g. ../shared/scenes/cameras.toml)")
        entry = load_camera_entry(args.cameras, args.camera)
    position = args.position or entry.get("position")
    look_at = args.look_at or entry.get("look_at")
    if position is None or look_at is None:
        raise JobSpecError("give --camera NAME --cameras FILE, or --position X Y Z and --look-at X Y Z")
    up = args.up or entry.get("up", (0.0, 1.0, 0.0))
    fov = args.fov if args.fov is not None else entry.get("fov", 50.0)
    camera = Camera(tuple(map(float, position)), tuple(map(float, look_at)), tuple(map(float, up)), float(fov))
    _check_camera(camera)
    return camera, entry


def _check_finite_options(args) -> None:
    """--position, --look-at, --up and --fov finite (argparse's float() takes 'nan' and 'inf')."""
    given = {"--position": args.position, "--look-at": args.look_at, "--up": args.up,
             "--fov": None if args.fov is None else [args.fov]}
    wrong = [f"{flag} {' '.join(map(str, values))}: must be finite (not nan or inf)"
             for flag, values in given.items() if values is not None and not all(map(math.isfinite, values))]
    if wrong:
        raise JobSpecError(wrong, source="render-still options")


def _check_camera(camera) -> None:
    """Reject cameras the convention cannot build a frame for (the job spec's rule)."""
    from rayfarm.scene.jobspec import camera_problem

    values = [*camera.position, *camera.look_at, *camera.up, camera.fov]
    problem = None if all(map(math.isfinite, values)) else "camera position, look_at, up and fov must be finite"
    problem = problem or camera_problem(camera)
    if problem:
        raise JobSpecError(problem, source="render-still options")


def _settings(args, entry) -> RenderSettings:
    """RenderSettings from the flags (radius falls back to the camera entry's ao_radius).

    Checked by the job spec's ``[render]`` rules, so a still accepts what a job does.
    """
    from rayfarm.scene.jobspec import render_settings

    radius = args.radius if args.radius is not None else entry.get("ao_radius", math.inf)
    albedo = "materials" if args.albedo in (None, "materials") else args.albedo
    try:
        albedo = float(albedo) if albedo != "materials" else albedo
    except ValueError:
        raise JobSpecError(f"--albedo must be a number or 'materials', got {args.albedo!r}",
                           source="render-still options") from None
    table = dict(
        width=args.width, height=args.height, supersampling=args.supersampling, tile=args.tile,
        ao_radius=radius, albedo=albedo, background=list(args.background), seed=args.seed,
        traversal=args.traversal, pixel_jitter=bool(args.pixel_jitter), packets=bool(args.packets),
    )
    # only the sampling options given, so a preset or a target can fill in the rest
    optional = dict(samples=args.samples, sampler=args.sampler, quality=args.quality,
                    target_error=args.target_error, max_samples=args.max_samples,
                    background_alpha=args.background_alpha, passes=_pass_list(args.passes))
    table.update({key: value for key, value in optional.items() if value is not None})
    labels = {key: "--" + key.replace("_", "-") for key in table}
    labels["ao_radius"] = "--radius"
    return render_settings(table, labels, source="render-still options")


def _still_metadata(args, output: Path, settings, camera, mesh, tiles: int, totals: dict) -> dict:
    """The still's ``rayfarm:*`` header: the keys a farm frame carries (:mod:`rayfarm.metadata`),
    with job ``render-still`` and the output file's stem as the name."""
    import hashlib

    from rayfarm.bvh_cache.builders import DEFAULT_BINS
    from rayfarm.metadata import STILL_JOB, camera_record, frame_metadata

    bvh = {"builder": args.builder, "bins": DEFAULT_BINS, "layout": args.layout}
    scene = hashlib.sha256(mesh.to_blob()).hexdigest()  # the hash the farm stores this mesh under
    return frame_metadata(STILL_JOB, output.stem, args.frame, settings.to_dict(), camera_record(camera), bvh, scene,
                          tiles, totals)


def _pass_list(text):
    """``--passes a,b`` as ["a", "b"] (None when not given)."""
    return None if text is None else [name.strip() for name in text.split(",") if name.strip()]


def cmd_render_still(args) -> int:
    """Load, build, upload, render, downsample, write; print one summary line."""
    from rayfarm.bvh_cache.builders import BUILDERS, build_bvh
    from rayfarm.kernels import device as devmod
    from rayfarm.kernels.pipeline import prepare_scene, render_tiles
    from rayfarm.kernels.render import check_settings
    from rayfarm.kernels.stillio import check_output_free, check_output_path, write_still
    from rayfarm.scene.instancing import SceneLayout
    from rayfarm.scene.mesh import load_mesh
    from rayfarm import passes
    from rayfarm.kernels.adaptive import ERROR_CHANNEL, error_summary

    output = check_output_path(args.output)
    check_output_free(output, args.overwrite)  # before any rendering
    camera, entry = _camera_and_entry(args)
    settings = _settings(args, entry)
    check_settings(settings)
    if settings.passes and output.suffix.lower() != ".exr":
        raise JobSpecError(f"--passes are EXR channels: write an .exr, not {output.name} (a PNG holds RGBA only)",
                           source="render-still options")
    if args.builder not in BUILDERS:
        raise JobSpecError(f"unknown BVH builder {args.builder!r}; choose one of {', '.join(BUILDERS)}")
    meshes = args.scene or ([entry["mesh"]] if "mesh" in entry else [])
    if not meshes:
        raise SceneError("no scene given: pass a mesh file, or --camera NAME whose entry names a mesh")
    mesh = load_mesh(meshes if len(meshes) > 1 else meshes[0], strict=args.strict)
    device = devmod.get_device(args.device or os.environ.get("RAYFARM_DEVICE"))
    if args.layout not in LAYOUT_NAMES:
        raise JobSpecError(f"unknown BVH layout {args.layout!r}; choose one of {', '.join(LAYOUT_NAMES)}")
    scene = prepare_scene(device, [mesh], lambda m: build_bvh(m.local, args.builder), args.builder,
                          bvh_layout=args.layout)
    layout = SceneLayout.single(mesh.content_hash(), [args.frame], len(mesh))
    image, stats = render_tiles(scene, layout, camera, settings, args.frame)
    names = passes.channel_names(settings.passes, settings.target_error)
    pixels = passes.downsample(image, settings.supersampling, names)
    quality = error_summary(pixels[..., ERROR_CHANNEL]) if settings.target_error > 0 else {}
    seconds = sum(s.seconds for s in stats)
    rays = sum(s.rays for s in stats)
    metadata = _still_metadata(args, output, settings, camera, mesh, len(stats),
                               {"seconds": seconds, "rays": rays, **quality})
    write_still(passes.file_pixels(pixels, names), output, metadata, exr=args.exr, overwrite=args.overwrite,
                channels=passes.file_channels(settings.passes))
    sampling = (f"error estimate rms {quality['error_rms']:.4f} mean {quality['error_mean']:.4f} "
                f"p95 {quality['error_p95']:.4f} (target {settings.target_error})" if quality
                else f"{stats[0].samples_per_hit} AO samples/hit")
    print(f"{output}: {settings.width}x{settings.height} k={settings.supersampling}, "
          f"{len(mesh)} triangles, {rays} rays in {seconds:.2f} s "
          f"({rays / max(seconds, 1e-9) / 1e6:.2f} Mrays/s), {sampling}")
    return 0
