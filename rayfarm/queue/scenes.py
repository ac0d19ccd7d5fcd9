"""Scene blobs in Redis: stored once per content hash, in chunks, verified chunk by chunk.

**Key layout.** A scene blob is named by the sha256 ``H`` of its bytes (its content
address) and lives in one hash, ``rayfarm:scene:H`` (:func:`~rayfarm.queue.keys.scene_key`),
in the farm's chunked layout (:mod:`rayfarm.queue.chunks`): fields ``c0 .. cN`` hold the
blob in chunks of :data:`~rayfarm.queue.chunks.DEFAULT_CHUNK_BYTES` (8 MiB less 64 bytes),
and field ``meta`` holds the scene's :class:`SceneManifest` (JSON): ``scene`` (H),
``bytes``, ``chunk_bytes``, ``triangles`` (what the submitter says the mesh has, for
the workers' memory check), ``digests`` (the XXH3-128 of every chunk, hex) and
``check`` (the XXH3-128 of the rest of the manifest). No Redis string holds the whole
scene, so the old 400 MiB cap (Redis strings and arguments stop at 512 MiB) is gone.

**Writing** (:meth:`ScenesMixin.put_scene`). The submitter reads the blob once: each
chunk goes into the sha256 of the whole and gets its own XXH3-128, in the same pass
(sha256 runs at ~1-2 GB/s here, XXH3 at ~18). It then records the scene in
``scenes_seen`` (which starts gc's grace period), writes the chunks and publishes
``meta`` last: a reader that finds ``meta`` finds every chunk, one that finds none
finds no scene. A put that fails half-way deletes its unpublished chunks
(``DROP_UNPUBLISHED_SCENE``); one that dies leaves a hash without ``meta`` that
``rayfarm gc`` deletes with the scene key after the grace period. A scene already
stored with the same manifest is read back and checked chunk by chunk, and only
chunks that are missing or corrupt are written again: an intact copy is kept, a
corrupt one repaired. A different or unreadable manifest, or a scene from an older
rayfarm (one string), is deleted and stored anew. Before storing a new scene the
submitter checks it fits the server's ``maxmemory`` (INFO memory), so a scene Redis
cannot hold is refused with the numbers instead of failing half-way.

**Reading** (:meth:`ScenesMixin.read_scene`). The reader gets the manifest, then the
chunks one by one into one buffer of the scene's size, checking each against its
digest as it arrives; the result is a read-only memoryview of that buffer, which
``Mesh.from_blob`` decodes without copying. A missing or corrupt chunk, a damaged
manifest or an old-format scene is a :class:`~rayfarm.errors.CacheIntegrityError`
naming the scene and saying to resubmit the job; a scene not stored at all is a
:class:`~rayfarm.errors.QueueError`.

**Why a reader need not hash the whole blob again.** The name H and the chunk
digests are computed by the submitter from the same bytes in the same pass, and
the manifest that lists the digests is stored under H and names H inside (a
manifest under the wrong key is refused). A reader whose every chunk matches its
digest, with the chunks adding up to ``bytes``, holds those bytes unless accidental
damage left a chunk with the same 128-bit XXH3 (about 2^-128 per chunk) or changed
the manifest consistently with its own ``check`` digest. Accidental damage is all
these digests are for: as everywhere in the farm (docs/farm.md, "Trust boundary"),
whoever can write Redis is trusted, since they could write a matching sha256 just as
well. So verifying 400 MiB costs ~25 ms of XXH3 instead of ~300 ms of sha256, and
the sha256 is paid once, by the submitter. The blob's own XXH3 digest
(:mod:`rayfarm.blob`) is checked again by ``Mesh.from_blob``.

The workers' memory limit and disk copies of scenes live in
:mod:`rayfarm.worker.scenes`.
"""

import hashlib
import json
from dataclasses import dataclass

import redis

from rayfarm import blob as blobformat
from rayfarm.errors import CacheIntegrityError, QueueError
from rayfarm.queue import chunks
from rayfarm.queue.keys import scene_key, scenes_seen_key

MANIFEST_FORMAT = "rayfarm-scene/1"
WRITE_BATCH = 4  # chunks per pipelined round trip while storing (32 MiB in flight, no copies)
_RESUBMIT = "resubmit the job to store it again"


def chunk_digest(chunk) -> str:
    """The per-chunk digest of a manifest: XXH3-128, hex."""
    return blobformat.digest(chunk).hex()


