#!/usr/bin/env python3
"""The compose stack with the Python plant (deploy/up.sh N --plant python): checks it.

Against the running stack, through the dashboard API and docker only:

- plant: the `plant` container runs the image netmarl-plant-py:local and serves the
  compose file's run spec (deploy/generated/plant-spec.n<N>.json: N, topology);
- alive: every agent alive and learning (its learning steps advance) and the rounds
  advancing, as deploy/up.sh waits for;
- learns: tests/py/python_plant.py's rule: the averaged reward over the last tenth of a
  `--rounds`-round run beats the plant's J(theta = 0) (plant.py --spec ... --j0, run on
  this host: the same spec and seed, so the same gains) by `--margin`. The tail average
  is exact, from the plant's running average (every round's reward summed) at the two
  ends of the tail: (A2 R2 - A1 R1) / (R2 - R1).

Prints the figures (rounds, rounds/s, J(0), averaged rewards) and writes them to --json.
Exits non-zero with the reason when a check fails.

Usage: deploy/chaos/python_plant.py [--n 5] [--port 18000] [--rounds 6000] [--margin 0.1]
       [--json target/ci-chaos/python-plant.json]
(NETMARL_PROJECT and NETMARL_DASHBOARD_PORT as deploy/up.sh reads them.)
"""

import argparse
import json
import os
import subprocess
import sys
import time
import urllib.request

DEPLOY = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
ROOT = os.path.dirname(DEPLOY)
PLANT = os.path.join(ROOT, "examples", "plant-python", "plant.py")


def log(line):
    print(f"python-plant: {line}", flush=True)


def fail(line):
    sys.exit(f"FAIL: python-plant: {line}")


class Dashboard:
    def __init__(self, port):
        self.base = f"http://127.0.0.1:{port}/api/v1"

    def get(self, path):
        return json.load(urllib.request.urlopen(f"{self.base}/{path}", timeout=5))

    def poll(self):
        """(run status, agent rows), or None while the dashboard does not answer."""
        try:
            return self.get("run"), self.get("agents")
        except (OSError, ValueError):
            return None


