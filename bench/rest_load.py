#!/usr/bin/env python3
"""REST load against a live run: does dashboard traffic slow the run down?

Starts `netmarl up --n N --fresh` (plant, N agents and the dashboard, embedded, per-role
zenoh sessions) on free loopback ports in a temporary data directory, waits for the run
to advance, then measures the plant's rounds/s (rounds advanced over a fixed window, read
from the plant's /state) in three kinds of phase, each the same length:

  none      no REST load
  agents    C clients on GET /api/v1/agents          (served from the dashboard's picture)
  agent_id  C clients on GET /api/v1/agents/{id}     (ids spread over the agents)

The phases are interleaved and repeated (the order rotates every repeat), so the kinds
are compared side by side on the same run. Prints a table (req/s achieved, rounds/s,
ratio to no load) and can write JSON. Standard library only; every wait is bounded and
the run is stopped (SIGTERM) at the end, whatever happened.

    cargo build --release -p netmarl
    python3 bench/rest_load.py --bin target/release/netmarl --json /tmp/rest_load.json
"""

import argparse
import http.client
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

KINDS = ("none", "agents", "agent_id")


def free_block(count, start=21000, stop=60000, step=37):
    """The first port p such that p .. p+count-1 are all free on 127.0.0.1 (TCP and UDP)."""
    for base in range(start, stop - count, step):
        ok = True
        for p in range(base, base + count):
            for kind in (socket.SOCK_STREAM, socket.SOCK_DGRAM):
                s = socket.socket(socket.AF_INET, kind)
                try:
                    s.bind(("127.0.0.1", p))
                except OSError:
                    ok = False
                finally:
                    s.close()
            if not ok:
                break
        if ok:
            return base
    raise SystemExit("no free port block")


def get_json(port, path, timeout=2.0):
    """GET path on 127.0.0.1:port: the JSON body, or None."""
    try:
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=timeout)
        c.request("GET", path)
        r = c.getresponse()
        body = r.read()
        c.close()
        return json.loads(body) if r.status == 200 else None
    except (OSError, ValueError, http.client.HTTPException):
        return None


def wait_for(what, timeout, check, proc):
    started = time.monotonic()
    while time.monotonic() - started < timeout:
        if proc.poll() is not None:
            raise SystemExit(f"netmarl up exited ({proc.returncode}) while waiting for {what}")
        v = check()
        if v:
            return v
        time.sleep(0.2)
    raise SystemExit(f"timed out after {timeout} s waiting for {what}")


class Client(threading.Thread):
    """One keep-alive HTTP client: requests `paths` in turn until stopped, paced to
    `interval` seconds per request (0: as fast as answers come)."""

    def __init__(self, port, paths, interval, stop):
        super().__init__(daemon=True)
        self.port, self.paths, self.interval, self.stop = port, paths, interval, stop
        self.ok = 0
        self.errors = 0
        self.counting = False

    def connect(self):
        return http.client.HTTPConnection("127.0.0.1", self.port, timeout=5)

    def run(self):
        conn = self.connect()
        k = 0
        next_at = time.monotonic()
        while not self.stop.is_set():
            if self.interval > 0:
                now = time.monotonic()
                if next_at > now:
                    time.sleep(next_at - now)
                # Behind schedule: do not burst to catch up.
                next_at = max(next_at, time.monotonic() - self.interval) + self.interval
            path = self.paths[k % len(self.paths)]
            k += 1
            try:
                conn.request("GET", path)
                r = conn.getresponse()
                r.read()
                good = r.status == 200
            except (OSError, http.client.HTTPException):
                good = False
                conn.close()
                conn = self.connect()
            if self.counting:
                if good:
                    self.ok += 1
                else:
                    self.errors += 1
        conn.close()