@dataclass(frozen=True)
class SceneManifest:
    """What a stored scene is: its content address, size, chunking and chunk digests."""

    scene: str
    nbytes: int
    chunk_bytes: int
    digests: tuple
    triangles: int = 0

    @property
    def chunks(self) -> int:
        """How many chunks hold the scene."""
        return len(self.digests)

    def _fields(self) -> dict:
        return {"format": MANIFEST_FORMAT, "scene": self.scene, "bytes": self.nbytes, "chunk_bytes": self.chunk_bytes,
                "digest": blobformat.DIGEST_NAME, "digests": list(self.digests), "triangles": self.triangles}

    def encode(self) -> str:
        """The ``meta`` field: canonical JSON with its own ``check`` digest."""
        fields = self._fields()
        fields["check"] = _check_of(fields)
        return json.dumps(fields, sort_keys=True, separators=(",", ":"))

    def check_chunk(self, index: int, chunk, what: str) -> None:
        """CacheIntegrityError unless ``chunk`` is chunk ``index`` as the submitter wrote it."""
        if chunk_digest(chunk) != self.digests[index]:
            raise CacheIntegrityError(f"{what}: chunk {index} of {self.chunks} does not match its "
                                      f"{blobformat.DIGEST_NAME} digest")

    def verify(self, data, what: str) -> None:
        """CacheIntegrityError unless ``data`` (a whole copy, e.g. on disk) is the scene."""
        if len(data) != self.nbytes:
            raise CacheIntegrityError(f"{what}: {len(data)} bytes, the manifest says {self.nbytes}")
        for i, piece in enumerate(chunks.split(data, self.chunk_bytes)):
            self.check_chunk(i, piece, what)


def _check_of(fields: dict) -> str:
    """XXH3-128 of a manifest's fields other than ``check``, as canonical JSON."""
    rest = {k: v for k, v in fields.items() if k != "check"}
    return chunk_digest(json.dumps(rest, sort_keys=True, separators=(",", ":")).encode())


def manifest_for(data, triangles: int = 0, chunk_bytes: int = chunks.DEFAULT_CHUNK_BYTES) -> SceneManifest:
    """The manifest of ``data``, with its content address: sha256 and chunk digests in one pass."""
    whole = hashlib.sha256()
    digests = []
    for piece in chunks.split(data, chunk_bytes):
        whole.update(piece)
        digests.append(chunk_digest(piece))
    return SceneManifest(whole.hexdigest(), len(data), int(chunk_bytes), tuple(digests), int(triangles))


def decode_manifest(raw, scene_hash: str) -> SceneManifest:
    """The manifest stored for ``scene_hash``; CacheIntegrityError if it is damaged or not its own."""
    what = f"scene {scene_hash[:12]} in Redis is corrupt"
    try:
        fields = json.loads(raw)
        if fields.pop("check") != _check_of(fields):
            raise ValueError("its check digest does not match")
        manifest = SceneManifest(str(fields["scene"]), int(fields["bytes"]), int(fields["chunk_bytes"]),
                                 tuple(str(d) for d in fields["digests"]), int(fields["triangles"]))
        problem = _manifest_problem(manifest, fields, scene_hash)
    except (ValueError, KeyError, TypeError, AttributeError, OverflowError, RecursionError) as exc:
        problem = f"{type(exc).__name__}: {str(exc)[:120]}"
    if problem:
        raise CacheIntegrityError(f"{what} (its manifest: {problem}); {_RESUBMIT}")
    return manifest


