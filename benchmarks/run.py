"""Every benchmark in one table, beside the issues' targets and the peers of the same run.

Run: python benchmarks/run.py [--quick] [--only fk ik ...] [--json benchmarks/results.json]

Runs each benchmark script in a fresh process (so that every "first s" is a first call
in a new process, compile included, as a user's script pays it), gathers the figures the
scripts write with ``--json``, and prints one table: the figure, jaxhand's value, the
peer measured in the same run and the ratio to it (above 1: jaxhand ahead), the share
converged (solvers), the compile time where a script compiles ahead of time, the first
call (compile included unless compiled ahead), and the target with whether it is met. The table and the machine it ran on are
also written as JSON. ``--quick`` runs smaller sizes (a check that every script runs,
not figures to quote). Peers that are not project dependencies (roboticstoolbox,
pinocchio) come with ``pip install -e ".[bench]"``; without them the fastest installed
one is the peer.
"""

from __future__ import annotations

import argparse
import datetime
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent

# script, full-run arguments, --quick arguments
SCRIPTS = {
    "fk": ("fk.py", ["--sizes", "1", "100000", "1000000", "--repeats", "5"], ["--sizes", "1", "1000", "--repeats", "2"]),
    "ik": ("ik.py", ["--sizes", "1", "100000", "--baseline-solves", "200"],
           ["--sizes", "1", "1000", "--baseline-solves", "10", "--repeats", "1"]),
    "keypoints": ("keypoints.py", ["--float32", "--sizes", "1", "10000", "--baseline-frames", "20"],
                  ["--float32", "--sizes", "1", "64", "--baseline-frames", "2"]),
    "reconstruct": ("reconstruct.py", ["--sizes", "100000"], ["--sizes", "1000"]),
    "pipeline": ("pipeline.py", ["--frames", "2000"], ["--frames", "100"]),
    "realtime": ("realtime.py", ["--calls", "3000"], ["--calls", "100"]),
    "fit": ("fit.py", [], []),
    # every public entry point's first call, each in a fresh process (the 2 s target)
    "first_calls": ("first_calls.py", [], ["--cases", "float32:1", "--only", "fingertip_poses", "solve_ik_positions"]),
}

# the issues' targets (#15, #16): key -> (comparison, value, what must also hold)
TARGETS = {
    "fk.float32.1e5": (">=", 50e6),
    # one hand at a time: the one-hand path (RealTimeHand); the public calls' batch-1 rows
    # stay in the table, without a target
    "fk.realtime.1": ("<=", 10.0),
    "analytic_ik.float32.1e5": (">=", 5e6),
    "analytic_ik.realtime.1": ("<=", 30.0),
    "solve_ik.positions.float32.1e5": (">=", 200e3, 0.999),
    "solve_ik.positions.realtime.1": ("<=", 200.0),
    "solve_ik.poses.float32.1e5": (">=", 50e3),
    "reconstruct.float32.1e5": (">=", 12e6),
    "pipeline.glove.1": ("<=", 100.0),
    "keypoints.float32.1e4": (">=", 20e3),
    "keypoints.realtime.1": ("<=", 1000.0),  # us: under 1 ms a frame
    "sample_couplings.20.1e4": ("<=", 5.0, 1.0),
}
FIRST_CALL_TARGET_S = 2.0


def machine() -> dict:
    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    import jax

    import jaxhand

    return {"date": datetime.datetime.now(datetime.timezone.utc).isoformat(timespec="seconds"), "cpu": cpu,
            "cores": os.cpu_count(), "python": platform.python_version(), "jax": jax.__version__,
            "jaxhand": jaxhand.__version__, "backend": jax.default_backend(),
            "native_kernel": jaxhand.native_kernel_status().available}


def header(info: dict) -> str:
    """The table's first line: when and on what it ran (``machine()``)."""
    return (f"{info['date']}: {info['cpu']}, {info['cores']} cores; jaxhand {info['jaxhand']}, jax {info['jax']} "
            f"({info['backend']}; native kernel {'in use' if info['native_kernel'] else 'not in use'})")


