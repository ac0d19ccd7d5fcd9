"""Chunked values in Redis (rayfarm.queue.chunks), against a real Redis: read_into's fast
path (each reply received by hand into the value's buffer) and its HGET path, which must
agree byte for byte and error for error, and leave the client's connections usable."""

import os
import shutil
import socket
import subprocess
import threading
import time

import pytest
import redis
from redis.backoff import NoBackoff
from redis.retry import Retry

from rayfarm.errors import CacheIntegrityError
from rayfarm.queue import chunks

CHUNK = 1000  # small chunks: many pieces in a few KiB
NAME = "rayfarm:test:chunked"


class HgetOnly:
    """A client with HGET but no connection pool (as a cluster client looks to read_into)."""

    def __init__(self, client):
        self.hget = client.hget


@pytest.fixture(params=["recv", "hget"])
def reader(request, monkeypatch):
    """``reader(client)``: the client read_into gets, forced down one path or the other."""
    if request.param == "recv":
        def no_hget(*args):
            raise AssertionError("read_into took the HGET path on a client with a pool")

        monkeypatch.setattr(chunks, "_read_by_hget", no_hget)
        return lambda client: client
    return HgetOnly


@pytest.fixture(params=[2, 3], ids=["resp2", "resp3"])
def client(request, redis_url):
    """A client of one connection (a leaked or poisoned one shows on the next command)."""
    client = redis.Redis.from_url(redis_url, protocol=request.param, max_connections=1)
    yield client
    client.close()


def store(client, data, chunk_bytes=CHUNK, name=NAME) -> int:
    """``data`` as the hash of chunks read_into reads; how many chunks."""
    pieces = chunks.split(data, chunk_bytes)
    client.delete(name)
    client.hset(name, mapping={chunks.chunk_field(i): bytes(p) for i, p in enumerate(pieces)})
    return len(pieces)


def still_works(client):
    """The client's one connection answers a command and a read correctly."""
    assert client.ping()
    data = os.urandom(2 * CHUNK + 5)
    n = store(client, data, name=NAME + ":after")
    assert chunks.read_into(client, NAME + ":after", len(data), n, "after") == data


@pytest.mark.parametrize("nbytes", [0, 1, CHUNK - 1, CHUNK, CHUNK + 1, 3 * CHUNK, 3 * CHUNK + 7])
def test_a_value_comes_back_exactly_with_every_chunk_checked(client, reader, nbytes):
    data = os.urandom(nbytes)
    n = store(client, data)
    seen = []
    out = chunks.read_into(reader(client), NAME, nbytes, n, "v", check=lambda i, c: seen.append((i, bytes(c))))
    assert type(out) is bytearray and out == data
    out.append(0)  # no view of it left behind: the caller may resize it
    assert seen == [(i, bytes(p)) for i, p in enumerate(chunks.split(data, CHUNK))]
    still_works(client)


def test_megabyte_chunks_arrive_in_many_receives_and_come_back_exactly(client, reader):
    data = os.urandom(5 * 2**20 + 12345)
    n = store(client, data, chunk_bytes=2**20)
    assert chunks.read_into(reader(client), NAME, len(data), n, "big") == data
    still_works(client)


def test_the_check_sees_a_view_of_the_chunk_in_the_value(client):
    data = os.urandom(2 * CHUNK)
    n = store(client, data)
    views = []
    out = chunks.read_into(client, NAME, len(data), n, "v", check=lambda i, c: views.append(c))
    assert [v.obj for v in views] == [out, out]  # no copy per chunk: the value's own bytes
    assert views[1].tobytes() == data[CHUNK:]


def test_a_missing_chunk_is_named(client, reader):
    data = os.urandom(3 * CHUNK + 1)
    n = store(client, data)
    client.hdel(NAME, "c2")
    with pytest.raises(CacheIntegrityError, match=r"^v: chunk 2 of 4 is missing$"):
        chunks.read_into(reader(client), NAME, len(data), n, "v")
    with pytest.raises(CacheIntegrityError, match=r"^v: chunk 0 of 4 is missing$"):
        chunks.read_into(reader(client), NAME + ":nothing", len(data), n, "v")
    still_works(client)


