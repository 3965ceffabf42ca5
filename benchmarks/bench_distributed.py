"""Throughput against processes and devices (issue 14), and the cost of a merge.

```
python benchmarks/bench_distributed.py [--layouts 1x1,1x2,2x1] [--size 64] [--spp 64]
        [--replications 1000] [--samples 1000] [--repeats 2] [--json FILE]
```

Each layout PxD runs P worker processes (loopback, ``jax.distributed``) of D CPU
devices each (``JAX_NUM_CPU_DEVICES``), and times two workloads through the harness:

* ``cornell``: the Cornell box at ``--size``² pixels and ``--spp`` (``render``, path
  tracer with NEE, ``ThroughputRoulette(5, 0.95)``, as ``bench_cornell.py``);
* ``calibration``: the shape of a calibration run, ``--replications`` copies of the
  furnace query (albedo 0.8, roulette q = 0.3) of ``--samples`` samples each, record
  depth 1 (``mcrender.stats.calibration.replicate``).

A warm-up run compiles; then ``--repeats`` runs with new seeds, the median of process
0's wall seconds (compilation excluded) is reported, with the merged results' bits
checked equal across layouts.  Also measured: the bytes each chunk publishes, and
the round trip of one chunk's payload through the coordinator's key-value store.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def _workload(name: str, args):
    import numpy as np

    from mcrender import termination
    from mcrender.estimators import path
    from mcrender.estimators.camera import through_camera
    from mcrender.scenes import analytic, mesh
    from mcrender.types import Ray

    if name == "cornell":
        loaded = mesh.load("cornell-box")
        cam = loaded.camera.with_resolution(args.size, args.size)
        est = through_camera(path.build(path.PathOptions(nee=True)), cam)
        params = path.PathParams(termination.ThroughputRoulette(5, 0.95))
        q = args.size * args.size
        rays = Ray(np.zeros((q, 3), np.float32), np.zeros((q, 3), np.float32))
        return est, loaded.scene, rays, params, args.spp
    scene = analytic.furnace_sphere(albedo=0.8)
    est = path.build(path.PathOptions())
    params = path.PathParams(termination.RussianRoulette(q=0.3))
    r = args.replications
    rays = Ray(np.zeros((r, 3), np.float32),
               np.tile(np.float32([0, 0, 1]), (r, 1)))  # fmt: skip
    return est, scene, rays, params, args.samples


def _digest(res) -> str:
    import numpy as np

    h = hashlib.sha256()
    for m in (res.estimate, res.per_bounce, res.rays, res.path_length):
        for f in m:
            h.update(np.ascontiguousarray(f).tobytes())
    return h.hexdigest()[:16]


def worker(args) -> None:
    """One process of a layout: time both workloads, print JSON on process 0."""
    import numpy as np

    from mcrender import distributed
    from mcrender.io import checkpoint
    from mcrender.stats import harness

    exchange = None
    if args.processes > 1:
        exchange = distributed.initialize(args.coordinator, args.processes,
                                          args.process_id)  # fmt: skip
    out = {}
    with harness.session(harness.Session(exchange)):
        for name in ("cornell", "calibration"):
            est, scene, rays, params, n = _workload(name, args)
            depth = 1
            first = harness.run(est, scene, rays, params, n, seed=0,
                                record_depth=depth)  # fmt: skip
            seconds, digests = [], set()
            for rep in range(args.repeats):
                res = harness.run(est, scene, rays, params, n, seed=1 + rep,
                                  record_depth=depth)  # fmt: skip
                seconds.append(res.seconds)
                digests.add(_digest(res))
            q = rays.origin.shape[0]
            qb, sc, _, _ = harness.grid(q, n)
            chunks = -(-q // qb) * -(-n // sc)
            payload = harness._payload(
                (first.estimate, first.per_bounce, first.rays, first.path_length,
                 first.terminated_by_rr), 0.0,
            )  # fmt: skip
            payload = {k: v[: min(qb, q)] for k, v in payload.items() if v.ndim}
            size = len(checkpoint.to_bytes(payload))
            trip = None
            if exchange is not None:
                start = time.perf_counter()
                for k in range(5):
                    key = f"bench/{name}/{k}/{exchange.index}"
                    exchange.put(key, payload)
                    exchange.first([f"bench/{name}/{k}/{1 - exchange.index % 2}"])
                trip = (time.perf_counter() - start) / 5
            out[name] = {
                "samples": q * n, "chunks": chunks, "queries_per_chunk": qb,
                "samples_per_chunk": sc, "seconds": statistics.median(seconds),
                "samples_per_second": q * n / statistics.median(seconds),
                "bytes_per_chunk": size, "round_trip_seconds": trip,
                "digests": sorted(digests), "compile_seconds": first.compile_seconds,
                "paths_per_sample": float(np.mean(first.path_length.mean)),
            }  # fmt: skip
    if exchange is None or exchange.index == 0:
        print(json.dumps(out), flush=True)
    if exchange is not None:  # leave together (JAX's shutdown barrier)
        if exchange.index == 0:
            exchange.put("bench/done", {})
        else:
            exchange.first(["bench/done"])


def merge_costs(queries: int = 4096, repeats: int = 20) -> dict:
    """Process 0's serial work per chunk: decode a payload of ``queries`` queries
    and fold it (K = 1 and 8 per-depth rows), and the payload's size."""
    import numpy as np

    from mcrender.io import checkpoint
    from mcrender.stats import harness
    from mcrender.stats import moments as mom

    out = {}
    rng = np.random.default_rng(0)
    for depth in (1, 8):

        def moments(shape):
            return mom.to_host(mom.from_samples(rng.exponential(size=(64, *shape)), 0))

        q = queries
        parts = (moments((q, 4)), moments((q, depth, 4)), moments((q,)),
                 moments((q,)), np.ones(q))  # fmt: skip
        blob = checkpoint.to_bytes(harness._payload(parts, 1.0))
        fold = harness._Fold(1)
        start = time.perf_counter()
        for _ in range(repeats):
            fold.add(0, harness._unpayload(checkpoint.from_bytes(blob)[0])[0])
        out[depth] = {"bytes": len(blob),
                      "seconds": (time.perf_counter() - start) / repeats}  # fmt: skip
    return out


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def layout(p: int, d: int, args) -> dict:
    env = dict(os.environ, PYTHONPATH=str(ROOT), JAX_NUM_CPU_DEVICES=str(d))
    port = _free_port()
    base = [sys.executable, __file__, "--worker", "--processes", str(p),
            "--coordinator", f"127.0.0.1:{port}", "--size", str(args.size),
            "--spp", str(args.spp), "--replications", str(args.replications),
            "--samples", str(args.samples), "--repeats", str(args.repeats)]  # fmt: skip
    procs = [subprocess.Popen(base + ["--process-id", str(i)], env=env,
                              stdout=subprocess.PIPE, text=True)
             for i in range(p)]  # fmt: skip
    outs = [proc.communicate(timeout=3600)[0] for proc in procs]
    if any(proc.returncode for proc in procs):
        raise SystemExit(f"layout {p}x{d} failed")
    return json.loads(outs[0].strip().splitlines()[-1])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--layouts", default="1x1,1x2,2x1")
    parser.add_argument("--size", type=int, default=64)
    parser.add_argument("--spp", type=int, default=64)
    parser.add_argument("--replications", type=int, default=1000)
    parser.add_argument("--samples", type=int, default=1000)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--json", type=Path, default=None)
    parser.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    parser.add_argument("--processes", type=int, default=1, help=argparse.SUPPRESS)
    parser.add_argument("--process-id", type=int, default=0, help=argparse.SUPPRESS)
    parser.add_argument("--coordinator", default=None, help=argparse.SUPPRESS)
    args = parser.parse_args()
    if args.worker:
        worker(args)
        return
    costs = merge_costs()
    for depth, c in costs.items():
        print(
            f"merge of a 4096-query chunk, record_depth {depth}: {c['bytes']} B, "
            f"{c['seconds'] * 1e3:.2f} ms to decode and fold"
        )
    results = {"merge_costs": costs}
    for item in args.layouts.split(","):
        p, d = (int(x) for x in item.split("x"))
        results[item] = layout(p, d, args)
    base = results[args.layouts.split(",")[0]]
    print(f"{'layout':>7} {'workload':>12} {'Msamples/s':>11} {'speed-up':>9} "
          f"{'chunks':>7} {'B/chunk':>9} {'round trip':>11} same bits")  # fmt: skip
    for item, res in results.items():
        if item == "merge_costs":
            continue
        for name, r in res.items():
            trip = r["round_trip_seconds"]
            print(f"{item:>7} {name:>12} {r['samples_per_second'] / 1e6:11.3f} "
                  f"{r['samples_per_second'] / base[name]['samples_per_second']:9.2f} "
                  f"{r['chunks']:7d} {r['bytes_per_chunk']:9d} "
                  f"{'' if trip is None else f'{trip * 1e3:.2f} ms':>11} "
                  f"{r['digests'] == base[name]['digests']}")  # fmt: skip
    if args.json is not None:
        args.json.write_text(json.dumps(results, indent=2) + "\n")


if __name__ == "__main__":
    main()