def plant_image(project):
    out = subprocess.run(["docker", "ps", "--filter", f"label=com.docker.compose.project={project}",
                          "--filter", "label=com.docker.compose.service=plant", "--format", "{{.Image}}"],
                         capture_output=True, text=True, check=True).stdout.split()
    return out[0] if out else None


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=5)
    ap.add_argument("--port", type=int, default=int(os.environ.get("NETMARL_DASHBOARD_PORT", "18000")))
    ap.add_argument("--project", default=os.environ.get("NETMARL_PROJECT", "netmarl"))
    ap.add_argument("--spec", help="the stack's run spec (default deploy/generated/plant-spec.n<N>.json)")
    ap.add_argument("--rounds", type=int, default=6000, help="run length (rounds since round 0)")
    ap.add_argument("--margin", type=float, default=0.1)
    ap.add_argument("--timeout", type=float, default=240.0, help="seconds to reach --rounds")
    ap.add_argument("--json", default=os.path.join(ROOT, "target", "ci-chaos", "python-plant.json"))
    a = ap.parse_args()
    spec_path = a.spec or os.path.join(DEPLOY, "generated", f"plant-spec.n{a.n}.json")
    with open(spec_path) as f:
        spec = json.load(f)
    # J(theta = 0) of this plant, computed while the run goes on (a few seconds of CPU).
    j0_proc = subprocess.Popen([sys.executable, PLANT, "--spec", spec_path, "--j0"],
                               stdout=subprocess.PIPE, text=True)
    dash = Dashboard(a.port)
    report = {"n": a.n, "project": a.project, "rounds_target": a.rounds, "margin": a.margin}

    # plant: the Python plant's image, serving this spec.
    image = plant_image(a.project)
    if image != "netmarl-plant-py:local":
        fail(f"the plant service of project {a.project} runs image {image!r}, not netmarl-plant-py:local")
    deadline = time.time() + 60
    while (p := dash.poll()) is None or not p[0].get("round"):
        if time.time() > deadline:
            fail(f"the dashboard on port {a.port} shows no round within 60 s: {p}")
        time.sleep(0.5)
    served = p[0]["spec"]
    # The agents' part of the spec (docs/PLANT-PROTOCOL.md, section 4).
    def agents(sp):
        return sp.get("agents") or {}
    want = {k: agents(spec).get(k) for k in ("n", "topology", "seed")}
    got = {k: agents(served).get(k) for k in want}
    if got != want or served.get("checkpoint_every") != spec["checkpoint_every"]:
        fail(f"the plant serves {served}, not the compose file's spec {spec}")
    log(f"plant: project {a.project}'s plant runs {image} and serves {spec_path} "
        f"(N = {want['n']}, topology {want['topology']}, seed {want['seed']})")

    # alive: every agent alive and stepping, the rounds advancing.
    run, rows = p
    t_first, r_first = time.time(), run["round"]
    steps_first = {r["id"]: r["steps"] or 0 for r in rows}
    deadline = time.time() + 60
    while True:
        time.sleep(1)
        p = dash.poll()
        if p:
            run, rows = p
            stepping = [r["id"] for r in rows if r["alive"] and (r["steps"] or 0) > steps_first.get(r["id"], 0)]
            if run["agents_alive"] == a.n and len(rows) == a.n and len(stepping) == a.n and run["round"] > r_first:
                break
        if time.time() > deadline:
            fail(f"not every agent alive and learning within 60 s: run {run}, agents {rows}")
    report["alive"] = {"agents_alive": run["agents_alive"], "steps": [r["steps"] for r in rows]}
    log(f"alive: {run['agents_alive']}/{a.n} agents alive and learning, steps {[r['steps'] for r in rows]}, "
        f"round {run['round']}")

    # learns: the tail of an `--rounds`-round run against J(0).
    tail_from = a.rounds - a.rounds // 10
    if run["round"] >= tail_from:
        fail(f"the run is at round {run['round']} already, past the tail's start {tail_from}: "
             "run this right after deploy/up.sh, or give a larger --rounds")
    deadline = time.time() + a.timeout
    start = end = None
    last_log = 0.0
    while end is None:
        try:
            run = dash.get("run")
        except (OSError, ValueError):
            run = None
        if run and run.get("round"):
            k, running = run["round"], run["reward"]["running"]
            if start is None and k >= tail_from:
                start = (k, running)
            if start is not None and k >= a.rounds:
                end = (k, running, run["reward"]["window"], time.time())
                break
            if time.time() - last_log >= 15:
                last_log = time.time()
                log(f"round {k}, {run['rounds_per_second']:.0f} rounds/s, reward (100-round window) "
                    f"{run['reward']['window']:.4f}, whole run {running:.4f}")
        if time.time() > deadline:
            fail(f"the run did not reach round {a.rounds} within {a.timeout:.0f} s: {run}")
        time.sleep(0.1)
    # The tail is exact from wherever its first reading came; it must cover most of it.
    if start[0] > tail_from + a.rounds // 40:
        fail(f"the tail's first reading came at round {start[0]}, not near {tail_from}")
    k1, a1 = start
    k2, a2, window, t_end = end
    tail = (a2 * k2 - a1 * k1) / (k2 - k1)
    j0 = json.loads(j0_proc.communicate(timeout=120)[0])["j_zero"]
    rps = (k2 - r_first) / (t_end - t_first)
    gain = tail - j0
    rows = dash.get("agents")
    report.update({
        "rounds": k2, "rounds_per_second": round(rps, 1), "seconds": round(t_end - t_first, 1),
        "j_zero": j0, "reward_tail": tail, "tail_rounds": [k1, k2], "reward_running": a2,
        "reward_window": window, "gain": gain, "steps": [r["steps"] for r in rows],
        "agents_alive": sum(r["alive"] for r in rows),
    })
    line = (f"N = {a.n}, {k2} rounds ({rps:.0f} rounds/s over the last {t_end - t_first:.0f} s): averaged "
            f"reward over rounds {k1}-{k2} {tail:.4f}, J(theta = 0) {j0:.4f} (+{gain:.3f}, margin {a.margin}); "
            f"whole run {a2:.4f}, last 100 rounds {window:.4f}")
    ok = gain >= a.margin and report["agents_alive"] == a.n
    report["pass"] = ok
    os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
    with open(a.json, "w") as f:
        json.dump(report, f, indent=2)
    if not ok:
        fail(f"the agents did not learn against the Python plant: {line}; agents alive "
             f"{report['agents_alive']}/{a.n} (report {a.json})")
    log(f"ok: learns: {line}")
    log(f"report: {a.json}")


if __name__ == "__main__":
    main()
