"""The heartbeat reads the prepared scenes while the tile loop swaps one in, on real Redis.

``Worker.prepare`` (tile loop) inserts a newly prepared scene into ``Worker.prepared``
and evicts the oldest past PREPARED_KEEP, under ``Worker._lock``.
``Worker.beat_now`` (heartbeat thread) publishes ``held_keys()``, the BVH keys of
those scenes, so other workers leave this one's scenes to it (affinity). The leases in
``held`` and the counters were always snapshotted under the lock; ``prepared`` was
read without it.

These tests interleave the two threads at fixed points instead of hoping for a
thread switch. There are no sleeps and nothing is timed:

* ``ParkingDict`` (the ``prepared`` OrderedDict) parks whichever thread reaches a
  chosen point (just after an insert, or part way through reading the values) until
  an Event lets it go;
* ``ContendedLock`` (in place of ``Worker._lock``) sets that Event when an acquire
  would wait, so a thread parked while holding the lock is let go exactly when the
  other thread needs the lock.

Before the fix (held_keys iterating ``self.prepared.values()`` without the lock) the
first test published five keys: the four old ones and the new one, which were never
held together. The second one raised "OrderedDict mutated during iteration" in the
heartbeat, so the beat was lost.
"""

import threading
from collections import OrderedDict

from rayfarm import queue as q
from rayfarm.redisconn import connect
from rayfarm.worker import loop
from rayfarm.worker.loop import Prepared, Worker

HANG_S = 30.0  # guard only: a wait this long means the interleaving deadlocked


class ParkingDict(OrderedDict):
    """``Worker.prepared``, with one-shot points at which the calling thread parks."""

    park_after_insert = False
    park_mid_read = False

    def __init__(self, items, parked: threading.Event, go: threading.Event):
        super().__init__(items)
        self.parked, self.go = parked, go

    def _park(self) -> None:
        """Say we are parked; wait to be let go."""
        self.parked.set()
        assert self.go.wait(HANG_S), "parked thread was never let go"

    def __setitem__(self, key, value):
        """Insert; when armed, park before the caller evicts the oldest entry."""
        super().__setitem__(key, value)
        if self.park_after_insert:
            self.park_after_insert = False
            self._park()

    def values(self):
        """The values; when armed, park after the first one (a thread switch mid-read)."""
        if not self.park_mid_read:
            return super().values()
        self.park_mid_read = False
        return self._values_parking_after_first()

    def _values_parking_after_first(self):
        for i, value in enumerate(super().values()):
            if i == 1:
                self._park()
            yield value


class ContendedLock:
    """A mutex that calls ``on_contended`` when an acquire would wait, then waits."""

    def __init__(self, on_contended):
        self._lock = threading.Lock()
        self._on_contended = on_contended

    def __enter__(self):
        if not self._lock.acquire(blocking=False):
            self._on_contended()
            assert self._lock.acquire(timeout=HANG_S), "lock never released"
        return self

    def __exit__(self, *exc_info):
        self._lock.release()


class KeyRenderer:
    """Prepares a 'scene' as its BVH key only; ``on_held_keys`` runs once when set."""

    on_held_keys = None

    def prepare(self, meta, blobs, mesh_ids=None):
        return Prepared(handle=meta["id"], bvh_key=bvh_key(meta))

    def held_keys(self):
        hook, self.on_held_keys = self.on_held_keys, None
        if hook is not None:
            hook()
        return []


def bvh_key(meta: dict) -> str:
    return f"bvh:{meta['bvh_field']}"


def scene_meta(farm, name: str) -> dict:
    """Job metadata enough for ``Worker.prepare``: one scene blob, stored in Redis."""
    return {"id": f"job-{name}", "bvh_field": f"scene-{name}:sweep:0", "scene": farm.put_scene(name.encode() * 8)}


