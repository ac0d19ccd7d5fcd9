"""What ``rayfarm tradeoff`` writes: the report folder, and its one JSON object.

The folder (``--out``, default ``tradeoff-<job name>/``) holds:

* ``tradeoff.md``: the short report (recommendation, reference, front, every row,
  builder / traversal times, how the numbers were made);
* ``tradeoff.csv``: one line per configuration (:data:`CSV_COLUMNS`);
* ``tradeoff.json``: the object :func:`study_json` gives (also ``--json``'s line);
* ``pareto.png``: log-log RMSE against predicted seconds per frame, front ringed;
* ``errors.png``: the reference, and |image - reference| × ``ERROR_GAIN`` of the job's
  settings and of the recommended ones; ``reference.png``: the reference as an sRGB image.

It is written into a temporary folder beside the target and renamed into place, so a
reader never sees a half-written report. An existing folder is replaced only if it is a
previous report (it holds :data:`MARKER`) or empty: ``--out`` naming some other folder
is refused rather than deleted.
"""

import csv
import datetime
import io
import json
import os
import shutil
import tempfile
from pathlib import Path

import numpy as np

from rayfarm.errors import OutputError
from rayfarm.tradeoff import plot
from rayfarm.tradeoff.recommend import describe, summary

MARKER = ".rayfarm-tradeoff"  # names a folder as a report this command may replace
ERROR_GAIN = 8.0  # error maps: white is an AO error of 1/8 or more
CSV_COLUMNS = ("sampler", "samples", "used", "supersampling", "seconds", "rays", "mrays_per_s", "rmse", "bias",
               "p99", "predicted_seconds_per_frame", "predicted_seconds_per_job", "pareto", "current")


def default_out(job_name: str) -> Path:
    """``tradeoff-<job name>`` in the current directory."""
    return Path(f"tradeoff-{job_name}")


def check_out(out: Path) -> None:
    """Refuse, before any rendering, a target that cannot be (re)placed."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"--out {out} exists and is not a folder")
    if out.is_dir() and any(out.iterdir()) and not (out / MARKER).exists():
        raise OutputError(f"--out {out} is a folder that is not a tradeoff report; "
                          "name a new or empty folder (it would be replaced)")


def write_report(study, out: Path, command: str) -> Path:
    """Write every file of the report into a temporary folder, then move it to ``out``."""
    out = Path(out)
    check_out(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{out.name}.", dir=out.parent))
    try:
        _write_files(study, tmp, command, out)
        _swap_in(tmp, out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out


def _write_files(study, folder: Path, command: str, out: Path) -> None:
    """All of the report's files, in ``folder``."""
    from rayfarm.kernels.stillio import write_still

    (folder / "tradeoff.csv").write_text(csv_text(study.rows))
    (folder / "tradeoff.md").write_text(markdown(study, command))
    (folder / "tradeoff.json").write_text(json.dumps(study_json(study, out), indent=1) + "\n")
    pareto_plot(study, folder / "pareto.png")
    ref = study.reference.image
    plot.error_sheet(ref[..., 0], list(study.maps.items()), ERROR_GAIN, folder / "errors.png")
    write_still(ref.astype(np.float32), folder / "reference.png")
    (folder / MARKER).write_text("written by rayfarm tradeoff; the command replaces this folder\n")


def _swap_in(tmp: Path, out: Path) -> None:
    """Rename ``tmp`` to ``out``; an old report is moved aside first and then deleted."""
    if not out.exists():
        os.rename(tmp, out)
        return
    old = Path(tempfile.mkdtemp(prefix=f".{out.name}.old.", dir=out.parent))
    os.rename(out, old / out.name)
    os.rename(tmp, out)
    shutil.rmtree(old, ignore_errors=True)


# ------------------------------------------------------------------------ JSON


