"""The dashboard's Starlette app: pages, the JSON API, the actions and ``/metrics``.

Every read goes through :mod:`rayfarm.status` (the read model ``rayfarm status`` uses);
every change through the queue operations the CLI's ``cancel`` and ``retry`` use. The
endpoints are plain functions, which Starlette runs in its thread pool, so the blocking
Redis client is fine here. Files are served only when the job's own records name them
(its outputs and contact sheet): a request never says a path.
"""

import secrets
from pathlib import Path

from starlette.applications import Starlette
from starlette.responses import FileResponse, JSONResponse, Response
from starlette.routing import Mount, Route
from starlette.staticfiles import StaticFiles

from rayfarm import queue as q
from rayfarm import status
from rayfarm.errors import QueueError

STATIC = Path(__file__).resolve().parent / "static"


class Refused(Exception):
    """A request the dashboard answers with ``status`` and ``{"error": message}``."""

    def __init__(self, status_code: int, message: str):
        super().__init__(message)
        self.status_code = status_code


class Dashboard:
    """The endpoints, over one FarmQueue; ``token`` guards every POST (None: all refused)."""

    def __init__(self, farm, token=None):
        self.farm = farm
        self.token = token or None

    # helpers -------------------------------------------------------------------

    def job_id(self, request) -> str:
        """The job the path names (an id or a name), or 404."""
        try:
            return self.farm.resolve(request.path_params["job"])
        except QueueError as exc:
            raise Refused(404, str(exc)) from None

    def authorize(self, request) -> None:
        """Refuse (403) a state-changing request without the configured bearer token."""
        if self.token is None:
            raise Refused(403, "actions are off: start `rayfarm dashboard` with --token or $RAYFARM_DASHBOARD_TOKEN")
        scheme, _, given = request.headers.get("authorization", "").partition(" ")
        if scheme.lower() != "bearer" or not secrets.compare_digest(given.strip().encode(), self.token.encode()):
            raise Refused(403, "this action needs the header `Authorization: Bearer TOKEN` with the dashboard's token")

    # reads ------------------------------------------------------------------------

    def jobs(self, request):
        """Every job's summary, in submit order (``rayfarm status --json``'s ``jobs``)."""
        now = self.farm.clock()
        return {"jobs": [status.job_summary(self.farm, j, now) for j in self.farm.job_ids()]}

    def job(self, request):
        """One job's summary, with its frame numbers and its frame and tile size."""
        job_id = self.job_id(request)
        meta = self.farm.job(job_id)
        out = status.job_summary(self.farm, job_id)
        s = meta.get("settings") or {}
        out["frames"] = [int(f) for f in meta.get("frames") or []]
        out["size"] = {"width": s.get("width"), "height": s.get("height"), "tile": s.get("tile")}
        return out

    def frames(self, request):
        """The job's frames with each tile's state (:func:`rayfarm.status.frame_grid`)."""
        job_id = self.job_id(request)
        return {"job": job_id, "frames": status.frame_grid(self.farm, job_id, self.farm.job(job_id))}

    def events(self, request):
        """The job's event log, oldest first, each with its ``text`` as ``rayfarm logs`` says it."""
        job_id = self.job_id(request)
        frame, tile, count = (_int_param(request, n) for n in ("frame", "tile", "count"))
        events = self.farm.events(job_id, frame=frame, tile=tile, count=count)
        return {"job": job_id, "events": [dict(e, text=status.event_text(e)) for e in events]}

    def workers(self, request):
        """Workers with their activity, tile, heartbeat age and BVH cache hit rates."""
        now = self.farm.clock()
        return {"workers": [status.dashboard_worker(w, now) for w in self.farm.workers()]}

    def frame_png(self, request):
        """A written frame's PNG: the one its job's outputs record names."""
        job_id = self.job_id(request)
        frame = _int(request.path_params["frame"], "frame")
        pngs = [p for p in self.farm.outputs(job_id).get(frame, []) if str(p).endswith(".png")]
        if not pngs:
            raise Refused(404, f"frame {frame} of {job_id} has no PNG written")
        return _recorded_file(pngs[0])

    def contact_sheet(self, request):
        """The job's contact sheet, where its record says it was written."""
        job_id = self.job_id(request)
        path = self.farm.progress(job_id).get("contact_sheet")
        if not path:
            raise Refused(404, f"{job_id} has no contact sheet (written once the job is done)")
        return _recorded_file(path)

    # actions ------------------------------------------------------------------------

    def cancel(self, request):
        """``rayfarm cancel``: 409 when the job has nothing to cancel."""
        self.authorize(request)
        job_id = self.job_id(request)
        if not self.farm.cancel(job_id):
            raise Refused(409, f"{job_id} is {self.farm.state(job_id)}; nothing to cancel")
        return {"job": job_id, "state": self.farm.state(job_id)}

    def retry(self, request):
        """``rayfarm retry``: requeue dead tiles, or resume a cancelled job."""
        from rayfarm.scheduler.commands import retry_job

        self.authorize(request)
        job_id = self.job_id(request)
        try:
            result = retry_job(self.farm, job_id)
        except QueueError as exc:
            raise Refused(409, str(exc)) from None
        return dict(result, job=job_id, state=self.farm.state(job_id))

    async def priority(self, request):
        """Set the job's priority: body ``{"priority": N}``."""
        self.authorize(request)
        try:
            body = await request.json()
        except ValueError:
            raise Refused(400, 'the body must be JSON: {"priority": N}') from None
        value = body.get("priority") if isinstance(body, dict) else None
        return await _in_thread(self._set_priority, request, value)

    def _set_priority(self, request, value):
        """The blocking half of :meth:`priority`."""
        from rayfarm.limits import MAX_PRIORITY, MIN_PRIORITY

        job_id = self.job_id(request)
        if isinstance(value, bool) or not isinstance(value, int) or not MIN_PRIORITY <= value <= MAX_PRIORITY:
            raise Refused(400, f"priority must be an integer from {MIN_PRIORITY} to {MAX_PRIORITY}, not {value!r}")
        self.farm.set_priority(job_id, value)
        return {"job": job_id, "priority": value}

    # the app --------------------------------------------------------------------

    def routes(self) -> list:
        """Every route (the API paths are described in :mod:`rayfarm.dashboard.openapi`)."""
        from rayfarm.dashboard.metrics import metrics_endpoint
        from rayfarm.dashboard.openapi import openapi

        api = [
            ("/api/jobs", self.jobs), ("/api/jobs/{job}", self.job), ("/api/jobs/{job}/frames", self.frames),
            ("/api/jobs/{job}/events", self.events), ("/api/workers", self.workers),
            ("/api/jobs/{job}/frames/{frame}.png", self.frame_png),
            ("/api/jobs/{job}/contact-sheet.png", self.contact_sheet),
        ]
        actions = [("/api/jobs/{job}/cancel", self.cancel), ("/api/jobs/{job}/retry", self.retry),
                   ("/api/jobs/{job}/priority", self.priority)]
        return ([Route(path, _endpoint(f), methods=["GET"]) for path, f in api]
                + [Route(path, _endpoint(f), methods=["POST"]) for path, f in actions]
                + [Route("/api/openapi.json", lambda request: JSONResponse(openapi()), methods=["GET"]),
                   Route("/metrics", metrics_endpoint(self.farm), methods=["GET"]),
                   Route("/", _page("index.html"), methods=["GET"]),
                   Route("/jobs/{job}", _page("job.html"), methods=["GET"]),
                   Mount("/static", StaticFiles(directory=STATIC), name="static")])


