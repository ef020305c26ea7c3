#!/usr/bin/env python3
"""Checks a `netmarl replicate --n-sweep` result: at every N, every algorithm of the
compat critic improved over J(theta = 0) on enough seeds, closed enough of the
J(0) -> J* gap, and no seed diverged. Prints one line per N and algorithm; exits 1
on a failure.

    scripts/check-sweep.py target/ci-replicate/scaling.json --improved 0.75 --gap 0.4
"""
import argparse
import json
import sys


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("scaling", help="scaling.json written by replicate --n-sweep")
    p.add_argument("--critic", default="compat")
    p.add_argument("--improved", type=float, default=0.75,
                   help="least fraction of seeds that must beat J(0) (default 0.75)")
    p.add_argument("--gap", type=float, default=0.4,
                   help="least fraction of the J(0) -> J* gap closed (default 0.4)")
    args = p.parse_args()
    with open(args.scaling) as f:
        scaling = json.load(f)
    failures = []
    rows = scaling["rows"]
    if not rows:
        failures.append("no sizes in the sweep")
    for row in rows:
        n = row["n"]
        cells = row["cells"].get(args.critic)
        if not cells:
            failures.append(f"N = {n}: no {args.critic} results")
            continue
        for name, c in sorted(cells.items()):
            print(f"N = {n:4}  {name:20} J {c['j_final_mean']:8.4f}  J(0) {row['j_zero_mean']:8.4f}"
                  f"  J* {row['j_star_mean']:8.4f}  improved {100 * c['improved_fraction']:3.0f} %"
                  f"  gap closed {100 * c['gap_closed']:4.0f} %  diverged {c['diverged']}/{c['seeds']}")
            if c["diverged"]:
                failures.append(f"N = {n} {name}: {c['diverged']} of {c['seeds']} seeds diverged")
            if not c["improved_fraction"] >= args.improved:
                failures.append(f"N = {n} {name}: improved on {100 * c['improved_fraction']:.0f} % "
                                f"of seeds (need {100 * args.improved:.0f} %)")
            if not c["gap_closed"] >= args.gap:
                failures.append(f"N = {n} {name}: closed {100 * c['gap_closed']:.0f} % of the gap "
                                f"(need {100 * args.gap:.0f} %)")
    if failures:
        print("FAILED:\n  " + "\n  ".join(failures))
        return 1
    print(f"ok: learning improves at every N ({len(rows)} sizes)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
