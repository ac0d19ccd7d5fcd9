"""Test helpers for the farm: tiny jobs, a numpy stand-in renderer, in-process runs.

The stand-in renderer is deterministic per subpixel (a function of the frame, the
camera and the global subpixel position, never of the tile), so any tiling must
give the same frame as rendering the whole frame as one tile. It lives here, in the
tests, never in shipped code. Run as a module it is a worker process:
``python -m tests.scheduler.farm_helpers URL [--delay S] [--lease S] [--poison F:I]``.
"""

import argparse
import hashlib
import os
import sys
import threading
import time
from pathlib import Path

import numpy as np

from rayfarm import queue as q
from rayfarm.kernels.settings import RenderSettings, Tile
from rayfarm.scheduler.service import Scheduler
from rayfarm.worker.loop import Prepared, Worker

# Two triangles of a floor and one upright: enough for load_mesh and a blob.
TINY_OBJ = """v -1 0 -1
v 1 0 -1
v 1 0 1
v -1 0 1
v 0 0 0
v 0 1 0
v 0.5 0 0
f 1 2 3
f 1 3 4
f 5 6 7
"""


def reference_downsample(rgba, k):
    """The test's own box filter: float64 mean of each k x k block, as float32."""
    a = np.asarray(rgba, dtype=np.float64)
    h, w = a.shape[0] // k, a.shape[1] // k
    return a.reshape(h, k, w, k, a.shape[2]).mean(axis=(1, 3)).astype(np.float32)


def write_scene(tmp_path: Path, name="tiny.obj", text=TINY_OBJ) -> Path:
    """A tiny OBJ on disk."""
    path = Path(tmp_path) / name
    path.write_text(text)
    return path


def job_data(mesh="tiny.obj", name="t", frames="1-3", width=24, height=16, k=2, tile=8, samples=2,
             priority=50, builder="sweep") -> dict:
    """A parsed-TOML job spec dict for a tiny render."""
    return {
        "job": {"name": name, "frames": frames, "priority": priority, "output": "out/{name}/f_{frame:04d}"},
        "scene": {"mesh": mesh},
        "render": {"width": width, "height": height, "supersampling": k, "tile": tile, "samples": samples,
                   "sampler": "cosine", "ao_radius": 2.0},
        "bvh": {"builder": builder},
        "camera": {"fov": 45.0, "interpolation": "linear", "keys": [
            {"frame": 1, "position": [0.0, 1.0, 3.0], "look_at": [0.0, 0.3, 0.0]},
            {"frame": 5, "position": [1.5, 1.0, 2.5], "look_at": [0.0, 0.3, 0.0]},
        ]},
    }


def make_job(tmp_path, **kw):
    """A validated Job (rayfarm.scene.jobspec) for a tiny scene under ``tmp_path``."""
    from rayfarm.scene.jobspec import parse_job

    write_scene(tmp_path)
    return parse_job(job_data(**kw), base_dir=tmp_path, out_root=tmp_path)


def standin_pixels(meta: dict, frame: int, tile: Tile) -> np.ndarray:
    """The stand-in image of ``tile``: float32 (h*k, w*k, 4), a function of global subpixels."""
    k = int(meta["settings"]["supersampling"])
    cam = meta["cameras"][str(frame)]
    ys = np.arange(tile.y0 * k, (tile.y0 + tile.h) * k, dtype=np.float64)[:, None]
    xs = np.arange(tile.x0 * k, (tile.x0 + tile.w) * k, dtype=np.float64)[None, :]
    px = cam["position"][0] + 0.1 * frame
    r = 0.5 + 0.5 * np.sin(0.37 * xs + 0.11 * ys + px)
    g = 0.5 + 0.5 * np.cos(0.23 * xs * ys / (1 + ys) + frame)
    b = (xs + 3 * ys) / (4.0 * k * (meta["settings"]["width"] + meta["settings"]["height"]))
    a = np.ones_like(r + g)
    return np.stack(np.broadcast_arrays(r, g, b, a), axis=-1).astype(np.float32)


class StandInRenderer:
    """Numpy renderer for queue tests: records what it rendered; can poison or be slow."""

    def __init__(self, delay_s=0.0, poison=(), record=None):
        self.delay_s = delay_s
        self.poison = set(poison)  # {(frame, index)} that raise
        self.rendered = [] if record is None else record  # (job, frame, x0, y0)
        self.lock = threading.Lock()

    def prepare(self, meta, blobs, mesh_ids=None):
        """The 'scene' is just its verified hash; one 'build' per scene."""
        return Prepared(hashlib.sha256(b"".join(blobs)).hexdigest(), f"standin:{meta['bvh_field']}",
                        {"builds": 1, "build_seconds": 0.001, "wait_seconds": 0.0}, 0.001)

    def render(self, handle, meta, frame, tile):
        """Stand-in pixels after an optional delay; raises for poisoned tiles."""
        index = _tile_index(meta, tile)
        if (frame, index) in self.poison:
            raise RuntimeError(f"poisoned tile {frame}:{index}")
        if self.delay_s:
            time.sleep(self.delay_s)
        with self.lock:
            self.rendered.append((meta["id"], frame, tile.x0, tile.y0))
        rgba = standin_pixels(meta, frame, tile)
        return rgba, {"rays": rgba.shape[0] * rgba.shape[1]}

    def held_keys(self):
        return []


