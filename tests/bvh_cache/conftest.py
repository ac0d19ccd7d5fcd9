"""What the cache tests share: a client of the test Redis."""

import pytest
import redis


@pytest.fixture
def client(redis_url):
    """A redis-py client of ``redis_url``, closed after the test."""
    c = redis.Redis.from_url(redis_url)
    yield c
    c.close()
