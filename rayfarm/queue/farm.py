"""FarmQueue: the farm's operations on one Redis database, one mixin per concern.
"""

import time

from rayfarm.queue.events import EventsMixin
from rayfarm.queue.frames import FramesMixin
from rayfarm.queue.jobs import JobsMixin
from rayfarm.queue.scenes import ScenesMixin
from rayfarm.queue.scripts import (
    CLAIM_OUTPUTS, CLAIM_TILE, DROP_TILES, DROP_UNPUBLISHED_SCENE, MARK_WRITTEN, RECOUNT_QUEUED, STORE_TILE,
    TRANSITION,
)
from rayfarm.queue.tiles import TilesMixin
from rayfarm.queue.workers import WorkersMixin


class FarmQueue(JobsMixin, ScenesMixin, TilesMixin, FramesMixin, WorkersMixin, EventsMixin):
    """The farm's operations on one Redis database; every method is one named hop."""

    def __init__(self, client, clock=time.time):
        self.r = client
        self.clock = clock
        self._store = client.register_script(STORE_TILE)
        self._claim = client.register_script(CLAIM_TILE)
        self._scripts_loaded = False
        self._mark_written = client.register_script(MARK_WRITTEN)
        self._transition = client.register_script(TRANSITION)
        self._drop_unpublished_scene = client.register_script(DROP_UNPUBLISHED_SCENE)
        self._bulk = None  # chunk reads (rayfarm.queue.scenes), opened on first use
        self._claim_outputs = client.register_script(CLAIM_OUTPUTS)
        self._drop_tiles = client.register_script(DROP_TILES)
        self._recount_queued = client.register_script(RECOUNT_QUEUED)