def _manifest_problem(m: SceneManifest, fields: dict, scene_hash: str):
    """Why a well-formed manifest cannot describe scene ``scene_hash``, or None."""
    if fields.get("format") != MANIFEST_FORMAT or fields.get("digest") != blobformat.DIGEST_NAME:
        return f"format {fields.get('format')!r} with digest {fields.get('digest')!r}"
    if m.scene != scene_hash:
        return f"it names scene {m.scene[:12]}"
    if m.nbytes < 0 or m.chunk_bytes < 1 or m.triangles < 0:
        return f"{m.nbytes} bytes in chunks of {m.chunk_bytes}, {m.triangles} triangles"
    if m.chunks != max(1, -(-m.nbytes // m.chunk_bytes)):
        return f"{m.chunks} chunk digests for {m.nbytes} bytes in chunks of {m.chunk_bytes}"
    return None


class ScenesMixin:
    """FarmQueue's scene operations (``self.r`` is the client)."""

    scene_chunk_bytes = chunks.DEFAULT_CHUNK_BYTES  # tests cut small scenes in many chunks

    @property
    def bulk(self):
        """The client chunks are read with (1 MiB socket reads), opened on first use."""
        if self._bulk is None:
            self._bulk = chunks.bulk_client(self.r)
        return self._bulk

    def put_scene(self, data, triangles: int = 0) -> str:
        """Store a scene blob under the sha256 of its bytes, once (an intact copy is kept, a
        corrupt one repaired); return the hash. ``triangles`` goes into the manifest for the
        workers' memory check. QueueError, with nothing stored, if Redis has no room for it."""
        manifest = manifest_for(data, triangles, self.scene_chunk_bytes)
        name = scene_key(manifest.scene)
        stored = self._stored_manifest_text(name)
        if stored is not None and stored != manifest.encode():
            self.r.delete(name)  # another chunking, damaged, or an old one-string scene: store anew
            stored = None
        if stored is None:
            self.check_room(len(data), f"scene {manifest.scene[:12]}")
        self.r.zadd(scenes_seen_key(), {manifest.scene: self.clock()})  # gc's grace covers a put that dies
        try:
            self._store_chunks(name, manifest, chunks.split(data, manifest.chunk_bytes), check=stored is not None)
            self.r.hset(name, chunks.META_FIELD, manifest.encode())  # published last: all or nothing
        except BaseException:
            self._drop_unpublished(name)
            raise
        return manifest.scene

    def _stored_manifest_text(self, name: str):
        """The ``meta`` text stored at ``name``, "" for a scene in the old one-string form, or None."""
        try:
            raw = self.r.hget(name, chunks.META_FIELD)
        except redis.ResponseError as exc:
            if "WRONGTYPE" not in str(exc):
                raise
            return ""
        return None if raw is None else raw.decode(errors="replace")

    def _store_chunks(self, name: str, manifest: SceneManifest, pieces: list, check: bool) -> None:
        """Write the chunks (``check``: only those missing or corrupt in Redis), WRITE_BATCH a round trip."""
        todo = [i for i in range(len(pieces)) if not check or not self._chunk_intact(name, manifest, i)]
        pipe = self.r.pipeline(transaction=False)
        for n, i in enumerate(todo, 1):
            pipe.hset(name, chunks.chunk_field(i), pieces[i])
            if n % WRITE_BATCH == 0:
                pipe.execute()
        pipe.execute()

    def _chunk_intact(self, name: str, manifest: SceneManifest, index: int) -> bool:
        """Whether chunk ``index`` in Redis is the one ``manifest`` lists."""
        stored = self.bulk.hget(name, chunks.chunk_field(index))
        return stored is not None and chunk_digest(stored) == manifest.digests[index]

    def _drop_unpublished(self, name: str) -> None:
        """After a failed put: delete its chunks unless a manifest is there (best effort; gc
        collects what is left)."""
        try:
            self._drop_unpublished_scene(keys=[name])
        except redis.RedisError:
            pass

    def check_room(self, nbytes: int, what: str) -> None:
        """QueueError if ``nbytes`` more would take Redis past its ``maxmemory`` (when set).

        The room is ``maxmemory - used_memory``, whatever the eviction policy: a scene
        that fits only by evicting would evict other scenes' chunks (the farm runs
        ``noeviction``, deploy/k8s/redis.yaml).
        """
        try:
            info = self.r.info("memory")
        except redis.ResponseError:  # INFO refused (an ACL): Redis still refuses a write past maxmemory
            return
        maxmemory = int(info.get("maxmemory") or 0)
        free = maxmemory - int(info.get("used_memory") or 0)
        if maxmemory > 0 and nbytes > free:
            raise QueueError(f"{what} is {_mib(nbytes)} but Redis has {_mib(max(free, 0))} free under its maxmemory "
                             f"of {_mib(maxmemory)}; raise maxmemory, or free memory (rayfarm gc), and submit again")

    def scene_manifest(self, scene_hash: str) -> SceneManifest:
        """The stored scene's manifest (small: what a worker checks before fetching chunks)."""
        stored = self._stored_manifest_text(scene_key(scene_hash))
        if stored is None:
            raise QueueError(f"scene {scene_hash[:12]} is not in Redis; resubmit the job")
        if stored == "":
            raise CacheIntegrityError(f"scene {scene_hash[:12]} in Redis was stored by an older rayfarm (one string); "
                                      f"{_RESUBMIT}")
        return decode_manifest(stored, scene_hash)

    def read_scene(self, manifest: SceneManifest) -> memoryview:
        """The scene's bytes, every chunk checked as it arrives, in one buffer (read-only view)."""
        what = f"scene {manifest.scene[:12]} in Redis is corrupt"
        try:
            data = chunks.read_into(self.bulk, scene_key(manifest.scene), manifest.nbytes, manifest.chunks, what,
                                    check=lambda i, chunk: manifest.check_chunk(i, chunk, what))
        except CacheIntegrityError as exc:
            raise CacheIntegrityError(f"{exc}; {_RESUBMIT}") from None
        return memoryview(data).toreadonly()

    def get_scene(self, scene_hash: str) -> memoryview:
        """The scene blob ``scene_hash``, verified (read-only memoryview; compares equal to its bytes)."""
        return self.read_scene(self.scene_manifest(scene_hash))


def _mib(nbytes: int) -> str:
    return f"{nbytes / 2**20:,.0f} MiB"
