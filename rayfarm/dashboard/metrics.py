"""``/metrics``: the farm in Prometheus text, computed from Redis at scrape time.

Nothing is kept in this process: each scrape reads the same snapshot as ``rayfarm
status --json`` (:func:`rayfarm.status.snapshot`) and sums it with
:func:`rayfarm.status.farm_totals`, so any number of dashboards report the same values.
The queue depth is the length of ``rayfarm:queued-tiles`` (what KEDA scales on).

=====================================  =========  =========================================
``rayfarm_tiles_done_total``           counter    tiles stored, over every job in Redis
``rayfarm_tiles_failed_total``         counter    tiles that failed at least once
``rayfarm_rays_total``                 counter    rays traced (as the jobs record them)
``rayfarm_tiles_dead``                 gauge      dead-lettered tiles waiting for ``retry``
``rayfarm_tiles_queued``               gauge      tiles queued in the jobs' streams
``rayfarm_tiles_running``              gauge      tiles leased to workers now
``rayfarm_queue_depth``                gauge      LLEN of ``rayfarm:queued-tiles``
``rayfarm_jobs{state}``                gauge      jobs by state
``rayfarm_workers{state}``             gauge      workers: active, idle, lost, stopped
=====================================  =========  =========================================

The counters are sums over the jobs Redis still holds, so one drops when ``rayfarm
gc`` collects a job (and ``tiles_failed`` when a done job's per-tile records expire, a
week on); Prometheus' ``rate()`` reads such a drop as a counter reset.
"""

from prometheus_client import CONTENT_TYPE_LATEST, CollectorRegistry, generate_latest
from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

from rayfarm import status

COUNTERS = (("tiles_done", "tiles stored, over every job in Redis"),
            ("tiles_failed", "tiles that failed at least once"),
            ("rays", "rays traced, as the jobs record them"))
GAUGES = (("tiles_dead", "dead-lettered tiles waiting for retry"),
          ("tiles_queued", "tiles queued in the jobs' streams"),
          ("tiles_running", "tiles leased to workers now"))


class FarmCollector:
    """A prometheus_client collector reading the farm on every scrape."""

    def __init__(self, farm):
        self.farm = farm

    def collect(self):
        """The metric families of one snapshot (module doc)."""
        state = status.snapshot(self.farm, self.farm.job_ids())
        totals = status.farm_totals(state["jobs"], state["workers"])
        for name, text in COUNTERS:
            yield CounterMetricFamily(f"rayfarm_{name}", text, value=totals[name])
        for name, text in GAUGES:
            yield GaugeMetricFamily(f"rayfarm_{name}", text, value=totals[name])
        yield GaugeMetricFamily("rayfarm_queue_depth", "tiles queued farm-wide (LLEN rayfarm:queued-tiles)",
                                value=self.farm.queued_tiles())
        by_priority = GaugeMetricFamily("rayfarm_queue_depth_by_priority", "tiles queued, by their job's priority",
                                        labels=["priority"])
        for priority, n in sorted(totals["queued_by_priority"].items()):
            by_priority.add_metric([priority], n)
        yield by_priority
        yield CounterMetricFamily("rayfarm_lease_expiries", "tile leases that ran out (worker died or hung)",
                                  value=self.farm.lease_expiries())
        hits = CounterMetricFamily("rayfarm_bvh_cache_hits", "BVH cache hits by tier, over the live workers",
                                   labels=["tier"])
        for tier, n in totals["bvh_hits"].items():
            hits.add_metric([tier], n)
        yield hits
        yield CounterMetricFamily("rayfarm_bvh_builds", "BVHs built (cache misses), over the live workers",
                                  value=totals["bvh_builds"])
        for family, text in (("jobs", "jobs by state"), ("workers", "workers by state")):
            g = GaugeMetricFamily(f"rayfarm_{family}", text, labels=["state"])
            for label, n in totals[family].items():
                g.add_metric([label], n)
            yield g


def metrics_text(farm) -> bytes:
    """The Prometheus text exposition of the farm now."""
    registry = CollectorRegistry(auto_describe=False)
    registry.register(FarmCollector(farm))
    return generate_latest(registry)


def metrics_endpoint(farm):
    """The Starlette endpoint serving :func:`metrics_text`."""
    from starlette.responses import Response

    def endpoint(request):
        return Response(metrics_text(farm), media_type=CONTENT_TYPE_LATEST)
    return endpoint