def study_json(study, out) -> dict:
    """The command's one JSON object (``--json``; also ``tradeoff.json``)."""
    rec, row = study.recommendation, study.recommended
    return {
        "reference_stderr": study.reference.stderr,
        "rows": study.rows,
        "pareto": list(study.front),
        "recommended": {k: row[k] for k in ("sampler", "samples", "supersampling")},
        "predicted_rmse": row["rmse"],
        "predicted_seconds_per_frame": row["predicted_seconds_per_frame"],
        "predicted_seconds_per_job": row["predicted_seconds_per_job"],
        "recommended_index": rec.index,
        "met": rec.met,
        "goal": rec.goal,
        "limit": rec.limit,
        "current": study.current,
        "summary": summary(study.rows, rec),
        "job": study.name,
        "frame": study.frame,
        "scale": study.scale,
        "width": study.width,
        "height": study.height,
        "full_width": study.full_width,
        "full_height": study.full_height,
        "frames": study.frames,
        "reference": reference_json(study.reference),
        "builders": study.builders,
        "quick": study.quick,
        "seconds": study.seconds,
        "out": str(out),
    }


def reference_json(ref) -> dict:
    """The reference's description (not its pixels)."""
    return {"sampler": "fibonacci", "supersampling": ref.supersampling, "samples_per_subpixel": ref.per_subpixel,
            "seeds": list(ref.seeds), "rays_per_pixel": ref.rays_per_pixel, "seconds": ref.seconds,
            "stderr": ref.stderr}


# ------------------------------------------------------------------ CSV, plot


