"""``rayfarm dashboard``: the farm in a browser, a JSON API and Prometheus metrics.

A Starlette app (:mod:`.app`) served by uvicorn. It reads the farm through the same
status read model as ``rayfarm status`` (:mod:`rayfarm.status`) and changes it only
through the queue operations the CLI uses (``cancel``, ``retry``, the job's priority).

==========================================  =============================================
``GET /``, ``GET /jobs/{job}``               the pages (plain HTML + JS, polling the API
                                             every second)
``GET /api/jobs``                            every job's summary (``status --json``'s)
``GET /api/jobs/{job}``                      one job's summary and its tile size
``GET /api/jobs/{job}/frames``               its frames, each tile's state (queued,
                                             leased by whom, done, dead)
``GET /api/jobs/{job}/frames/{frame}.png``   a written frame's PNG (named by the job's
                                             records only, never a path from the request)
``GET /api/jobs/{job}/contact-sheet.png``    the done job's contact sheet
``GET /api/jobs/{job}/events``               its event log (``rayfarm logs``), ``frame``,
                                             ``tile`` and ``count`` query filters
``GET /api/workers``                         workers: activity, tile, heartbeat age,
                                             BVH cache hit rates per tier
``POST /api/jobs/{job}/cancel|retry``        the CLI's ``cancel`` / ``retry``
``POST /api/jobs/{job}/priority``            ``{"priority": N}``
``GET /api/openapi.json``                    the API's description (:mod:`.openapi`)
``GET /metrics``                             Prometheus text (:mod:`.metrics`)
==========================================  =============================================

Every POST needs ``Authorization: Bearer TOKEN`` with the token given by ``--token`` or
``$RAYFARM_DASHBOARD_TOKEN``; with none configured every POST is refused (403). It binds
to 127.0.0.1 unless told otherwise.
"""
