#!/usr/bin/env python3
"""marl-core against a vectorized numpy implementation of the same per-round math, side by side.

1. Verify: `netmarl bench-core --export-trace` writes small runs (every random draw and
   every round's results); `numpy_sim.verify` replays them and must match marl-core to
   the tolerance, for every critic x actor x weights combination the timings use. A
   tampered trace must then fail (a verifier that cannot fail proves nothing).
2. Time: each workload alternates Rust and numpy processes, repetition after repetition
   (the order flips every repetition), so that machine noise hits both; medians.

Exit status non-zero on any error or mismatch.

  python3 -m pip install -r bench/requirements.txt
  cargo build --release --locked
  python3 bench/core.py --bin target/release/netmarl [--quick]
"""

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, HERE)
import numpy_sim  # noqa: E402  (sets the BLAS thread count before numpy loads)
import numpy as np  # noqa: E402

NUMPY_SIM = os.path.join(HERE, "numpy_sim.py")

# (critic, actor, weights) of every job the timings run: the default RunConfig (compat,
# epg, uniform), the paper critic's step timing (paper, epg, uniform), and the replicate
# workload's five jobs (metropolis).
VERIFY_COMBOS = [
    ("compat", "epg", "uniform"),
    ("paper", "epg", "uniform"),
] + [(c, a, "metropolis") for c, a in numpy_sim.REPLICATE_JOBS]

FULL = {
    "n": [5, 20, 100],
    "critics": ["compat", "paper"],
    "steps": 2000,
    "warmup": 100,
    "replicate_steps": 2000,
    "reps": 5,
    # (N, rounds) of the traces; larger N only for the two step-timing combos.
    "verify": [(5, 300), (20, 200)],
    "verify_large": [(100, 20)],
}
QUICK = {
    "n": [5, 20],
    "critics": ["compat", "paper"],
    "steps": 300,
    "warmup": 30,
    "replicate_steps": 200,
    "reps": 3,
    "verify": [(5, 60)],
    "verify_large": [(20, 30), (40, 30)],
}


class Failure(Exception):
    """Anything that must make the run exit non-zero."""


def run_json(cmd):
    """Runs cmd; returns its stdout's JSON lines."""
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise Failure(f"`{' '.join(cmd)}` exited {proc.returncode}:\n{proc.stderr.strip()}")
    try:
        return [json.loads(line) for line in proc.stdout.splitlines() if line.strip()]
    except json.JSONDecodeError as e:
        raise Failure(f"`{' '.join(cmd)}` printed something other than JSON lines: {e}")


