#!/usr/bin/env python3
"""The dashboard seen from outside: a real Prometheus text parser and a real browser.

Starts `netmarl up` (embedded, N agents, its own ports and data directory), then
 1. parses /metrics with prometheus_client's parser and checks the per-agent series;
 2. loads / in headless Chromium (Debian's chromium + chromium-driver, through selenium),
    waits until every plot has drawn data and the graph shows N nodes, and saves a
    screenshot (default target/ci-artifacts/dashboard.png).
Every wait is bounded; nothing is asserted about speed. Exit status 0 = all checks held.
"""

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import urllib.request

# The dashboard (prometheus-client crate) speaks OpenMetrics text: parse it with the
# OpenMetrics parser of the Python reference client.
from prometheus_client.openmetrics.parser import text_string_to_metric_families


def get(url, timeout=2.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return r.read().decode()


def wait(what, timeout, fn):
    deadline = time.monotonic() + timeout
    last = None
    while time.monotonic() < deadline:
        try:
            v = fn()
            if v:
                return v
        except Exception as e:  # not up yet
            last = e
        time.sleep(0.2)
    raise SystemExit(f"FAIL: timed out after {timeout}s waiting for {what} (last error: {last})")


def check_metrics(base, n):
    text = get(base + "/metrics")
    families = {f.name: f for f in text_string_to_metric_families(text)}
    need = ["netmarl_agent_round", "netmarl_agent_disagreement", "netmarl_agent_degree",
            "netmarl_agent_rejected_messages", "netmarl_agent_round_duration_seconds",
            "netmarl_run_round", "netmarl_run_reward_window"]
    for name in need:
        assert name in families, f"{name} missing; have {sorted(families)}"
    for name in ["netmarl_agent_round", "netmarl_agent_disagreement", "netmarl_agent_degree"]:
        agents = {s.labels.get("agent") for s in families[name].samples}
        assert agents == {str(i) for i in range(n)}, f"{name}: agents {agents}"
    reasons = {s.labels["reason"] for s in families["netmarl_agent_rejected_messages"].samples}
    assert {"stale", "non_finite", "dimension"} <= reasons, reasons
    hist = families["netmarl_agent_round_duration_seconds"]
    assert hist.type == "histogram", hist.type
    counts = {s.labels["agent"]: s.value for s in hist.samples if s.name.endswith("_count")}
    assert len(counts) == n and all(c > 0 for c in counts.values()), counts
    samples = sum(len(f.samples) for f in families.values())
    print(f"metrics: {len(families)} families, {samples} samples parsed by prometheus_client; "
          f"per-agent series for all {n} agents")


def browser_check(base, n, shot):
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for a in ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              "--window-size=1400,1250"]:
        opts.add_argument(a)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_bin = shutil.which("chromedriver")
    if not chromium or not driver_bin:
        raise SystemExit("FAIL: chromium / chromedriver not found: run ./scripts/setup.sh as root")
    opts.binary_location = chromium
    driver = webdriver.Chrome(service=Service(driver_bin), options=opts)
    try:
        driver.get(base + "/")
        plots = ["plot-reward", "plot-disagreement", "plot-q", "plot-rps"]

        def drawn():
            pts = {p: int(driver.find_element("id", p).get_attribute("data-points") or 0)
                   for p in plots}
            nodes = len(driver.find_elements("css selector", "#graph circle.node"))
            rows = len(driver.find_elements("css selector", "#agents tbody tr"))
            ok = all(v > 0 for v in pts.values()) and nodes == n and rows == n
            return (pts, nodes, rows) if ok else None

        pts, nodes, rows = wait("every plot to draw data and the graph to show N nodes", 60, drawn)
        edges = len(driver.find_elements("css selector", "#graph line.edge"))
        title = driver.find_element("id", "run-id").text
        assert f"N = {n}" in title, title
        os.makedirs(os.path.dirname(os.path.abspath(shot)), exist_ok=True)
        driver.save_screenshot(shot)
        print(f"browser: plots drew {pts} points, graph {nodes} nodes and {edges} edges, "
              f"table {rows} rows; screenshot {shot}")
    finally:
        driver.quit()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--bin", default="target/debug/netmarl", help="the netmarl binary")
    ap.add_argument("--n", type=int, default=8, help="agents")
    ap.add_argument("--port", type=int, default=37000, help="first port of the block used")
    ap.add_argument("--screenshot", default="target/ci-artifacts/dashboard.png")
    args = ap.parse_args()
    data = tempfile.mkdtemp(prefix="netmarl-browser-")
    dash = f"127.0.0.1:{args.port}"
    base = "http://" + dash
    log = open(os.path.join(data, "up.log"), "w")
    proc = subprocess.Popen(
        [args.bin, "up", "--n", str(args.n), "--fresh", "--data-dir", data,
         "--base-port", str(args.port + 100), "--http-port", str(args.port + 300),
         "--dashboard", dash],
        stdout=log, stderr=subprocess.STDOUT)
    ok = False
    try:
        run = wait("the dashboard to see every agent and 500 rounds", 90, lambda: (
            lambda r: r if r["agents_alive"] == args.n and (r["round"] or 0) >= 500 else None
        )(json.loads(get(base + "/api/v1/run"))))
        print(f"run: round {run['round']}, {run['agents_alive']}/{run['agents_expected']} agents alive")
        # Wait for a state poll so the polled series (rejections, counters) exist.
        wait("polled counters", 30, lambda: all(
            a["gossip_sent"] is not None for a in json.loads(get(base + "/api/v1/agents"))))
        check_metrics(base, args.n)
        browser_check(base, args.n, args.screenshot)
        ok = True
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            code = "killed"
        log.close()
        if not ok or code != 0:
            print(open(os.path.join(data, "up.log")).read()[-4000:], file=sys.stderr)
        if code != 0:
            raise SystemExit(f"FAIL: netmarl up exited with {code}")
        shutil.rmtree(data, ignore_errors=True)
    print("PASS: dashboard metrics parse and the page renders live data")


if __name__ == "__main__":
    main()
