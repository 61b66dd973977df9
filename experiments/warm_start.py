"""Start-up cost of ``rtguide explore``: a cold run (an empty persistent compilation cache) and a
warm one (the cache the cold run filled), each a fresh process, with the seconds JAX spent
tracing, lowering and compiling in each (``metrics.json``'s ``compile``, from jax.monitoring).
The target: the warm run spends <= 10 s compiling.

    python experiments/warm_start.py [-- EXPLORE ARGS...]   (default: the quick start, no args)
    -> experiments/results/warm_start.json
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

import common  # beside this script


def run(cache: str, out: str, extra: list[str]) -> dict:
    env = {**os.environ, "RTGUIDE_CACHE_DIR": cache}
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "rtguide_jax.cli", "explore", "--out", out, "--quiet", *extra],
                          env=env, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"rtguide explore failed ({proc.returncode}):\n{proc.stderr[-3000:]}")
    with open(os.path.join(out, "metrics.json")) as f:
        metrics = json.load(f)
    return {"process_wall_s": round(wall, 2), "run_wall_s": round(metrics["wall_time_s"], 2),
            "steps": metrics["steps"], "compute_per_step_s": metrics["compute_per_step_s"], "compile": metrics["compile"],
            **{k: metrics.get(k) for k in ("psnr", "coverage", "collisions")}}


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--note", default="")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("explore_args", nargs=argparse.REMAINDER, help="after --: arguments of rtguide explore")
    args = ap.parse_args()
    extra = [a for a in args.explore_args if a != "--"]
    machine = common.provenance(args.note, __file__)
    with tempfile.TemporaryDirectory() as tmp:
        cache = os.path.join(tmp, "cache")
        cold = run(cache, os.path.join(tmp, "cold"), extra)
        print("cold", json.dumps(cold), flush=True)
        warm = run(cache, os.path.join(tmp, "warm"), extra)
        print("warm", json.dumps(warm), flush=True)
    machine["load_average_end"] = list(os.getloadavg())
    out = {"machine": machine, "command": "rtguide explore " + " ".join(extra), "cold": cold, "warm": warm,
           "target": {"warm compile_s <= 10": warm["compile"]["total_s"] <= 10.0}}
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "warm_start.json"), "w") as f:
        json.dump(out, f, indent=2)


if __name__ == "__main__":
    main()
