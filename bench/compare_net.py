#!/usr/bin/env python3
"""Fault-free rounds/s of two netmarl binaries, side by side in one run.

Runs `BIN bench-net` of a baseline binary and of a candidate alternately (A B B A ...,
so a drift of the machine's load over the run falls on both), on the same sizes, and
prints the median rounds/s per mode and N of each, their ratio, and the range of the
per-pair ratios. The baseline is typically the release binary of an earlier commit:

    git worktree add /tmp/base <commit>
    (cd /tmp/base && cargo build --release --locked)
    python3 bench/compare_net.py --base /tmp/base/target/release/netmarl \
        --new target/release/netmarl

Only the columns both binaries print are read (`mode`, `N`, `rounds/s`), so binaries
from before a column was added compare too.
"""
import argparse
import json
import os
import statistics
import subprocess
import sys


def run(binary, args):
    cmd = [binary, "bench-net", *args]
    p = subprocess.run(cmd, capture_output=True, text=True)
    if p.returncode != 0:
        sys.exit(f"error: {' '.join(cmd)} exited {p.returncode}:\n{p.stderr[-2000:]}")
    return parse(p.stdout)


def parse(text):
    """The rows of the first table that has `mode`, `N` and `rounds/s` columns."""
    rows, header = {}, None
    for line in text.splitlines():
        if not line.startswith("|"):
            if header and rows:
                break
            continue
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if header is None:
            if {"mode", "N", "rounds/s"} <= set(cells):
                header = cells
            continue
        if set(cells[0]) <= set("-"):
            continue
        r = dict(zip(header, cells))
        rows[(r["mode"], int(r["N"]))] = float(r["rounds/s"])
    if not rows:
        sys.exit(f"error: no rounds/s table in the output:\n{text[-2000:]}")
    return rows


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--base", required=True, help="the baseline binary")
    ap.add_argument("--new", required=True, help="the candidate binary")
    ap.add_argument("--pairs", type=int, default=3, help="base/new pairs of runs")
    ap.add_argument("--n", default="8,20", help="agent counts (embedded and multi-process)")
    ap.add_argument("--rounds", type=int, default=1000)
    ap.add_argument("--json", default="", help="also write the figures here")
    a = ap.parse_args()
    for b in (a.base, a.new):
        if not os.access(b, os.X_OK):
            sys.exit(f"error: {b}: not an executable")
    args = ["--n", a.n, "--sessions", "per-role", "--secure-n", "0", "--processes-n", a.n,
            "--rounds", str(a.rounds), "--pings", "200"]
    runs = {"base": [], "new": []}
    for k in range(a.pairs):
        order = ("base", "new") if k % 2 == 0 else ("new", "base")
        for who in order:
            print(f"compare: pair {k + 1}/{a.pairs}: {who}", file=sys.stderr, flush=True)
            runs[who].append(run(getattr(a, who), args))
    keys = sorted(set(runs["base"][0]) & set(runs["new"][0]))
    print("| mode | N | base rounds/s (median) | new rounds/s (median) | new / base | per-pair range |")
    print("|---|---|---|---|---|---|")
    out = []
    for key in keys:
        base = [r[key] for r in runs["base"]]
        new = [r[key] for r in runs["new"]]
        ratios = [n / b for b, n in zip(base, new)]
        mb, mn = statistics.median(base), statistics.median(new)
        print(f"| {key[0]} | {key[1]} | {mb:.0f} | {mn:.0f} | {mn / mb:.2f} | "
              f"{min(ratios):.2f}–{max(ratios):.2f} |")
        out.append({"mode": key[0], "n": key[1], "base": base, "new": new})
    if a.json:
        with open(a.json, "w") as f:
            json.dump({"args": args, "pairs": a.pairs, "rows": out}, f, indent=1)


if __name__ == "__main__":
    main()
