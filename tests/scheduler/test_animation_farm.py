"""Animated jobs through the real farm: OpenCL workers (PoCL), a real Redis, EXR files.

* Invariance: every frame the farm writes equals, bit for bit, the single-process
  render of the whole frame as one tile (``prepare_scene(...).render`` + box_downsample),
  whatever the tiling and the number of workers.
* BVH counters: a mesh sequence builds once per distinct file content; a second job
  over the same meshes builds no bottom level (cache hits) but one top level per frame;
  ``render --json`` and ``status`` report ``tlas_builds``.
* Bad specs through ``rayfarm render``: exit 2, every problem named, nothing written.

The scene: a ground quad and one box mesh instanced twice, both instances moving,
rotating and scaling over the frames. Sizes are tiny (48x32, k = 2, 4 samples).
"""

import contextlib
import json
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rayfarm import queue as q
from rayfarm.scheduler.service import Scheduler
from rayfarm.scheduler.submit import submit_job
from tests.conftest import REPO
from tests.scene.test_instancing import BOX_OBJ, TETRA_OBJ, to_toml
from tests.scheduler.farm_helpers import connect

GROUND_OBJ = """v -3 0 -3
v 3 0 -3
v 3 0 3
v -3 0 3
f 1 3 2
f 1 4 3
"""

W, H, K, TILE, SAMPLES = 48, 32, 2, 16, 4  # 3 x 2 = 6 tiles per frame

# Two instances of box.obj; the second job moves them differently (other keys).
MOTION = [
    [{"name": "spinner", "mesh": "box.obj", "interpolation": "linear", "keys": [
        {"frame": 1, "translate": [-0.8, 0.35, 0.0], "rotate": [0.0, 0.0, 0.0], "scale": 0.35},
        {"frame": 3, "translate": [-0.4, 0.5, 0.3], "rotate": [0.0, 90.0, 20.0], "scale": [0.35, 0.5, 0.35]}]},
     {"name": "mover", "mesh": "box.obj", "interpolation": "catmull-rom", "keys": [
         {"frame": 1, "translate": [0.8, 0.3, -0.2], "rotate": [30.0, 0.0, 0.0], "scale": 0.3},
         {"frame": 2, "translate": [0.6, 0.45, 0.1], "rotate": [0.0, 30.0, 0.0], "scale": 0.3},
         {"frame": 3, "translate": [0.5, 0.3, 0.4], "rotate": [-30.0, 45.0, 0.0], "scale": 0.3}]}],
    [{"name": "spinner", "mesh": "box.obj", "keys": [
        {"frame": 1, "translate": [0.0, 0.6, -0.5], "rotate": [45.0, 45.0, 0.0], "scale": 0.4},
        {"frame": 3, "translate": [0.3, 0.4, 0.0], "rotate": [45.0, 135.0, 0.0], "scale": 0.4}]},
     {"name": "mover", "mesh": "box.obj", "interpolation": "step", "keys": [
         {"frame": 1, "translate": [-0.7, 0.25, 0.5], "scale": [0.25, 0.25, 0.5]},
         {"frame": 2, "translate": [-0.2, 0.25, 0.6], "rotate": [0.0, 0.0, 10.0], "scale": [0.25, 0.25, 0.5]}]}],
]


def rayfarm(*args, timeout=120):
    return subprocess.run([sys.executable, "-m", "rayfarm.cli", *args], cwd=REPO, capture_output=True,
                          text=True, timeout=timeout)


def job_spec(name="anim", frames="1-3", objects=None, mesh="ground.obj", tile=TILE) -> dict:
    """The spec of an animated job (or a static one with ``objects=[]``)."""
    data = {
        "job": {"name": name, "frames": frames, "output": "out/{name}/frame_{frame:04d}"},
        "scene": {"mesh": mesh} if mesh else {},
        "render": {"width": W, "height": H, "supersampling": K, "tile": tile, "samples": SAMPLES,
                   "sampler": "cosine", "ao_radius": 1.0},
        "camera": {"fov": 45.0, "interpolation": "linear", "keys": [
            {"frame": 1, "position": [0.0, 1.6, 3.2], "look_at": [0.0, 0.3, 0.0]},
            {"frame": 3, "position": [0.4, 1.5, 3.0], "look_at": [0.0, 0.3, 0.0]}]},
        "object": MOTION[0] if objects is None else objects,
    }
    if not data["scene"]:
        del data["scene"]
    if not data["object"]:
        del data["object"]
    return data


