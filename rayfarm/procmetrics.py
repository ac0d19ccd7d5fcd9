"""``--metrics-port``: a worker's or a scheduler's own Prometheus histograms.

What only the process that did the work can time (the dashboard's ``/metrics`` reads
everything else from Redis):

==================================  =============================================
``rayfarm_tile_render_seconds``     one tile's render on the device (a worker)
``rayfarm_frame_assembly_seconds``  one frame assembled from its tiles, written and
                                    verified (a scheduler)
==================================  =============================================

They live in prometheus_client's default registry, so the endpoint also carries the
client's process and Python metrics. A process started without ``--metrics-port``
still counts (a few nanoseconds per tile) but serves nothing.
"""

from prometheus_client import Histogram, start_http_server

# a tile takes milliseconds (a small tile on a GPU) to minutes (a big one with many samples)
TILE_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0, 300.0)
FRAME_BUCKETS = (0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.5, 5.0, 10.0, 30.0, 60.0, 120.0)

TILE_RENDER_SECONDS = Histogram("rayfarm_tile_render_seconds", "seconds one tile took to render",
                                buckets=TILE_BUCKETS)
FRAME_ASSEMBLY_SECONDS = Histogram("rayfarm_frame_assembly_seconds",
                                   "seconds one frame took to assemble, write and verify", buckets=FRAME_BUCKETS)


def add_arguments(p) -> None:
    """``--metrics-port`` and ``--metrics-host`` on a long-running command."""
    p.add_argument("--metrics-port", type=int, default=None, metavar="PORT",
                   help="serve this process's Prometheus metrics on PORT (default: none)")
    p.add_argument("--metrics-host", default="127.0.0.1", metavar="HOST",
                   help="address for --metrics-port (default 127.0.0.1; 0.0.0.0 in a pod)")


def serve(args) -> None:
    """Start the metrics endpoint in a daemon thread if ``--metrics-port`` was given."""
    if args.metrics_port is not None:
        start_http_server(args.metrics_port, addr=args.metrics_host)
