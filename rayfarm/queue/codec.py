"""Payload encoding for Redis values: compact JSON, never pickle, and content hashes.
"""

import hashlib
import json


def encode(obj) -> str:
    """JSON text for a Redis value (compact; no pickle anywhere)."""
    return json.dumps(obj, separators=(",", ":"), sort_keys=True)


def decode(raw):
    """Inverse of :func:`encode`; accepts bytes or str; None stays None."""
    if raw is None:
        return None
    if isinstance(raw, bytes):
        raw = raw.decode()
    return json.loads(raw)


def text(raw):
    """A Redis reply as str (None stays None)."""
    return raw.decode() if isinstance(raw, bytes) else raw


def sha256_hex(data: bytes) -> str:
    """The content address of a blob."""
    return hashlib.sha256(data).hexdigest()