def write_job(tmp_path: Path, data: dict, files=None) -> Path:
    """The meshes (ground, box, plus ``files``) and the spec as TOML; returns the spec's path."""
    for rel, text in {"ground.obj": GROUND_OBJ, "box.obj": BOX_OBJ, **(files or {})}.items():
        (tmp_path / rel).write_text(text)
    path = tmp_path / f"{data['job']['name']}.toml"
    path.write_text(to_toml(data))
    return path


def load(path: Path, out_root: Path):
    from rayfarm.scene.jobspec import load_job

    return load_job(path, out_root=out_root)


def reference(job) -> dict:
    """frame -> float32 (H, W, 4): the whole frame as one tile in this process, box-downsampled."""
    from tests.scheduler.farm_helpers import single_process_frames

    return single_process_frames(job)


def check_frames(out_root: Path, name: str, ref: dict) -> None:
    """Every frame's EXR equals the reference bit for bit (and is not an empty frame)."""
    from rayfarm.scheduler.output import read_exr

    for f, expected in ref.items():
        got = read_exr(out_root / "out" / name / f"frame_{f:04d}.exr")
        assert got.dtype == np.float32 and got.shape == (H, W, 4)
        assert np.array_equal(got, expected), f"{name} frame {f}: max |diff| {np.abs(got - expected).max()}"


class RealFarm:
    """A scheduler in this thread and OpenCL workers in threads, on one Redis."""

    def __init__(self, url: str, out_root: Path):
        self.url, self.out_root = url, out_root
        self.client = connect(url)
        self.farm = q.FarmQueue(self.client)
        self.sched = Scheduler(self.client, out_root=out_root)
        self.workers, self.threads = [], []

    def add_worker(self, wid: str, cache_dir: Path):
        """Start a worker with its own renderer (memory tier) and disk cache, sharing Redis."""
        from rayfarm.worker.loop import Worker
        from rayfarm.worker.renderer import OpenCLRenderer

        renderer = OpenCLRenderer(cache_dir=cache_dir, redis_client=self.client)
        worker = Worker(connect(self.url), renderer, worker_id=wid, poll_s=0.01)
        thread = threading.Thread(target=worker.run, daemon=True)
        thread.start()
        self.workers.append(worker)
        self.threads.append(thread)
        return worker

    def submit(self, job) -> str:
        return submit_job(self.farm, job)

    def wait(self, job_id: str, timeout_s=60.0) -> dict:
        """Step the scheduler until the job settles; its progress."""
        deadline = time.monotonic() + timeout_s
        while self.farm.state(job_id) not in q.SETTLED_STATES:
            assert time.monotonic() < deadline, self.farm.progress(job_id)
            self.sched.step(block_s=0.02)
        return self.farm.progress(job_id)

    def stop(self, worker=None):
        for w, t in list(zip(self.workers, self.threads)):
            if worker is None or w is worker:
                w.stop.set()
                t.join(30)


@contextlib.contextmanager
def real_farm(url, out_root):
    farm = RealFarm(url, out_root)
    try:
        yield farm
    finally:
        farm.stop()


# --------------------------------------------------------------------------- invariance


def test_animated_frames_from_one_worker_in_tiles_equal_the_single_process_render(redis_url, tmp_path):
    job = load(write_job(tmp_path, job_spec()), tmp_path)
    ref = reference(job)
    assert not np.array_equal(ref[1], ref[3])  # the objects (and camera) move
    with real_farm(redis_url, tmp_path) as farm:
        farm.add_worker("w", tmp_path / "cache")
        job_id = farm.submit(job)
        p = farm.wait(job_id)
    assert p["state"] == q.DONE and p["tiles_done"] == 3 * 6, p
    check_frames(tmp_path, "anim", ref)
    # One worker: each distinct mesh (ground, box) built once; one top level per frame.
    assert p["bvh"]["builds"] == 2 and p["bvh"]["tlas_builds"] == 3, p["bvh"]


def test_animated_frames_from_two_worker_processes_equal_the_single_process_render(tmp_path):
    path = write_job(tmp_path, job_spec())
    ref = reference(load(path, tmp_path))
    proc = rayfarm("render", str(path), "--workers", "2", "--out-root", str(tmp_path), "--json",
                   "--cache-dir", str(tmp_path / "cache"))
    assert proc.returncode == 0, proc.stderr
    summary = json.loads(proc.stdout.strip().splitlines()[-1])
    assert (summary["frames"], summary["tiles"], summary["dead_tiles"]) == (3, 18, 0)
    check_frames(tmp_path, "anim", ref)
    # Each worker builds each of the 2 meshes at most once (or takes it from the other via
    # Redis); each builds the top level of each frame it renders tiles of, at most once.
    assert 2 <= summary["bvh_builds"] <= 4 and 3 <= summary["tlas_builds"] <= 6, summary


