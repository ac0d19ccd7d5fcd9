"""The API answers as /api/openapi.json describes it: every path answers, its JSON holds
the keys the description requires, and every action in it asks for the bearer token."""

import re

import pytest
from starlette.testclient import TestClient

from rayfarm import queue as q
from rayfarm.dashboard.app import create_app
from rayfarm.redisconn import connect
from tests.dashboard.helpers import TOKEN, render_job


def _check(schema: dict, value, where: str) -> None:
    """``value`` has the type and required keys ``schema`` names (a small subset of JSON Schema)."""
    kinds = schema.get("type")
    kinds = [kinds] if isinstance(kinds, str) else kinds or []
    if "null" in kinds and value is None:
        return
    if "enum" in schema:
        assert value in schema["enum"], (where, value)
    if "object" in kinds:
        assert isinstance(value, dict), where
        for key in schema.get("required", []):
            assert key in value, f"{where}: no {key!r}"
        for key, sub in schema.get("properties", {}).items():
            if key in value:
                _check(sub, value[key], f"{where}.{key}")
    if "array" in kinds:
        assert isinstance(value, list), where
        for i, item in enumerate(value):
            _check(schema.get("items", {}), item, f"{where}[{i}]")
    for name, pytype in (("string", str), ("integer", int), ("number", (int, float))):
        if kinds == [name] or kinds == [name, "null"]:
            assert isinstance(value, pytype), (where, value)


@pytest.fixture
def farm_url(redis_url, tmp_path):
    render_job(redis_url, tmp_path, "api")
    return redis_url


def test_every_described_path_answers_as_described(farm_url):
    farm = q.FarmQueue(connect(farm_url))
    [job_id] = farm.job_ids()
    api = TestClient(create_app(farm, token=TOKEN))
    spec = api.get("/api/openapi.json").json()
    assert spec["openapi"].startswith("3.")
    served = {r.path for r in api.app.routes if r.path.startswith("/api/")} - {"/api/openapi.json"}
    assert served == set(spec["paths"])  # nothing served undescribed, nothing described unserved
    for path, ops in spec["paths"].items():
        url = path.replace("{job}", job_id).replace("{frame}", "1")
        for method, op in ops.items():
            assert set(re.findall(r"{(\w+)}", path)) <= {p["name"] for p in op["parameters"]}
            if method == "post":
                assert op["security"] == [{"bearer": []}]
                assert api.post(url).status_code == 403  # described 403 without the token
                body = {"priority": 60} if "requestBody" in op else None
                got = api.post(url, json=body, headers={"Authorization": f"Bearer {TOKEN}"})
                if path.endswith("/cancel"):  # a done job has nothing to cancel
                    assert got.status_code == 409 and "409" in op["responses"]
                    continue
            else:
                got = api.get(url)
            assert got.status_code == 200, (method, path, got.text)
            ok = op["responses"]["200"]["content"]
            [media] = ok
            assert got.headers["content-type"].split(";")[0] == media, path
            if media == "application/json":
                _check(ok[media]["schema"], got.json(), path)
            if "404" in op["responses"]:
                missing = path.replace("{job}", "no-such-job").replace("{frame}", "1")
                auth = {"Authorization": f"Bearer {TOKEN}"}
                got = (api.post(missing, headers=auth, json={"priority": 1}) if method == "post"
                       else api.get(missing))
                assert got.status_code == 404 and "error" in got.json(), missing
