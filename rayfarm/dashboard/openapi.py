"""The dashboard API's OpenAPI 3.1 description, written by hand (served at
``/api/openapi.json``).

Each schema lists the keys a client may rely on (``required``); the summaries carry more
(everything ``rayfarm status --json`` shows). tests/dashboard checks that every path here
answers and that the answers hold these keys.
"""

JOB_PARAM = {"name": "job", "in": "path", "required": True, "description": "job id or name",
             "schema": {"type": "string"}}
FRAME_PARAM = {"name": "frame", "in": "path", "required": True, "schema": {"type": "integer"}}
AUTH = [{"bearer": []}]

JOB_SUMMARY = {
    "type": "object",
    "required": ["job", "name", "state", "activity", "priority", "frames_total", "frames_done", "tiles_total",
                 "tiles_done", "tiles_failed", "queued", "running", "dead", "dead_tiles", "rays", "elapsed_s",
                 "eta_s", "tiles_per_s", "quality", "contact_sheet", "failure"],
    "properties": {
        "job": {"type": "string"}, "name": {"type": ["string", "null"]}, "state": {"type": "string"},
        "activity": {"type": "string", "description": "state, or `rendering` for a queued job with tiles leased"},
        "priority": {"type": "integer"}, "rays": {"type": "integer"},
        "dead_tiles": {"type": "object", "additionalProperties": {"type": "string"},
                       "description": "tile id -> its last error"},
        "elapsed_s": {"type": ["number", "null"]}, "eta_s": {"type": ["number", "null"]},
        "tiles_per_s": {"type": ["number", "null"]},
        "quality": {"type": ["object", "null"], "description": "achieved error estimate with an error target"},
    },
}
TILE = {"type": "object", "required": ["tile", "x0", "y0", "w", "h", "state"],
        "properties": {"state": {"enum": ["queued", "leased", "done", "dead"]},
                       "worker": {"type": "string", "description": "leased: the worker holding it"},
                       "error": {"type": "string", "description": "dead: its last error"}}}
FRAME = {"type": "object", "required": ["frame", "state", "tiles", "outputs"],
         "properties": {"frame": {"type": "integer"}, "state": {"enum": ["queued", "rendering", "dead", "written"]},
                        "tiles": {"type": "array", "items": TILE},
                        "outputs": {"type": "array", "items": {"type": "string"}}}}
WORKER = {"type": "object", "required": ["id", "state", "activity", "current", "heartbeat_age_s", "lost",
                                         "tiles_done", "cache_hit_rates"],
          "properties": {"activity": {"enum": ["active", "idle", "lost", "stopped"]},
                         "cache_hit_rates": {"type": ["object", "null"],
                                             "description": "share of BVH lookups per tier"}}}
EVENT = {"type": "object", "required": ["id", "at", "event", "text"]}
ERROR = {"type": "object", "required": ["error"], "properties": {"error": {"type": "string"}}}


def _json(schema: dict, text: str = "OK") -> dict:
    """A response with a JSON body."""
    return {"description": text, "content": {"application/json": {"schema": schema}}}


def _obj(**props) -> dict:
    """An object schema whose given properties are all required."""
    return {"type": "object", "required": sorted(props), "properties": props}


def _get(summary: str, schema: dict, params=(), media=None) -> dict:
    """A GET operation answering ``schema`` (or a file of type ``media``), 404 for an unknown job."""
    ok = {"description": "OK", "content": {media: {}}} if media else _json(schema)
    responses = {"200": ok}
    if any(p is JOB_PARAM for p in params):
        responses["404"] = _json(ERROR, "no such job (or file)")
    return {"get": {"summary": summary, "parameters": list(params), "responses": responses}}


def _post(summary: str, schema: dict, body=None) -> dict:
    """A POST (an action): needs the bearer token, 403 without."""
    op = {"summary": summary, "parameters": [JOB_PARAM], "security": AUTH,
          "responses": {"200": _json(schema), "403": _json(ERROR, "no token configured, or not this one"),
                        "404": _json(ERROR, "no such job"), "409": _json(ERROR, "not possible in this state")}}
    if body:
        op["requestBody"] = {"required": True, "content": {"application/json": {"schema": body}}}
        op["responses"]["400"] = _json(ERROR, "a bad body")
    return {"post": op}


def openapi() -> dict:
    """The description (a fresh dict)."""
    return {
        "openapi": "3.1.0",
        "info": {"title": "rayfarm dashboard API", "version": "1"},
        "components": {"securitySchemes": {"bearer": {"type": "http", "scheme": "bearer"}}},
        "paths": {
            "/api/jobs": _get("every job, in submit order", _obj(jobs={"type": "array", "items": JOB_SUMMARY})),
            "/api/jobs/{job}": _get("one job",
                                    {**JOB_SUMMARY, "required": JOB_SUMMARY["required"] + ["frames", "size"]},
                                    [JOB_PARAM]),
            "/api/jobs/{job}/frames": _get("its frames and tiles",
                                           _obj(job={"type": "string"}, frames={"type": "array", "items": FRAME}),
                                           [JOB_PARAM]),
            "/api/jobs/{job}/frames/{frame}.png": _get("a written frame's PNG", {}, [JOB_PARAM, FRAME_PARAM],
                                                       media="image/png"),
            "/api/jobs/{job}/contact-sheet.png": _get("the contact sheet", {}, [JOB_PARAM], media="image/png"),
            "/api/jobs/{job}/events": _get(
                "its event log, oldest first", _obj(job={"type": "string"}, events={"type": "array", "items": EVENT}),
                [JOB_PARAM] + [{"name": n, "in": "query", "required": False, "schema": {"type": "integer"}}
                               for n in ("frame", "tile", "count")]),
            "/api/workers": _get("workers", _obj(workers={"type": "array", "items": WORKER})),
            "/api/jobs/{job}/cancel": _post("cancel (rayfarm cancel)", _obj(job={"type": "string"},
                                                                             state={"type": "string"})),
            "/api/jobs/{job}/retry": _post("requeue dead tiles or resume a cancelled job (rayfarm retry)",
                                           _obj(job={"type": "string"}, state={"type": "string"},
                                                action={"enum": ["retried", "resumed"]},
                                                tiles={"type": "integer"})),
            "/api/jobs/{job}/priority": _post("set the priority", _obj(job={"type": "string"},
                                                                         priority={"type": "integer"}),
                                              body=_obj(priority={"type": "integer"})),
        },
    }