def test_a_sequence_with_a_repeated_file_builds_once_per_distinct_file(redis_url, tmp_path):
    files = {"seq_0001.obj": BOX_OBJ, "seq_0002.obj": TETRA_OBJ, "seq_0003.obj": BOX_OBJ}  # A, B, A
    objects = [{"name": "splash", "mesh": "seq_{frame:04d}.obj", "keys": [
        {"frame": 1, "translate": [0.0, 0.4, 0.0], "scale": 0.4},
        {"frame": 3, "translate": [0.2, 0.4, 0.0], "rotate": [0.0, 60.0, 0.0], "scale": 0.4}]}]
    job = load(write_job(tmp_path, job_spec(name="seq", objects=objects, mesh=None), files), tmp_path)
    ref = reference(job)
    with real_farm(redis_url, tmp_path) as farm:
        farm.add_worker("w", tmp_path / "cache")
        job_id = farm.submit(job)
        p = farm.wait(job_id)
    assert p["state"] == q.DONE, p
    assert p["bvh"]["builds"] == 2, p["bvh"]  # box and tetrahedron, not 3 files
    assert len(farm.farm.job(job_id)["scene_layout"]["meshes"]) == 2
    check_frames(tmp_path, "seq", ref)


# --------------------------------------------------------------------------- across jobs


def test_a_second_job_with_other_motion_builds_no_bottom_level(redis_url, tmp_path):
    first = load(write_job(tmp_path, job_spec(name="anim")), tmp_path)
    second = load(write_job(tmp_path, job_spec(name="anim2", objects=MOTION[1])), tmp_path)
    # The objects in the other order: the same meshes (ground, box), so still no build.
    third = load(write_job(tmp_path, job_spec(name="anim3", objects=MOTION[1][::-1])), tmp_path)
    refs = {job.name: reference(job) for job in (first, second, third)}
    assert not np.array_equal(refs["anim"][2], refs["anim2"][2])  # other motion, other frames
    with real_farm(redis_url, tmp_path) as farm:
        a = farm.add_worker("a", tmp_path / "cache-a")
        p1 = farm.wait(farm.submit(first))
        assert p1["state"] == q.DONE and p1["bvh"]["builds"] == 2, p1["bvh"]
        # Same worker, same meshes: its prepared scene (memory) serves the second job,
        # whose frames (same numbers, same cameras) need their own top levels.
        id2 = farm.submit(second)
        p2 = farm.wait(id2)
        farm.stop(a)
        # A fresh worker with an empty memory and disk tier: both meshes come from Redis.
        farm.add_worker("b", tmp_path / "cache-b")
        id3 = farm.submit(third)
        p3 = farm.wait(id3)
    for p in (p2, p3):
        assert p["state"] == q.DONE, p
        assert p["bvh"].get("builds", 0) == 0, p["bvh"]
        assert p["bvh"]["tlas_builds"] == 3, p["bvh"]  # one per frame (one worker each)
    assert p2["bvh"].get("hits_memory", 0) >= 1, p2["bvh"]
    assert p3["bvh"].get("hits_redis", 0) == 2, p3["bvh"]
    for name, ref in refs.items():
        check_frames(tmp_path, name, ref)

    status = rayfarm("status", id2, "--redis", redis_url)
    assert status.returncode == 0, status.stderr
    assert "tlas builds 3" in status.stdout and "bvh builds 0" in status.stdout, status.stdout
    [job2] = json.loads(rayfarm("status", id2, "--redis", redis_url, "--json").stdout)["jobs"]
    assert int(job2["bvh"]["tlas_builds"]) == 3


def test_one_prepared_scene_renders_two_layouts_over_the_same_meshes(tmp_path):
    """PreparedScene's contract: it renders any frame of any layout over the same meshes
    ("two jobs with the same meshes and other motion share one")."""
    from rayfarm.bvh_cache.builders import build_bvh
    from rayfarm.kernels.pipeline import prepare_scene
    from rayfarm.kernels.settings import Tile
    from rayfarm.scene.instancing import load_scene
    from rayfarm.downsample import box_downsample

    first = load(write_job(tmp_path, job_spec(name="anim")), tmp_path)
    second = load(write_job(tmp_path, job_spec(name="anim2", objects=MOTION[1])), tmp_path)
    (meshes, layout1), (_, layout2) = load_scene(first), load_scene(second)
    s, camera = first.render, first.camera_at(1)  # both jobs have the same camera
    full = Tile(0, 0, s.width, s.height)
    shared = prepare_scene(None, meshes, lambda m: build_bvh(m.local))
    shared.render(layout1, camera, s, full, 1)
    got, _ = shared.render(layout2, camera, s, full, 1)
    assert np.array_equal(box_downsample(got, s.supersampling), reference(second)[1])