@pytest.mark.parametrize("nbytes, n", [(2**60, 3), (2 * CHUNK, 3), (4 * CHUNK + 1, 4), (CHUNK + 1, 1)])
def test_a_damaged_nbytes_is_refused_not_allocated(client, reader, nbytes, n):
    store(client, os.urandom(3 * CHUNK + 1))  # 4 chunks of 1000
    checked = []
    with pytest.raises(CacheIntegrityError, match=rf"^v: meta says {nbytes} bytes in {n} chunks of {CHUNK}$"):
        chunks.read_into(reader(client), NAME, nbytes, n, "v", check=lambda i, c: checked.append(i))
    assert checked == []  # refused before anything is checked
    still_works(client)


def test_no_chunks_at_all_is_refused(client, reader):
    with pytest.raises(CacheIntegrityError, match=r"^v: meta says 0 chunks$"):
        chunks.read_into(reader(client), NAME, 10, 0, "v")


def test_a_truncated_last_chunk_is_caught(client, reader):
    data = os.urandom(3 * CHUNK + 10)
    n = store(client, data)
    client.hset(NAME, "c3", data[3 * CHUNK:-1])
    with pytest.raises(CacheIntegrityError, match=rf"^v: {len(data) - 1} bytes, meta says {len(data)} \(truncated\)$"):
        chunks.read_into(reader(client), NAME, len(data), n, "v")
    still_works(client)


def test_a_chunk_running_past_the_value_is_refused_unread(client, reader):
    data = os.urandom(3 * CHUNK + 10)
    n = store(client, data)
    client.hset(NAME, "c3", data[3 * CHUNK:] + os.urandom(50_000))  # its bytes stay unread on the socket
    with pytest.raises(CacheIntegrityError, match=rf"^v: chunk 3 of 4 runs past the {len(data)} bytes meta says$"):
        chunks.read_into(reader(client), NAME, len(data), n, "v")
    still_works(client)  # so the connection was dropped, not handed back half read


def test_an_error_from_the_check_stops_the_read(client, reader):
    data = os.urandom(4 * CHUNK)
    n = store(client, data)

    def check(index, chunk):
        if index == 2:
            raise ValueError("chunk 2 is not what was written")

    with pytest.raises(ValueError, match="chunk 2 is not"):
        chunks.read_into(reader(client), NAME, len(data), n, "v", check=check)
    still_works(client)


def test_a_redis_error_reply_is_redis_pys_error_and_the_connection_still_works(client, reader):
    client.set(NAME, b"a string, not a hash")
    with pytest.raises(redis.ResponseError, match="^WRONGTYPE Operation against a key holding the wrong kind"):
        chunks.read_into(reader(client), NAME, 10, 1, "v")
    assert client.get(NAME) == b"a string, not a hash"
    still_works(client)


def test_a_resp3_push_between_replies_is_skipped(redis_url):
    """CLIENT TRACKING sends an invalidation push to the reading connection when another
    client writes the hash: it arrives between two chunk replies."""
    client = redis.Redis.from_url(redis_url, protocol=3, max_connections=1)
    other = redis.Redis.from_url(redis_url)
    data = os.urandom(3 * CHUNK)
    n = store(client, data)
    client.execute_command("CLIENT", "TRACKING", "ON")  # on the pool's one connection
    pushed = []

    def check(index, chunk):
        if index == 0:
            pushed.append(other.hset(NAME, "unrelated", b"x"))  # invalidates NAME for the reader

    assert chunks.read_into(client, NAME, len(data), n, "v", check=check) == data
    assert pushed == [1]
    assert client.execute_command("CLIENT", "TRACKING", "OFF")
    still_works(client)
    client.close()
    other.close()


def embedded_only(redis_url):
    if not redis_url.startswith("unix://"):
        pytest.skip("pauses or reconfigures the server: only on the embedded one, never a shared redis-server")


def test_the_socket_timeout_holds_and_a_retry_reads_after_it(redis_url, reader):
    embedded_only(redis_url)
    data = os.urandom(2 * CHUNK)
    n = store(redis.Redis.from_url(redis_url), data)
    impatient = redis.Redis.from_url(redis_url, socket_timeout=0.1, retry=Retry(NoBackoff(), 0))
    patient = redis.Redis.from_url(redis_url, socket_timeout=0.1, retry=Retry(NoBackoff(), 20))
    for c in (impatient, patient):
        c.ping()  # connected before the pause
    redis.Redis.from_url(redis_url).execute_command("CLIENT", "PAUSE", 600, "ALL")
    started = time.monotonic()
    with pytest.raises(redis.TimeoutError):
        chunks.read_into(reader(impatient), NAME, len(data), n, "v")
    assert time.monotonic() - started < 0.5  # the socket_timeout, not the pause
    assert chunks.read_into(reader(patient), NAME, len(data), n, "v") == data  # retried past the pause
    assert time.monotonic() - started > 0.4
    impatient.ping()  # the timed-out connection was dropped and comes back