def verify_all(binary, sizes, tol, workdir):
    reports = []
    plan = [(n, rounds, combo) for n, rounds in sizes["verify"] for combo in VERIFY_COMBOS]
    plan += [(n, rounds, combo) for n, rounds in sizes["verify_large"]
             for combo in VERIFY_COMBOS[:2]]
    for n, rounds, (critic, actor, weights) in plan:
        path = os.path.join(workdir, f"trace-{critic}-{actor}-{weights}-n{n}.json")
        proc = subprocess.run(
            [binary, "bench-core", "--export-trace", path, "--n", str(n), "--steps",
             str(rounds), "--critic", critic, "--actor", actor, "--weights", weights],
            capture_output=True, text=True)
        if proc.returncode != 0:
            raise Failure(f"trace export failed ({critic}/{actor}/{weights}, N = {n}):\n"
                          f"{proc.stderr.strip()}")
        ok, rep = numpy_sim.verify(path, tol)
        reports.append(rep)
        print(f"  {'ok  ' if ok else 'FAIL'} critic {critic:6} actor {actor:7} weights "
              f"{weights:10} N = {n:3}, {rounds:3} rounds: max abs diff "
              f"{rep['max_abs_diff']:.2e}, max scaled diff {rep['max_scaled_diff']:.2e}")
        if not ok:
            worst = max(rep["per_quantity"].items(), key=lambda kv: kv[1]["max_scaled_diff"])
            raise Failure(f"numpy disagrees with marl-core on {path}: {worst[0]} off by "
                          f"{worst[1]['max_scaled_diff']:.3e} (scaled) in round {worst[1]['round']}, "
                          f"first failing round {rep['first_failing_round']}")
    # Negative controls (a verifier that cannot fail proves nothing): one reward draw moved
    # by 1e-7 in the middle of a trace, and a metropolis run replayed with uniform weights.
    # The tolerance leaves room for rounding amplified over hundreds of rounds (SPG's
    # 1/sigma^2 = 100 gain took the paper critic at N = 20 from 1e-16 to 2e-11 in 150 rounds).
    def moved_draw(t):
        t["rounds"][len(t["rounds"]) // 2]["u"][0] += 1e-7

    def wrong_weights(t):
        t["config"]["weights"] = "uniform"

    metropolis = next(r["trace"] for r in reports if r["weights"] == "metropolis")
    for what, path, tamper in [("a reward draw moved by 1e-7", reports[0]["trace"], moved_draw),
                               ("uniform weights on a metropolis run", metropolis,
                                wrong_weights)]:
        with open(path) as f:
            trace = json.load(f)
        tamper(trace)
        bad_path = os.path.join(workdir, "tampered.json")
        with open(bad_path, "w") as f:
            json.dump(trace, f)
        ok, rep = numpy_sim.verify(bad_path, tol)
        if ok:
            raise Failure(f"the verifier accepted a tampered trace ({what}): it cannot "
                          "detect a mismatch")
        print(f"  negative control, {what}: FAIL as it must (max scaled diff "
              f"{rep['max_scaled_diff']:.2e} > tol {tol:g})")
    return reports


def workloads(sizes):
    out = []
    for critic in sizes["critics"]:
        for n in sizes["n"]:
            common = ["--n", str(n), "--critic", critic, "--steps", str(sizes["steps"]),
                      "--warmup", str(sizes["warmup"]), "--replicate-steps", "0", "--json"]
            out.append({"name": f"sim step, critic {critic}", "n": n, "args": common})
    if sizes["replicate_steps"] > 0:
        common = ["--steps", "0", "--replicate-steps", str(sizes["replicate_steps"]), "--json"]
        out.append({"name": f"replicate (5 jobs x {sizes['replicate_steps']} steps)", "n": 20,
                    "args": common})
    return out


def one(binary, impl, w, baseline=None):
    if impl == "rust":
        cmd = [binary, "bench-core"] + w["args"]
    elif impl == "baseline":
        cmd = [baseline, "bench-core"] + w["args"]
    else:
        cmd = [sys.executable, NUMPY_SIM, "time"] + w["args"]
    rows = run_json(cmd)
    if len(rows) != 1 or rows[0].get("impl") != ("rust" if impl == "baseline" else impl):
        raise Failure(f"expected one {impl} timing from `{' '.join(cmd)}`, got {rows}")
    row = rows[0]
    if row["workload"] == "replicate":
        mine = {"definition": numpy_sim.REPLICATE_DEFINITION,
                "jobs": [f"{c}/{a}/metropolis/20" for c, a in numpy_sim.REPLICATE_JOBS]}
        for key, want in mine.items():
            if row.get(key) != want:
                raise Failure(f"the {impl} replicate workload is not numpy_sim's: {key} "
                              f"{row.get(key)!r} != {want!r}")
    return row


def replicate_walls(binary, baseline):
    """`netmarl replicate` with its defaults, the baseline first, then --bin; prints and
    returns the wall times (each process's own, on every core)."""
    print()
    print("## netmarl replicate with its defaults (20 seeds x 50,000 steps, both critics), "
          "each binary once, every core")
    print()
    print("| binary | wall (s) | CPU (s) | CPU / wall |")
    print("|---|---:|---:|---:|")
    walls = {}
    for name, b in (("baseline", baseline), ("this build", binary)):
        with tempfile.TemporaryDirectory(prefix="netmarl-replicate-") as out:
            t0 = time.perf_counter()
            c0 = os.times()
            proc = subprocess.run([b, "replicate", "--out", out], capture_output=True, text=True)
            c1 = os.times()
            wall = time.perf_counter() - t0
            if proc.returncode != 0:
                raise Failure(f"`{b} replicate` exited {proc.returncode}:\n{proc.stderr[-2000:]}")
        cpu = (c1.children_user - c0.children_user) + (c1.children_system - c0.children_system)
        walls[name] = wall
        print(f"| {name} | {wall:.1f} | {cpu:.1f} | {cpu / wall:.2f} |")
    print()
    print(f"this build's wall / the baseline's: {walls['this build'] / walls['baseline']:.2f} "
          f"({walls['baseline'] / walls['this build']:.1f}x faster)")
    return walls


def fmt_rate(x):
    return f"{x:,.0f}"


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--bin", required=True, help="the netmarl release binary")
    p.add_argument("--quick", action="store_true", help="tiny sizes for a CI smoke run")
    p.add_argument("--reps", type=int, help="repetitions per workload (default 5, quick 3)")
    p.add_argument("--tol", type=float, default=1e-9,
                   help="verify tolerance on |numpy - rust| / max(1, |rust|)")
    p.add_argument("--json", metavar="FILE", help="also write every timing and report here")
    p.add_argument("--baseline", metavar="BIN",
                   help="an earlier netmarl release binary, timed beside --bin in the same "
                        "interleaved repetitions (the before/after comparison)")
    p.add_argument("--replicate-wall", action="store_true",
                   help="also time `netmarl replicate` with its defaults, --bin and --baseline "
                        "one after the other (several minutes)")
    args = p.parse_args()
    if args.replicate_wall and not args.baseline:
        p.error("--replicate-wall needs --baseline")
    sizes = dict(QUICK if args.quick else FULL)
    if args.reps is not None:
        if args.reps < 1:
            p.error("--reps must be >= 1")
        sizes["reps"] = args.reps
    binary = os.path.abspath(args.bin)
    if not os.access(binary, os.X_OK):
        raise Failure(f"{args.bin} is not an executable (build with cargo build --release --locked)")
    baseline = None
    if args.baseline:
        baseline = os.path.abspath(args.baseline)
        if not os.access(baseline, os.X_OK):
            raise Failure(f"--baseline {args.baseline} is not an executable")
    started = time.perf_counter()
    version = subprocess.run([binary, "--version"], capture_output=True, text=True).stdout.strip()
    blas = ", ".join(f"{v}={os.environ.get(v)}" for v in
                     ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS"))
    print(f"# marl-core vs numpy ({'quick' if args.quick else 'full'} sizes)")
    print()
    print(f"- Rust: {version} ({binary}), single-threaded (NetworkedSim::step)")
    if baseline:
        print(f"- baseline: {baseline} (an earlier build, same workloads, same repetitions)")
    print(f"- numpy {np.__version__} on Python {platform.python_version()} "
          f"({platform.python_implementation()}), {blas}")
    print(f"- machine: {platform.machine()}, {os.cpu_count()} CPUs, {platform.platform()}, "
          f"load average at start {os.getloadavg()[0]:.2f}")
    print()
    print(f"## verify (tolerance {args.tol:g} on |numpy - rust| / max(1, |rust|), every "
          f"quantity of every round)")
    with tempfile.TemporaryDirectory(prefix="netmarl-core-") as workdir:
        reports = verify_all(binary, sizes, args.tol, workdir)
    max_abs = max(r["max_abs_diff"] for r in reports)
    max_scaled = max(r["max_scaled_diff"] for r in reports)
    print(f"  all {len(reports)} traces match: max abs diff {max_abs:.2e}, max scaled diff "
          f"{max_scaled:.2e}")
    print()

    ws = workloads(sizes)
    impls = ["rust", "numpy"] + (["baseline"] if baseline else [])
    results = {id(w): {impl: [] for impl in impls} for w in ws}
    for rep in range(sizes["reps"]):
        # Rotate the order every repetition so that machine noise hits every binary.
        order = impls[rep % len(impls):] + impls[:rep % len(impls)]
        for w in ws:
            for impl in order:
                results[id(w)][impl].append(one(binary, impl, w, baseline))
    print(f"## timings: medians of {sizes['reps']} interleaved repetitions "
          f"(sim step: {sizes['steps']} timed rounds after {sizes['warmup']} warm-up rounds)")
    print()
    if baseline:
        print("| workload | N | Rust steps/s | numpy steps/s | ratio Rust/numpy (range) | "
              "baseline steps/s | baseline/numpy | Rust/baseline (range) |")
        print("|---|---:|---:|---:|---:|---:|---:|---:|")
    else:
        print("| workload | N | Rust steps/s | numpy steps/s | ratio Rust/numpy (range) |")
        print("|---|---:|---:|---:|---:|")
    summary = []
    for w in ws:
        r = results[id(w)]
        rust = statistics.median(x["steps_per_s"] for x in r["rust"])
        nump = statistics.median(x["steps_per_s"] for x in r["numpy"])
        paired = [a["steps_per_s"] / b["steps_per_s"] for a, b in zip(r["rust"], r["numpy"])]
        restarts = (sum(x["restarts"] for x in r["rust"]), sum(x["restarts"] for x in r["numpy"]))
        summary.append({"workload": w["name"], "n": w["n"], "rust_steps_per_s": rust,
                        "numpy_steps_per_s": nump, "ratio": rust / nump,
                        "paired_ratios": paired, "restarts_rust_numpy": restarts,
                        "rust": r["rust"], "numpy": r["numpy"]})
        note = f" [diverged and restarted: rust {restarts[0]}, numpy {restarts[1]}]" \
            if any(restarts) else ""
        line = (f"| {w['name']}{note} | {w['n']} | {fmt_rate(rust)} | {fmt_rate(nump)} | "
                f"{rust / nump:.1f}x ({min(paired):.1f}-{max(paired):.1f}) |")
        if baseline:
            base = statistics.median(x["steps_per_s"] for x in r["baseline"])
            speed = [a["steps_per_s"] / b["steps_per_s"] for a, b in zip(r["rust"], r["baseline"])]
            summary[-1].update({"baseline_steps_per_s": base, "baseline": r["baseline"],
                                "speedup_over_baseline": rust / base, "paired_speedups": speed})
            line += (f" {fmt_rate(base)} | {base / nump:.1f}x | {rust / base:.1f}x "
                     f"({min(speed):.1f}-{max(speed):.1f}) |")
        print(line)
    print()
    print("steps/s = rounds of NetworkedSim::step per second (a round: plant step, TD and "
          "actor step of every agent, consensus over the round's random graph, next actions, "
          "round statistics). Range = min-max of the per-repetition ratios.")
    if sizes["replicate_steps"] > 0:
        print()
        print(f"replicate workload: {numpy_sim.REPLICATE_DEFINITION}. Here S = "
              f"{sizes['replicate_steps']}; steps/s counts all 5 x (S + 1) rounds.")
    walls = None
    if args.replicate_wall:
        walls = replicate_walls(binary, baseline)
    print()
    print(f"load average at end {os.getloadavg()[0]:.2f}; wall time "
          f"{time.perf_counter() - started:.1f} s")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"numpy": np.__version__, "python": platform.python_version(),
                       "rust": version, "verify": reports, "timings": summary,
                       "replicate_wall_s": walls}, f, indent=1)
    return 0


if __name__ == "__main__":
    try:
        sys.exit(main())
    except Failure as e:
        print(f"\nerror: {e}", file=sys.stderr)
        sys.exit(1)
    except (OSError, ValueError, KeyError) as e:
        print(f"\nerror: {e}", file=sys.stderr)
        sys.exit(1)
