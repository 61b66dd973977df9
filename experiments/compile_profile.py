"""Where the wall time of `rtguide explore` goes to compilation: runs the CLI in this process
with JAX's compile log on and tallies, per jitted function, how often it was compiled (tracing,
lowering, XLA) and for how long, with the shapes of each compile of the slowest ones.

        python experiments/compile_profile.py --tag _s16            # the quick start, as users run it
        python experiments/compile_profile.py --budget 40 -- --scene room0 --tag _room0

Writes experiments/results/compile_profile{tag}.json: the run's wall time, the compile seconds
per function, and the metrics the run wrote.  Compile times are wall seconds on this machine
(what a user waits for); run it alone for figures that compare.
"""

from __future__ import annotations

import argparse
import collections
import json
import logging
import os
import re
import sys
import tempfile
import time

import jax

sys.path.insert(0, os.path.dirname(__file__))
from timing import machine_info  # noqa: E402

_FINISHED = re.compile(r"Finished (tracing \+ transforming|jaxpr to MLIR module conversion|XLA compilation) "
                       r"(?:of )?(\S+?)(?: for jit)? in ([0-9.eE+-]+) sec")
_COMPILING = re.compile(r"Compiling (\S+) with global shapes and types \((.*)\)\. Argument mapping")
_STAGE = {"tracing + transforming": "trace", "jaxpr to MLIR module conversion": "lower", "XLA compilation": "xla"}


class _Tally(logging.Handler):
    """Collects JAX's compile log lines (jax_log_compiles) as they are emitted."""

    def __init__(self):
        super().__init__(logging.DEBUG)
        self.seconds = collections.defaultdict(lambda: collections.defaultdict(float))
        self.count = collections.defaultdict(collections.Counter)
        self.shapes = collections.defaultdict(list)

    def emit(self, record):
        msg = record.getMessage()
        m = _FINISHED.search(msg)
        if m:
            stage, name = _STAGE[m.group(1)], m.group(2)
            self.seconds[name][stage] += float(m.group(3))
            self.count[name][stage] += 1
            return
        m = _COMPILING.search(msg)
        if m:
            shapes = re.sub(r"ShapedArray\(([^)]*)\)", r"\1", m.group(2))
            self.shapes[m.group(1)].append(shapes[:400])


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--budget", type=float, default=None, help="simulated seconds (default: the CLI's)")
    ap.add_argument("--tag", default="", help="suffix of the result file")
    ap.add_argument("--out", default=os.path.join(os.path.dirname(__file__), "results"))
    ap.add_argument("--keep", default=None, metavar="DIR", help="the run's output folder (default: a temporary one)")
    ap.add_argument("cli", nargs="*", help="more `rtguide explore` arguments, after --")
    args = ap.parse_args(argv)

    from rtguide_jax import cli

    tally = _Tally()
    # JAX's modules log under "jax._src..."; their records reach the "jax" logger, and only it
    # holds the tally (a handler on a child as well would count each record twice).
    logger = logging.getLogger("jax")
    logger.addHandler(tally)
    logger.setLevel(logging.DEBUG)
    logger.propagate = False  # the log lines go to the tally only (the progress bar stays readable)
    jax.config.update("jax_log_compiles", True)

    with tempfile.TemporaryDirectory() as tmp:
        out_dir = args.keep or os.path.join(tmp, "run")
        argv_cli = ["explore", "--out", out_dir] + (["--budget", str(args.budget)] if args.budget else []) + args.cli
        t0 = time.perf_counter()
        rc = cli.main(argv_cli)
        wall = time.perf_counter() - t0
        metrics = {}
        if os.path.exists(os.path.join(out_dir, "metrics.json")):
            with open(os.path.join(out_dir, "metrics.json")) as f:
                metrics = json.load(f)
    if rc != 0:
        raise SystemExit(f"rtguide explore exited with {rc}")

    per = []
    for name in tally.seconds:
        s = tally.seconds[name]
        per.append(dict(function=name, compiles=tally.count[name]["xla"], xla_s=round(s["xla"], 2),
                        lower_s=round(s["lower"], 2), trace_s=round(s["trace"], 2),
                        total_s=round(s["xla"] + s["lower"] + s["trace"], 2)))
    per.sort(key=lambda r: -r["total_s"])
    total = sum(r["total_s"] for r in per)
    res = dict(machine=machine_info(), cli=argv_cli[:1] + argv_cli[3:], wall_s=round(wall, 1),
               compile_s=round(total, 1), compile_share=round(total / wall, 3),
               compiles=sum(r["compiles"] for r in per), by_function=per,
               shapes={r["function"]: tally.shapes.get(r["function"], []) for r in per[:6]},
               metrics=metrics)
    os.makedirs(args.out, exist_ok=True)
    path = os.path.join(args.out, f"compile_profile{args.tag}.json")
    with open(path, "w") as f:
        json.dump(res, f, indent=1)
    print(f"wall {wall:.0f} s, compiling {total:.0f} s ({100 * total / wall:.0f}%) in {res['compiles']} compiles")
    for r in per[:10]:
        print(f"  {r['total_s']:7.1f} s  {r['compiles']:4d}x  {r['function']}")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