def test_an_acl_user_reads_and_a_denied_one_gets_redis_pys_error(redis_url, reader):
    embedded_only(redis_url)
    admin = redis.Redis.from_url(redis_url)
    data = os.urandom(2 * CHUNK + 1)
    n = store(admin, data)
    admin.acl_setuser("chunk-reader", enabled=True, passwords=["+s3cret"], keys=["*"], commands=["+hget", "+ping"])
    admin.acl_setuser("no-hget", enabled=True, passwords=["+s3cret"], keys=["*"], commands=["+ping"])
    try:
        allowed = redis.Redis.from_url(redis_url, username="chunk-reader", password="s3cret", max_connections=1)
        assert chunks.read_into(reader(allowed), NAME, len(data), n, "v") == data
        denied = redis.Redis.from_url(redis_url, username="no-hget", password="s3cret", max_connections=1)
        with pytest.raises(redis.exceptions.NoPermissionError):
            chunks.read_into(reader(denied), NAME, len(data), n, "v")
        assert denied.ping()
    finally:
        admin.acl_deluser("chunk-reader", "no-hget")


@pytest.fixture(scope="module")
def tls_url(tmp_path_factory):
    """A redis-server of our own speaking only TLS, with a throwaway self-signed certificate."""
    server, openssl = shutil.which("redis-server"), shutil.which("openssl")
    if not server or not openssl:
        pytest.skip("needs redis-server and openssl on PATH for a TLS server")
    tmp = tmp_path_factory.mktemp("tls")
    subprocess.run([openssl, "req", "-x509", "-newkey", "rsa:2048", "-nodes", "-days", "1", "-subj", "/CN=127.0.0.1",
                    "-addext", "subjectAltName=IP:127.0.0.1",
                    "-keyout", tmp / "key.pem", "-out", tmp / "cert.pem"], check=True, capture_output=True)
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    proc = subprocess.Popen([server, "--port", "0", "--tls-port", str(port), "--bind", "127.0.0.1",
                             "--tls-cert-file", tmp / "cert.pem", "--tls-key-file", tmp / "key.pem",
                             "--tls-auth-clients", "no", "--save", "", "--appendonly", "no", "--dir", tmp],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    url = f"rediss://127.0.0.1:{port}/0?ssl_cert_reqs=required&ssl_ca_certs={tmp / 'cert.pem'}"
    try:
        for _ in range(100):
            try:
                redis.Redis.from_url(url).ping()
                break
            except redis.ConnectionError:
                if proc.poll() is not None:
                    pytest.skip(f"this redis-server cannot serve TLS: {proc.stderr.read().decode()[-300:]}")
                time.sleep(0.05)
        yield url
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def test_a_tls_connection_reads_exactly_and_stays_usable(tls_url, reader):
    client = redis.Redis.from_url(tls_url, max_connections=1)
    data = os.urandom(3 * 2**20 + 17)
    n = store(client, data, chunk_bytes=2**20)
    assert chunks.read_into(reader(client), NAME, len(data), n, "tls") == data
    client.set(NAME, b"not a hash")
    with pytest.raises(redis.ResponseError, match="^WRONGTYPE"):
        chunks.read_into(reader(client), NAME, len(data), n, "tls")
    still_works(client)


def test_reads_from_threads_sharing_a_client_each_get_their_own_value(redis_url):
    client = redis.Redis.from_url(redis_url)
    values = {f"{NAME}:{t}": os.urandom(5 * CHUNK + t) for t in range(4)}
    counts = {name: store(client, data, name=name) for name, data in values.items()}
    got = {}

    def read(name):
        for _ in range(20):
            got[name] = chunks.read_into(client, name, len(values[name]), counts[name], name)

    threads = [threading.Thread(target=read, args=(name,)) for name in values]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert got == values