def _tile_index(meta, tile) -> int:
    """The index of ``tile`` in its frame's row-major split."""
    s = meta["settings"]
    per_row = -(-s["width"] // s["tile"])
    return (tile.y0 // s["tile"]) * per_row + tile.x0 // s["tile"]


def standin_reference(meta: dict, frame: int) -> np.ndarray:
    """Single-process reference: the whole frame as one stand-in tile, box-downsampled."""
    s = RenderSettings.from_dict(meta["settings"])
    full = standin_pixels(meta, frame, Tile(0, 0, s.width, s.height))
    return reference_downsample(full, s.supersampling)


def npy_writer(rgba, base, metadata, output=None):
    """Frame writer for stand-in tests: .npy, written to a temp name then renamed
    (``output``, the job's [output] options, is not used)."""
    base = Path(base)
    base.parent.mkdir(parents=True, exist_ok=True)
    tmp = base.with_name(base.name + ".tmp.npy")
    np.save(tmp, rgba)
    final = base.with_suffix(".npy")
    os.replace(tmp, final)
    return [final]


def connect(url):
    """A bytes-mode client for ``url``."""
    from rayfarm.redisconn import connect as _connect

    return _connect(url)


def run_farm(url, job_ids, workers, out_root, lease_s=5.0, write_frame=npy_writer, timeout_s=60.0,
             schedulers=1, worker_kw=None, worker_kws=None):
    """Run scheduler(s) in this thread and ``workers`` (renderers) in threads until the jobs
    settle; ``worker_kw`` goes to every Worker, ``worker_kws[i]`` to the i-th one too."""
    stop = threading.Event()
    threads, wobjs = [], []
    for i, renderer in enumerate(workers):
        w = Worker(connect(url), renderer, worker_id=f"w{i}", lease_s=lease_s, stop=stop, poll_s=0.01,
                   downsample=reference_downsample, **(worker_kw or {}), **((worker_kws or {})[i] if worker_kws else {}))
        wobjs.append(w)
        threads.append(threading.Thread(target=w.run, daemon=True))
    scheds = [Scheduler(connect(url), out_root=out_root, lease_s=lease_s, write_frame=write_frame,
                        scheduler_id=f"s{i}") for i in range(schedulers)]
    farm = q.FarmQueue(connect(url))
    for t in threads:
        t.start()
    deadline = time.monotonic() + timeout_s
    try:
        while time.monotonic() < deadline:
            for s in scheds:
                s.step()
            if all(farm.state(j) in q.SETTLED_STATES for j in job_ids):
                break
            time.sleep(0.01)
        else:
            raise AssertionError(f"jobs did not settle in {timeout_s}s: {[farm.progress(j) for j in job_ids]}")
    finally:
        stop.set()
        for t in threads:
            t.join(timeout=10)
    return scheds, wobjs


def main(argv=None) -> int:
    """A stand-in worker process (for kill -9 tests)."""
    ap = argparse.ArgumentParser()
    ap.add_argument("url")
    ap.add_argument("--delay", type=float, default=0.0)
    ap.add_argument("--lease", type=float, default=5.0)
    ap.add_argument("--id", default=None)
    args = ap.parse_args(argv)
    from rayfarm.worker.commands import install_stop_handlers

    stop = threading.Event()
    install_stop_handlers(stop)
    w = Worker(connect(args.url), StandInRenderer(delay_s=args.delay), worker_id=args.id, lease_s=args.lease,
               stop=stop, poll_s=0.01, downsample=reference_downsample)
    w.run()
    return 0



def run_opencl_worker(url, job_ids, out_root, cache_dir, timeout_s=120.0, worker_id="real-w"):
    """One real worker (OpenCL on PoCL, its BVH cache in ``cache_dir``) in a thread and a
    scheduler in this thread, until every job in ``job_ids`` settles or ``timeout_s`` passes."""
    from rayfarm.worker.renderer import OpenCLRenderer

    client = connect(url)
    farm = q.FarmQueue(client)
    worker = Worker(connect(url), OpenCLRenderer(cache_dir=cache_dir, redis_client=client),
                    worker_id=worker_id, poll_s=0.01)
    thread = threading.Thread(target=worker.run, daemon=True)
    thread.start()
    sched = Scheduler(client, out_root=out_root)
    try:
        deadline = time.monotonic() + timeout_s
        while any(farm.state(j) not in q.SETTLED_STATES for j in job_ids) and time.monotonic() < deadline:
            sched.step(block_s=0.02)
    finally:
        worker.stop.set()
        thread.join(60)


def single_process_frames(job) -> dict:
    """frame -> float32 (H, W, 4): each frame of ``job`` rendered as one tile in this
    process through the render pipeline, box-downsampled: the farm's reference (with an
    error target, (H, W, 5): the last channel is each pixel's error estimate)."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.downsample import box_downsample
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.kernels.settings import Tile
    from rayfarm.scene.instancing import load_scene

    meshes, layout = load_scene(job)
    scene = prepare_scene(None, meshes, lambda m: build_bvh(m.local, job.bvh["builder"], job.bvh["bins"]))
    s = job.render
    out = {}
    for f in job.frames:
        rgba, _ = scene.render(layout, job.camera_at(f), s, Tile(0, 0, s.width, s.height), f)
        out[f] = box_downsample(rgba, s.supersampling)
    return out

if __name__ == "__main__":
    sys.exit(main())