def cpu_seconds(pid):
    """User + system CPU time of process `pid` so far, seconds (Linux /proc)."""
    try:
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def measure(kind, args, ports, pid):
    """One phase: load of `kind` for a settle time plus `args.phase_s`; the rounds/s of the
    plant, the requests/s answered and the CPU the run's process used (in cores) over the
    measured window."""
    stop = threading.Event()
    clients = []
    if kind != "none":
        interval = args.clients / args.rate if args.rate > 0 else 0.0
        for c in range(args.clients):
            if kind == "agents":
                paths = ["/api/v1/agents"]
            else:
                # Ids spread: client c starts at agent c mod N and walks every agent.
                paths = [f"/api/v1/agents/{(c + j) % args.n}" for j in range(args.n)]
            clients.append(Client(ports["dashboard"], paths, interval, stop))
        for cl in clients:
            cl.start()
    try:
        time.sleep(args.settle_s)
        before = get_json(ports["plant_http"], "/state")
        cpu0 = cpu_seconds(pid)
        t0 = time.monotonic()
        for cl in clients:
            cl.counting = True
        time.sleep(args.phase_s)
        for cl in clients:
            cl.counting = False
        t1 = time.monotonic()
        cpu1 = cpu_seconds(pid)
        after = get_json(ports["plant_http"], "/state")
    finally:
        stop.set()
        for cl in clients:
            cl.join(timeout=10)
    if before is None or after is None:
        raise SystemExit("the plant's /state did not answer")
    window = t1 - t0
    return {
        "kind": kind,
        "window_s": window,
        "rounds": after["round"] - before["round"],
        "rounds_per_second": (after["round"] - before["round"]) / window,
        "requests_per_second": sum(c.ok for c in clients) / window,
        "run_cpu_cores": (cpu1 - cpu0) / window,
        "errors": sum(c.errors for c in clients),
    }


def dashboard_counters(port):
    """The dashboard's state-request counters from its /metrics (name -> value)."""
    try:
        c = http.client.HTTPConnection("127.0.0.1", port, timeout=5)
        c.request("GET", "/metrics")
        text = c.getresponse().read().decode()
        c.close()
    except (OSError, http.client.HTTPException):
        return {}
    out = {}
    for line in text.splitlines():
        if line.startswith("netmarl_dashboard_state_"):
            name, _, value = line.rpartition(" ")
            out[name] = float(value)
    return out


def start_run(args, tmp):
    base = free_block(args.n + 1) if args.base_port is None else args.base_port
    http_base = (
        free_block(args.n + 2, start=base + args.n + 50) if args.http_port is None else args.http_port
    )
    dash = http_base + args.n + 1 if args.dashboard_port is None else args.dashboard_port
    ports = {"base": base, "plant_http": http_base, "dashboard": dash}
    cmd = [
        args.bin, "up", "--n", str(args.n), "--fresh",
        "--data-dir", os.path.join(tmp, "data"),
        "--base-port", str(base), "--http-port", str(http_base),
        "--dashboard", f"127.0.0.1:{dash}",
    ] + args.up_arg
    log = open(os.path.join(tmp, "up.log"), "wb")
    proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT)
    return proc, ports, cmd