class Race:
    """A worker with PREPARED_KEEP scenes prepared, one more to prepare, and the hooks."""

    def __init__(self, redis_url):
        self.renderer = KeyRenderer()
        self.worker = Worker(connect(redis_url), self.renderer, worker_id="w-race")
        farm = self.worker.farm
        old = [scene_meta(farm, f"old{i}") for i in range(loop.PREPARED_KEEP)]
        for meta in old:
            self.worker.prepare(meta)
        self.new_meta = scene_meta(farm, "new")
        self.old_keys = sorted(bvh_key(m) for m in old)
        self.new_keys = sorted(bvh_key(m) for m in old[1:] + [self.new_meta])  # old0 evicted

        self.parked, self.go = threading.Event(), threading.Event()
        self.prepared = ParkingDict(self.worker.prepared, self.parked, self.go)
        self.worker.prepared = self.prepared
        self.worker._lock = ContendedLock(on_contended=self.go.set)
        self.published = {}  # thread name -> bvh_keys that thread's beat published
        real_heartbeat = farm.heartbeat

        def recording_heartbeat(worker_id, fields, ttl_s):
            self.published[threading.current_thread().name] = fields["bvh_keys"]
            real_heartbeat(worker_id, fields, ttl_s)

        farm.heartbeat = recording_heartbeat

    def in_thread(self, name, fn) -> tuple:
        """Start ``fn`` in thread ``name``; returns (thread, errors list it fills)."""
        errors = []

        def target():
            try:
                fn()
            except BaseException as exc:  # reported by the test
                errors.append(exc)
            finally:
                self.go.set()  # never leave the other thread parked

        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        return thread, errors

    def stored_keys(self) -> list:
        """bvh_keys of this worker's record in Redis."""
        (record,) = [w for w in self.worker.farm.workers() if w["id"] == self.worker.id]
        return record["bvh_keys"]


def test_a_beat_during_a_scene_swap_publishes_the_old_or_the_new_keys_never_a_mix(redis_url):
    """The tile loop is parked inside prepare's critical section, the new scene inserted
    and the oldest not yet evicted, when the heartbeat reads the prepared scenes."""
    race = Race(redis_url)
    started = []

    def swap_mid_beat():  # renderer.held_keys is the first thing Worker.held_keys does
        race.prepared.park_after_insert = True
        started.append(race.in_thread("tile-loop", lambda: race.worker.prepare(race.new_meta)))
        assert race.parked.wait(HANG_S), "prepare never reached the insert"

    race.renderer.on_held_keys = swap_mid_beat
    heartbeat, beat_errors = race.in_thread("heartbeat", race.worker.beat_now)
    heartbeat.join(HANG_S)
    (tile_loop, prepare_errors), = started
    tile_loop.join(HANG_S)
    assert not heartbeat.is_alive() and not tile_loop.is_alive()
    assert beat_errors == [] and prepare_errors == []

    beat = race.published["heartbeat"]
    assert beat in (race.old_keys, race.new_keys), (
        f"the heartbeat published {beat}: neither the scenes held before the swap "
        f"{race.old_keys} nor after it {race.new_keys}")
    assert race.worker.held_keys() == race.new_keys
    assert race.stored_keys() == race.new_keys


def test_a_swap_while_the_beat_reads_the_scenes_does_not_break_the_beat(redis_url):
    """The heartbeat is parked part way through reading the prepared scenes when the
    tile loop prepares a new one (insert and evict)."""
    race = Race(redis_url)
    race.prepared.park_mid_read = True
    heartbeat, beat_errors = race.in_thread("heartbeat", race.worker.beat_now)
    assert race.parked.wait(HANG_S), "the beat never read the prepared scenes"
    try:
        race.worker.prepare(race.new_meta)
    finally:
        race.go.set()
    heartbeat.join(HANG_S)
    assert not heartbeat.is_alive()
    assert beat_errors == [], f"the beat failed: {beat_errors[0]!r}"

    beat = race.published["heartbeat"]
    assert beat in (race.old_keys, race.new_keys), (
        f"the heartbeat published {beat}: neither {race.old_keys} nor {race.new_keys}")
    assert race.worker.held_keys() == race.new_keys