def verdict(row: dict) -> str:
    """'met', 'NOT met' or '' (no target) for one figure."""
    target = TARGETS.get(row["key"])
    if target is None or row["value"] is None:
        return ""
    op, bound, *need = target
    ok = row["value"] >= bound if op == ">=" else row["value"] <= bound
    if need and (row["success"] is None or row["success"] < need[0]):
        ok = False
    return "met" if ok else "NOT met"


def target_text(key: str) -> str:
    target = TARGETS.get(key)
    if target is None:
        return ""
    op, bound, *need = target
    text = f"{op} {bound:.3g}"
    if need:
        text += f", {need[0] * 100:g} % ok" if need[0] < 1 else ", converged"
    return text


def fmt(x) -> str:
    if x is None:
        return "-"
    return f"{x:.3g}" if abs(x) >= 10 else f"{x:.2f}"


def table(rows: list[dict]) -> str:
    head = (f"{'figure':64s} {'jaxhand':>9s} {'unit':8s} {'peer':>9s} {'ratio':>7s} {'ok %':>6s} {'compile s':>9s} {'first s':>7s} "
            f"{'target':>18s} {'':7s} peer")
    lines = [head, "-" * len(head)]
    for r in rows:
        where = ", ".join(str(x) for x in (r["dtype"], r["batch"]) if x is not None)
        what = f"{r['what']} [{where}]" if where else r["what"]
        ok = "-" if r["success"] is None else f"{r['success'] * 100:.1f}"
        first = r["first_s"]
        compile_s = "-" if r["compile_s"] is None else f"{r['compile_s']:.2f}"
        first_s = "-" if first is None else f"{first:.2f}" + ("" if first < FIRST_CALL_TARGET_S else "*")
        lines.append(f"{what[:64]:64s} {fmt(r['value']):>9s} {r['unit']:8s} {fmt(r['peer_value']):>9s} "
                     f"{fmt(r['ratio']):>7s} {ok:>6s} {compile_s:>9s} {first_s:>7s} {target_text(r['key']):>18s} {verdict(r):7s} "
                     f"{r['peer'] or ''}")
    lines.append(f"* first call over the {FIRST_CALL_TARGET_S:g} s target (compile included, a fresh process)")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="small sizes: check that every script runs")
    ap.add_argument("--only", nargs="+", choices=sorted(SCRIPTS), help="run these benchmarks only")
    ap.add_argument("--json", default=str(HERE / "results.json"), help="where to write the table and the machine")
    ap.add_argument("--timeout", type=float, default=1800, help="seconds per script")
    args = ap.parse_args(argv)
    rows, failed = [], []
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(filter(None, [str(HERE), os.environ.get("PYTHONPATH")])))
    with tempfile.TemporaryDirectory() as tmp:
        for name in args.only or SCRIPTS:
            script, full, quick = SCRIPTS[name]
            out = Path(tmp) / f"{name}.json"
            cmd = [sys.executable, str(HERE / script), *(quick if args.quick else full), "--json", str(out)]
            print(f"== {name}: {' '.join(cmd[1:-2])}", flush=True)
            t0 = time.perf_counter()
            try:
                proc = subprocess.run(cmd, env=env, timeout=args.timeout)
                code = proc.returncode
            except subprocess.TimeoutExpired:
                code = "timeout"
            print(f"== {name}: {time.perf_counter() - t0:.0f} s", flush=True)
            if code != 0 or not out.exists():
                failed.append(f"{name} (exit {code})")
                continue
            rows += json.loads(out.read_text())
    info = machine()
    print("\n" + header(info) + (" [--quick: sizes too small to quote]" if args.quick else ""))
    print(table(rows))
    if failed:
        print("FAILED: " + ", ".join(failed))
    from _timing import write_json

    write_json(args.json, {"machine": info, "quick": args.quick, "failed": failed,
                           "figures": [dict(r, target=target_text(r["key"]) or None, met=verdict(r) or None)
                                       for r in rows]})
    print(f"written: {args.json}")
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
