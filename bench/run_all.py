"""Run every benchmark in bench/ in turn (``make bench``).

Each script prints its table and updates its own section of docs/BENCHMARKS.md.
"""

import pathlib
import subprocess
import sys

BENCH = pathlib.Path(__file__).resolve().parent
SCRIPTS = ["bench_build.py", "bench_render.py", "bench_farm.py", "bench_cache.py", "bench_tradeoff.py", "bench_animation.py",
           "bench_load.py"]


def main() -> int:
    """Run each script that exists; return non-zero if any failed."""
    failed = []
    for name in SCRIPTS:
        path = BENCH / name
        if not path.exists():
            print(f"skip {name}: not present")
            continue
        print(f"== {name}", flush=True)
        if subprocess.call([sys.executable, str(path)]) != 0:
            failed.append(name)
    if failed:
        print("failed:", ", ".join(failed))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