def stop_run(proc, timeout=30):
    if proc.poll() is not None:
        return proc.returncode
    proc.send_signal(signal.SIGTERM)
    try:
        return proc.wait(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        return proc.wait()


def summarise(rows):
    by = {k: [r for r in rows if r["kind"] == k] for k in KINDS}
    mean = lambda xs: sum(xs) / len(xs) if xs else float("nan")
    base = mean([r["rounds_per_second"] for r in by["none"]])
    out = {}
    for k in KINDS:
        rps = mean([r["rounds_per_second"] for r in by[k]])
        out[k] = {
            "phases": len(by[k]),
            "requests_per_second": mean([r["requests_per_second"] for r in by[k]]),
            "run_cpu_cores": mean([r["run_cpu_cores"] for r in by[k]]),
            "rounds_per_second_each": [round(r["rounds_per_second"], 1) for r in by[k]],
            "errors": sum(r["errors"] for r in by[k]),
            "rounds_per_second": rps,
            "ratio_to_no_load": rps / base if base > 0 else float("nan"),
        }
    return out


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--bin", default="target/release/netmarl", help="the netmarl binary")
    ap.add_argument("--n", type=int, default=8, help="agents")
    ap.add_argument("--clients", type=int, default=16, help="concurrent HTTP clients per load phase")
    ap.add_argument("--rate", type=float, default=2250.0,
                    help="total requests/s the clients aim at (0: as fast as answered)")
    ap.add_argument("--phase-s", type=float, default=10.0, help="measured window of each phase, s")
    ap.add_argument("--settle-s", type=float, default=1.0, help="load before each window, s")
    ap.add_argument("--repeats", type=int, default=3, help="rounds of the three phases")
    ap.add_argument("--warmup-rounds", type=int, default=300, help="rounds before the first phase")
    ap.add_argument("--base-port", type=int, help="zenoh base port (default: a free block)")
    ap.add_argument("--http-port", type=int, help="status HTTP base port (default: a free block)")
    ap.add_argument("--dashboard-port", type=int, help="dashboard port (default: after the status ports)")
    ap.add_argument("--up-arg", action="append", default=[], help="one more argument for `up` (repeatable)")
    ap.add_argument("--json", help="write the phases and the summary here")
    args = ap.parse_args()

    tmp = tempfile.mkdtemp(prefix="netmarl-rest-load-")
    proc, ports, cmd = start_run(args, tmp)
    rows = []
    try:
        wait_for("the run to advance", 120,
                 lambda: (get_json(ports["plant_http"], "/state") or {}).get("round", 0) >= args.warmup_rounds,
                 proc)
        wait_for("the dashboard to see every agent", 60,
                 lambda: (get_json(ports["dashboard"], "/api/v1/run") or {}).get("agents_alive") == args.n,
                 proc)
        for r in range(args.repeats):
            order = KINDS[r % 3:] + KINDS[:r % 3]
            for kind in order:
                row = measure(kind, args, ports, proc.pid)
                row["repeat"] = r
                rows.append(row)
                print(f"  repeat {r} {kind:9} {row['rounds_per_second']:8.1f} rounds/s "
                      f"{row['requests_per_second']:8.1f} req/s  {row['run_cpu_cores']:5.2f} cores  "
                      f"{row['errors']} errors", flush=True)
        counters = dashboard_counters(ports["dashboard"])
    finally:
        code = stop_run(proc)
    with open(os.path.join(tmp, "up.log"), "rb") as f:
        log = f.read().decode("utf-8", "replace")
    noisy = [l for l in log.splitlines() if " ERROR " in l or " WARN " in l]
    summary = summarise(rows)
    print(f"\nnetmarl up --n {args.n}, {args.clients} clients at {args.rate:g} req/s target, "
          f"{args.repeats} x {args.phase_s:g} s per kind")
    print(f"{'load':10} {'req/s':>9} {'rounds/s':>10} {'ratio':>7} {'run cpu':>8}  rounds/s of each phase")
    for k in KINDS:
        s = summary[k]
        print(f"{k:10} {s['requests_per_second']:9.1f} {s['rounds_per_second']:10.1f} "
              f"{s['ratio_to_no_load']:7.2f} {s['run_cpu_cores']:8.2f}  {s['rounds_per_second_each']}")
    if counters:
        print("\ndashboard: " + ", ".join(f"{k} {v:g}" for k, v in counters.items()))
    print(f"\nup exited {code}; {len(noisy)} ERROR/WARN lines in its log ({tmp}/up.log)")
    if args.json:
        with open(args.json, "w") as f:
            json.dump({"command": cmd, "args": vars(args), "phases": rows, "summary": summary,
                       "dashboard_counters": counters,
                       "exit_code": code, "error_or_warn_lines": noisy[:20]}, f, indent=2)
        print(f"wrote {args.json}")


if __name__ == "__main__":
    sys.exit(main())
