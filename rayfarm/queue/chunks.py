"""Values of any size in Redis as one hash of chunks: the layout of scene blobs and BVH entries.

A value is one Redis hash: field ``meta`` (JSON: what the value is, its length, how
many chunks) and fields ``c0 .. cN``, consecutive pieces of ``chunk_bytes`` (8 MiB
less 64 bytes by default), so no Redis value or command argument grows with the
value (Redis refuses an argument or a string over 512 MiB). The writers decide how
the fields appear: the BVH tier (:mod:`rayfarm.bvh_cache.redis_tier`) writes them all
in one MULTI, scenes (:mod:`rayfarm.queue.scenes`) write the chunks first and ``meta``
last. Either way a reader that finds ``meta`` finds every chunk.

:func:`read_into` reads the chunks one at a time straight into one buffer of the
value's length, checking each on the way, so a reader holds the value once plus one
chunk, never the list of chunks and their join. (redis-py still copies each reply
through its socket buffer: ~430 MB/s here for a 400 MiB scene, against ~1.1 GB/s for
``recv_into`` on the raw socket.)
"""

# Redis keeps each chunk as a string with a small header; a chunk of exactly 8 MiB then
# lands in the allocator's next size class and costs 5% more Redis memory (measured:
# 1.050x at 8 MiB, 1.000x at 8 MiB - 64).
DEFAULT_CHUNK_BYTES = 8 * 2**20 - 64
# redis-py reads replies in socket_read_size pieces (64 KiB by default); for
# multi-MiB chunks 1 MiB reads are ~3x faster (5 MiB: 9 ms -> 3 ms on loopback).
BULK_READ_BYTES = 2**20
META_FIELD = "meta"


def chunk_field(index: int) -> str:
    """The hash field holding chunk ``index``."""
    return f"c{index}"


def split(data, chunk_bytes: int = DEFAULT_CHUNK_BYTES) -> list:
    """``data`` as memoryviews of ``chunk_bytes`` (no copies); one empty chunk for no bytes."""
    view = memoryview(data).cast("B")
    return [view[i:i + chunk_bytes] for i in range(0, len(view), chunk_bytes)] or [view[:0]]


def bulk_client(client):
    """A client to the same server as ``client`` that reads big replies in 1 MiB pieces.

    Falls back to ``client`` itself when its pool cannot be cloned (e.g. a cluster client).
    """
    import redis

    pool = getattr(client, "connection_pool", None)
    try:
        kwargs = dict(pool.connection_kwargs)
        kwargs["socket_read_size"] = BULK_READ_BYTES
        return redis.Redis(connection_pool=redis.ConnectionPool(connection_class=pool.connection_class, **kwargs))
    except (AttributeError, TypeError):
        return client


def read_into(bulk, name: str, nbytes: int, chunks: int, what: str, check=None) -> bytearray:
    """Chunks ``c0 .. c{chunks-1}`` of hash ``name``, read one by one into one buffer of ``nbytes``.

    ``check(index, chunk)`` may raise for a chunk that is not the one written (a digest
    mismatch). A missing chunk, or chunks that add up to more or less than ``nbytes``,
    is a :class:`~rayfarm.errors.CacheIntegrityError` starting with ``what``. The buffer
    is allocated once the first chunk shows the chunk size, so a damaged ``nbytes``
    is refused rather than allocated.
    """
    from rayfarm.errors import CacheIntegrityError

    if chunks < 1:
        raise CacheIntegrityError(f"{what}: meta says {chunks} chunks")
    first = _read_chunk(bulk, name, 0, chunks, what, check)
    if not _plausible(nbytes, chunks, len(first)):
        raise CacheIntegrityError(f"{what}: meta says {nbytes} bytes in {chunks} chunks of {len(first)}")
    buffer = bytearray(nbytes)  # zero pages until written: never a second copy of the value
    buffer[:len(first)] = first
    offset = len(first)
    for i in range(1, chunks):
        chunk = _read_chunk(bulk, name, i, chunks, what, check)
        if offset + len(chunk) > nbytes:
            raise CacheIntegrityError(f"{what}: chunk {i} of {chunks} runs past the {nbytes} bytes meta says")
        buffer[offset:offset + len(chunk)] = chunk
        offset += len(chunk)
    if offset != nbytes:
        raise CacheIntegrityError(f"{what}: {offset} bytes, meta says {nbytes} (truncated)")
    return buffer


def _read_chunk(bulk, name: str, index: int, chunks: int, what: str, check) -> bytes:
    """Chunk ``index``, present and passing ``check``."""
    from rayfarm.errors import CacheIntegrityError

    chunk = bulk.hget(name, chunk_field(index))
    if chunk is None:
        raise CacheIntegrityError(f"{what}: chunk {index} of {chunks} is missing")
    if check is not None:
        check(index, chunk)
    return chunk


def _plausible(nbytes: int, chunks: int, first: int) -> bool:
    """Whether ``nbytes`` in ``chunks`` pieces can start with a piece of ``first`` bytes:
    every piece but the last is full (:func:`split`)."""
    if chunks == 1:
        return nbytes == first
    return (chunks - 1) * first < nbytes <= chunks * first
