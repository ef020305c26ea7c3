#!/usr/bin/env python3
"""A standard zenoh client (eclipse-zenoh from PyPI) given only the rendezvous locator
sees a run's telemetry.

Starts a plant and N agents on loopback with `--discovery gossip` (each agent dials the
plant only), then opens a zenoh session from Python with nothing but the plant's
locator (`--mode client` or `peer`, multicast off) and checks that it receives, within a
bounded time, every agent's per-round telemetry (JSON on `netmarl/<run>/telemetry/<i>`,
the key's id matching the message's) and the plant's status (`netmarl/<run>/status/plant`)
with rounds advancing, and sees every agent's liveliness token. With `--router`, the
plant and the agents dial a `netmarl router` instead, and the client is given the
router's locator. Exits non-zero with the reason on a failure.

Usage: tests/py/zenoh_client.py --bin target/debug/netmarl [--n 3] [--mode client|peer] [--router]
"""

import argparse
import json
import os
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time

import zenoh


def free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_listening(endpoint, timeout):
    """Waits until the TCP port of `endpoint` (tcp/H:P) accepts: a zenoh client's open
    fails at once when its locator does not answer yet."""
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            socket.create_connection((host, int(port)), timeout=1).close()
            return
        except OSError:
            time.sleep(0.1)
    sys.exit(f"FAIL: nothing listens on {endpoint} after {timeout} s")


def start(bin_, args, log):
    return subprocess.Popen([bin_, *args], stdout=open(log + ".out", "w"), stderr=open(log, "w"),
                            start_new_session=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", default="target/debug/netmarl")
    ap.add_argument("--n", type=int, default=3)
    ap.add_argument("--mode", choices=["client", "peer"], default="client")
    ap.add_argument("--router", action="store_true", help="rendezvous: a netmarl router")
    ap.add_argument("--timeout", type=float, default=60.0)
    a = ap.parse_args()
    run = f"py{os.getpid()}"
    tmp = tempfile.mkdtemp(prefix="netmarl-zenoh-client-")
    procs = []
    try:
        plant_ep = f"tcp/127.0.0.1:{free_port()}"
        common = ["--run", run, "--discovery", "gossip"]
        rendezvous = plant_ep
        dial = []
        if a.router:
            rendezvous = f"tcp/127.0.0.1:{free_port()}"
            procs.append(start(a.bin, ["router", "--listen", rendezvous], f"{tmp}/router.log"))
            dial = ["--connect", rendezvous]
        procs.append(start(a.bin, ["plant", "--n", str(a.n), "--listen", plant_ep, *dial, *common,
                                   "--data-dir", f"{tmp}/plant"], f"{tmp}/plant.log"))
        for i in range(a.n):
            procs.append(start(a.bin, ["agent", "--id", str(i), "--connect", rendezvous, *common,
                                       "--data-dir", f"{tmp}/agent{i}"], f"{tmp}/agent{i}.log"))

        wait_listening(rendezvous, a.timeout)
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(a.mode))
        conf.insert_json5("connect/endpoints", json.dumps([rendezvous]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        session = zenoh.open(conf)
        lock = threading.Lock()
        telemetry, status, problems = {}, [], []

        def on_telemetry(sample):
            key = str(sample.key_expr)
            try:
                msg = json.loads(sample.payload.to_bytes())
                i = int(key.rsplit("/", 1)[1])
                if msg.get("agent", i) != i:
                    problems.append(f"{key} carries agent {msg.get('agent')}")
                with lock:
                    telemetry.setdefault(i, []).append(msg)
            except Exception as e:
                problems.append(f"{key}: {e!r}")

        def on_status(sample):
            try:
                with lock:
                    status.append(json.loads(sample.payload.to_bytes()))
            except Exception as e:
                problems.append(f"status: {e!r}")

        subs = [session.declare_subscriber(f"netmarl/{run}/telemetry/*", on_telemetry),
                session.declare_subscriber(f"netmarl/{run}/status/plant", on_status)]
        deadline = time.time() + a.timeout
        while time.time() < deadline:
            with lock:
                # A stream, not one sample: 10 messages from every agent, 10 rounds of status.
                done = len(telemetry) == a.n and all(len(v) >= 10 for v in telemetry.values()) \
                    and len(status) >= 2 and status[-1].get("round", 0) >= status[0].get("round", 0) + 10
            if done:
                break
            for p in procs:
                if p.poll() is not None:
                    sys.exit(f"FAIL: {p.args[1]} exited with {p.returncode}; logs in {tmp}")
            time.sleep(0.2)
        tokens = [str(r.ok.key_expr) for r in session.liveliness().get(f"netmarl/{run}/alive/agent/*") if r.ok]
        for s in subs:
            s.undeclare()
        session.close()
        with lock:
            heard = {i: len(v) for i, v in sorted(telemetry.items())}
            rounds = [s.get("round") for s in status]
        if problems:
            sys.exit(f"FAIL: malformed telemetry: {problems[:5]}")
        if len(heard) != a.n:
            sys.exit(f"FAIL: telemetry from agents {sorted(heard)} of {a.n} within {a.timeout} s; logs in {tmp}")
        if min(heard.values()) < 10:
            sys.exit(f"FAIL: fewer than 10 telemetry messages from some agent within {a.timeout} s: {heard}")
        if len(rounds) < 2 or rounds[-1] < rounds[0] + 10:
            sys.exit(f"FAIL: plant status rounds {rounds[:3]}…{rounds[-1:]}: not advancing 10 rounds")
        if len(tokens) != a.n:
            sys.exit(f"FAIL: liveliness tokens {tokens}, expected {a.n}")
        print(f"ok: eclipse-zenoh {a.mode} given only {'a router' if a.router else 'the plant'}'s locator: "
              f"telemetry from every agent {heard}, plant status rounds {rounds[0]} -> {rounds[-1]}, "
              f"{len(tokens)} liveliness tokens")
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, signal.SIGTERM)
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(p.pid, signal.SIGKILL)


if __name__ == "__main__":
    main()