# --------------------------------------------------------------------------- render --json


def test_render_json_counts_tlas_builds_for_animated_jobs_and_none_for_static_ones(tmp_path):
    runs = {}
    for name, objects in (("anim", None), ("still", [])):
        path = write_job(tmp_path, job_spec(name=name, frames="1-2", objects=objects))
        proc = rayfarm("render", str(path), "--workers", "1", "--out-root", str(tmp_path), "--json",
                       "--cache-dir", str(tmp_path / f"cache-{name}"))
        assert proc.returncode == 0, proc.stderr
        runs[name] = json.loads(proc.stdout.strip().splitlines()[-1])
    anim, still = runs["anim"], runs["still"]
    assert anim["frames"] == 2 and anim["tlas_builds"] == 2, anim  # one worker: one per frame
    assert anim["bvh_builds"] == 2, anim  # ground and box: the box's two instances share one
    assert still["frames"] == 2 and still["tlas_builds"] == 0 and still["bvh_builds"] == 1, still
    assert len(anim["outputs"]) == 4 and all(Path(p).exists() for p in anim["outputs"])


# --------------------------------------------------------------------------- bad specs


def test_bad_animated_specs_exit_2_naming_every_problem_and_write_nothing(tmp_path):
    files = {"seq_0001.obj": TETRA_OBJ, "seq_0003.obj": TETRA_OBJ}  # no file for frame 2
    objects = [
        {"name": "flat", "mesh": "box.obj", "keys": [{"frame": 1, "scale": [1.0, 0.0, 1.0]}]},
        {"name": "lost", "mesh": "box.obj", "keys": [{"frame": 2, "translate": [0.0, float("nan"), 0.0]}]},
        {"name": "typo", "mesh": "box.obj", "keys": [], "rotation": [0.0, 0.0, 0.0]},
        {"name": "twin", "mesh": "box.obj"},
        {"name": "twin", "mesh": "box.obj"},
        {"name": "sim", "mesh": "seq_{frame:04d}.obj"},
    ]
    path = write_job(tmp_path, job_spec(name="bad", objects=objects), files)
    out_root = tmp_path / "never"
    proc = rayfarm("render", str(path), "--out-root", str(out_root), "--json", "--cache-dir",
                   str(tmp_path / "cache"))
    assert proc.returncode == 2, (proc.stdout, proc.stderr)
    err = proc.stderr
    assert "5 problem(s)" in err, err
    for fragment in ("[[object]][0].keys[0].scale = [1.0, 0.0, 1.0]: a scale component of 0",
                     "[[object]][1].keys[0].translate[1] must be a finite number, not nan",
                     "unknown key [[object]][2].rotation",
                     "names must be unique: 'twin' is used by [[object]][3], [[object]][4]",
                     "seq_{frame:04d}.obj' has no file for 1 of the 3 rendered frames: 2"):
        assert fragment in err, (fragment, err)
    assert "Traceback" not in err and proc.stdout == ""
    assert not out_root.exists() and not (tmp_path / "out").exists() and not (tmp_path / "cache").exists()


@pytest.mark.parametrize("obj,fragment", [
    ({"name": "flat", "mesh": "box.obj", "keys": [{"frame": 1, "scale": 0.0}]}, "a scale component of 0"),
    ({"name": "lost", "mesh": "box.obj", "keys": [{"frame": 1, "translate": [float("nan"), 0.0, 0.0]}]},
     "translate[0] must be a finite number, not nan"),
    ({"name": "typo", "mesh": "box.obj", "keys": [{"frame": 1, "sacle": 1.0}]},
     "unknown key [[object]][1].keys[0].sacle; did you mean [[object]][1].keys[0].scale?"),
    ({"name": "spinner", "mesh": "box.obj"}, "names must be unique: 'spinner'"),
    ({"name": "sim", "mesh": "seq_{frame:04d}.obj"}, "has no file for 3 of the 3 rendered frames: 1-3"),
])
def test_each_bad_object_alone_is_exit_2_and_nothing_written(tmp_path, obj, fragment):
    path = write_job(tmp_path, job_spec(name="bad", objects=[MOTION[0][0], obj]))
    out_root = tmp_path / "never"
    proc = rayfarm("render", str(path), "--out-root", str(out_root))
    assert proc.returncode == 2 and fragment in proc.stderr and "1 problem(s)" in proc.stderr, proc.stderr
    assert not out_root.exists()