def create_app(farm, token=None) -> Starlette:
    """The dashboard app over ``farm`` (a FarmQueue); POSTs need ``token``."""
    return Starlette(routes=Dashboard(farm, token).routes())


# --- small pieces -----------------------------------------------------------------


def _endpoint(func):
    """A Starlette endpoint from ``func(request) -> dict | Response``; a :class:`Refused`
    becomes its status and ``{"error": ...}``."""
    import inspect

    if inspect.iscoroutinefunction(func):
        async def endpoint(request):
            try:
                return _respond(await func(request))
            except Refused as exc:
                return JSONResponse({"error": str(exc)}, status_code=exc.status_code)
        return endpoint

    def endpoint(request):
        try:
            return _respond(func(request))
        except Refused as exc:
            return JSONResponse({"error": str(exc)}, status_code=exc.status_code)
    return endpoint


def _respond(value):
    """A Response as is, anything else as JSON."""
    return value if isinstance(value, Response) else JSONResponse(value)


async def _in_thread(func, *args):
    """Run a blocking ``func`` in Starlette's thread pool."""
    from starlette.concurrency import run_in_threadpool

    return await run_in_threadpool(func, *args)


def _page(name: str):
    """An endpoint serving one static HTML page (its script reads the URL)."""
    def page(request):
        return FileResponse(STATIC / name, media_type="text/html")
    return page


def _int(value, name: str) -> int:
    """``value`` as an int, or 400."""
    try:
        return int(value)
    except (TypeError, ValueError):
        raise Refused(400, f"{name} must be an integer, not {value!r}") from None


def _int_param(request, name: str):
    """Query parameter ``name`` as an int, None when absent."""
    value = request.query_params.get(name)
    return None if value in (None, "") else _int(value, name)


def _recorded_file(path) -> FileResponse:
    """A file a job's records name, or 404 when it is gone from disk."""
    p = Path(path)
    if not p.is_file():
        raise Refused(404, f"{p} is recorded but not on this machine's disk")
    return FileResponse(p)