def csv_text(rows) -> str:
    """The rows as CSV, :data:`CSV_COLUMNS` in that order."""
    buf = io.StringIO()
    writer = csv.DictWriter(buf, CSV_COLUMNS, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    writer.writerows(rows)
    return buf.getvalue()


def pareto_plot(study, path: Path) -> None:
    """RMSE against predicted seconds per full-size frame; front, current and recommended ringed."""
    panel = dict(x_key="predicted_seconds_per_frame", y_key="rmse", title="rmse vs reference",
                 xlabel="predicted seconds per frame", floor=study.reference.stderr)
    rings = [(study.front, (0, 0, 0), 9), ([study.current], (120, 120, 120), 15),
             ([study.recommendation.index], (0, 0, 0), 17)]
    title = f"{study.name} frame {study.frame} at {study.width}x{study.height}"
    notes = ("small black rings - pareto front", "big black ring - recommended", "grey ring - current settings",
             "grey dashed line - reference standard error")
    plot.plot_tradeoff(study.rows, [panel], title, path, rings=rings, notes=notes)


# -------------------------------------------------------------------- markdown


def table(rows, columns) -> list:
    """Markdown table lines: ``columns`` = [(heading, row -> text)]."""
    lines = ["| " + " | ".join(h for h, _ in columns) + " |", "|" + "---|" * len(columns)]
    return lines + ["| " + " | ".join(cell(r) for _, cell in columns) + " |" for r in rows]


ROW_COLUMNS = [
    ("sampler", lambda r: r["sampler"]),
    ("samples", lambda r: str(r["samples"])),
    ("AO dirs traced", lambda r: str(r["used"])),
    ("k", lambda r: str(r["supersampling"])),
    ("seconds", lambda r: f"{r['seconds']:.3f}"),
    ("Mrays", lambda r: f"{r['rays'] / 1e6:.2f}"),
    ("Mrays/s", lambda r: f"{r['mrays_per_s']:.1f}"),
    ("RMSE", lambda r: f"{r['rmse']:.4f}"),
    ("bias", lambda r: f"{r['bias']:+.4f}"),
    ("p99 abs error", lambda r: f"{r['p99']:.4f}"),
]
PREDICTED_COLUMNS = [
    ("s / frame (predicted)", lambda r: f"{r['predicted_seconds_per_frame']:.3g}"),
    ("s / job (predicted)", lambda r: f"{r['predicted_seconds_per_job']:.3g}"),
]
BUILDER_COLUMNS = [
    ("builder", lambda r: r["builder"]),
    ("traversal", lambda r: r["traversal"]),
    ("BVH build s", lambda r: f"{r['build_seconds']:.3f}"),
    ("render s", lambda r: f"{r['seconds']:.3f}"),
    *PREDICTED_COLUMNS,
]


def _flag(study):
    """Column marking the recommended and the current rows."""
    def cell(row):
        marks = [m for m, on in (("recommended", row is study.recommended), ("current", row["current"])) if on]
        return ", ".join(marks)
    return ("", cell)


def markdown(study, command: str) -> str:
    """The short report."""
    now = datetime.datetime.now(datetime.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    columns = ROW_COLUMNS + PREDICTED_COLUMNS + [_flag(study)]
    lines = [f"# Speed vs accuracy: {study.name}, frame {study.frame}", "",
             f"`{command}` — {now}, {study.device}, {os.cpu_count()} CPUs, {study.seconds:.0f} s.", ""]
    lines += _recommendation_lines(study)
    lines += _method_lines(study)
    lines += ["", "## Pareto front", "", "The fastest configuration for each lower RMSE, fastest first.", ""]
    lines += table([study.rows[i] for i in study.front], columns)
    lines += ["", "## Every configuration", ""] + table(study.rows, columns)
    lines += ["", f"## BVH builder and traversal (time only, at {describe(study.recommended)})", "",
              "They change the time, not the image. The job's builder is "
              f"`{study.builder}` and traversal `{study.job_settings.traversal}`.", ""]
    lines += table(study.builders, BUILDER_COLUMNS)
    lines += ["", "![RMSE against predicted seconds per frame](pareto.png)", "",
              f"![reference and errors x{ERROR_GAIN:g}](errors.png)", ""]
    return "\n".join(lines)


def _recommendation_lines(study) -> list:
    """The recommendation, what it costs, and how it compares with the job's settings."""
    rec, row, cur = study.recommendation, study.recommended, study.rows[study.current]
    head = "## Recommendation" if rec.met else "## Recommendation: goal NOT met"
    lines = [head, "", summary(study.rows, rec) + ".", "",
             "```toml", "[render]", f'sampler = "{row["sampler"]}"', f"samples = {row['samples']}",
             f"supersampling = {row['supersampling']}", "```", "",
             f"Predicted: {row['predicted_seconds_per_frame']:.3g} s per frame, "
             f"{row['predicted_seconds_per_job']:.3g} s for the job's {study.frames} frame(s); RMSE {row['rmse']:.4f}.",
             f"The job's current settings ({describe(cur)}): {cur['predicted_seconds_per_frame']:.3g} s per frame, "
             f"RMSE {cur['rmse']:.4f}."]
    if not rec.met:
        lines += ["", "**No measured configuration meets the goal**; the closest one is named above. "
                  "Relax the goal, or try settings beyond the grid (more samples, a higher k)."]
    return lines


def _method_lines(study) -> list:
    """How the numbers were made, and what they do not include."""
    ref = study.reference
    return ["", "## How this was measured", "",
            f"Measured at {study.width}×{study.height} ({study.scale:g} × the job's {study.full_width}×"
            f"{study.full_height}) on frame {study.frame}, with the job's scene, camera, AO radius, traversal and "
            "seed, grey albedo 1 (a pixel is its AO, errors are in AO units 0..1), the whole frame as one tile, through "
            "the farm's pipeline. Seconds: best of a few renders, kernel enqueue to readback, after a warm-up "
            "(program builds excluded); rays: primary + AO rays traced.",
            "",
            f"Reference: fibonacci, k={ref.supersampling}, {ref.rays_per_pixel} AO directions per pixel "
            f"({ref.per_subpixel} per subpixel × seeds {' and '.join(map(str, ref.seeds))}, the mean of the two), "
            f"{ref.seconds:.1f} s. Its own RMS standard error, from the two seeds' difference |a − b|/2, is "
            f"{ref.stderr:.5f}: RMSEs within about 2× of it are limited by the reference. Errors are over the pixels "
            "the reference covers: RMSE, bias (mean of image − reference) and the 99th percentile of |error|. "
            f"The reference's k is above every measured k, so a low k's aliasing counts in its error.",
            "",
            "Predicted seconds are a **linear extrapolation in pixel count**: measured seconds × (full-size pixels / "
            f"measured pixels) per frame, × {study.frames} frame(s) for the job. They leave out BVH builds, program "
            "builds, per-tile and queueing costs, and assume one worker on this device.",
            "",
            "RMSE at this size against full size: at equal samples per pixel a pixel's sampling error does not "
            "depend on the resolution, so it carries over; only aliasing does, and at a reduced size more pixels "
            "straddle edges, so the RMSE measured here is if anything above the full-size one."]
