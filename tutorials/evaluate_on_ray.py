"""# Evaluate on Ray: one Ray task per (policy, task, seed) cell of the benchmark

`ca-env bench run --backend ray` sends every cell of the suite to Ray instead of a local
process pool; the driver stays the only writer of the SQLite file, so the rows are the same as
the process backend's (a test checks it), a killed worker loses no row, and a run resumes
where it stopped. On a cluster, pass `--address auto` (every node needs ca_env installed at the
same commit). Needs the `ray` extra.

Run it (two small tasks, two policies, a local Ray of 2 CPUs; about 30 s):

```sh
.venv/bin/python tutorials/evaluate_on_ray.py --out tutorial-out/
```

It prints the ranked table of the two policies and the rows stored per backend.
"""

from __future__ import annotations

import argparse
import os
from pathlib import Path

os.environ.setdefault("OMP_WAIT_POLICY", "passive")

from ca_env.bench.runner import run_suite
from ca_env.bench.store import ResultStore
from ca_env.bench.suite import get_suite
from ca_env.cli import main as ca_env_cli


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0].lstrip("# "))
    parser.add_argument("--out", default="tutorial-out", help="folder for the results database")
    parser.add_argument("--tasks", nargs="+", default=["flat-3x2", "flat-6x3"])
    parser.add_argument("--num-cpus", type=int, default=2, help="CPUs of the local Ray")
    args = parser.parse_args()
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    db = out / "ray-results.sqlite"
    db.unlink(missing_ok=True)

    import ray

    ray.init(num_cpus=args.num_cpus, include_dashboard=False, log_to_driver=False)
    try:
        # The Python route: run_suite plans the missing cells and stores each row as it arrives.
        suite = get_suite("v0")
        with ResultStore(db) as store:
            counts = run_suite(suite, store, ["five", "random"], args.tasks, backend="ray", progress=False)
            print(f"ray backend: {counts}")
            again = run_suite(suite, store, ["five", "random"], args.tasks, backend="ray", progress=False)
            print(f"run again (resume, nothing left to do): {again}")
    finally:
        ray.shutdown()
    # The same database, read by the CLI: the ranking as `make run` prints it.
    assert ca_env_cli(["bench", "show", "--db", str(db)]) == 0


if __name__ == "__main__":
    main()
