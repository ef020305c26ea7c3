#!/usr/bin/env python3
"""The dashboard seen from outside: a real Prometheus text parser and a real browser.

Starts `netmarl up --processes` (N agents, each its own process, a full graph, the plant
on a clock of PERIOD_MS, fixed gossip deadlines, its own ports and data directory). Once
the run is going, one agent (STALLED) is made a flaky peer: SIGSTOP / SIGCONT in turns,
so its gossip misses about half of its rounds at every neighbour while it stays alive.
Then
 1. waits until the REST API flags every edge from the stalled agent as lossy;
 2. parses /metrics with prometheus_client's parser and checks the per-agent series, the
    per-edge loss ratios (the stalled agent's edges over the threshold, most others under)
    and the plant clock's figures;
 3. loads / in headless Chromium (Debian's chromium + chromium-driver, through selenium),
    waits until every plot has drawn data, the graph shows N nodes with the stalled
    agent's edges drawn as lossy (another colour and width than healthy ones) and the
    clock figures are shown, and saves a screenshot (default
    target/ci-artifacts/dashboard.png).
The agent is resumed before the stack is stopped, and `up` must exit 0. Every wait is
bounded; nothing is asserted about speed. Exit status 0 = all checks held.
"""

import argparse
import json
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import threading
import time
import urllib.request

# The dashboard (prometheus-client crate) speaks OpenMetrics text: parse it with the
# OpenMetrics parser of the Python reference client.
from prometheus_client.openmetrics.parser import text_string_to_metric_families

# The plant ticks every PERIOD_MS; agents wait at most GOSSIP_MS for a neighbour, always
# (fixed deadlines: a healthy neighbour's gossip is not cut short by an adaptive wait on a
# loaded machine).
PERIOD_MS = 50
GOSSIP_MS = 30
ACTION_MS = 45
# The agent made flaky, and how long it is stopped and then runs, in turns (stops well
# under the 1 s link lease: it stays alive to its peers).
STALLED = 3
STOP_S, RUN_S = 0.3, 0.3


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


def check_metrics(base, n, lossy_ratio):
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
    # Per-edge loss over the recent polls, as each receiving agent counted it.
    ratio = {(s.labels["from"], s.labels["to"]): s.value
             for s in families["netmarl_dashboard_edge_missing_ratio"].samples}
    stalled = str(STALLED)
    for j in map(str, range(n)):
        if j != stalled:
            r = ratio.get((stalled, j))
            assert r is not None and r >= lossy_ratio, f"{stalled} -> {j}: missing ratio {r}"
    others = [r for (f, t), r in ratio.items() if stalled not in (f, t)]
    healthy = [r for r in others if r < lossy_ratio]
    assert len(others) == (n - 1) * (n - 2), f"edges between the other agents: {len(others)}"
    assert len(healthy) * 2 > len(others), f"most other edges healthy: {sorted(others)}"
    lossy = families["netmarl_dashboard_lossy_edges"].samples[0].value
    assert lossy >= n - 1, f"netmarl_dashboard_lossy_edges {lossy}"
    outcomes = {s.labels["outcome"] for s in families["netmarl_agent_edge_gossip"].samples}
    assert outcomes == {"delivered", "late", "missing"}, outcomes
    # The plant's clock.
    period = families["netmarl_run_period_seconds"].samples[0].value
    assert abs(period - PERIOD_MS / 1e3) < 1e-9, f"netmarl_run_period_seconds {period}"
    ticks = {s.labels["quantile"]: s.value for s in families["netmarl_run_tick_interval_seconds"].samples}
    assert set(ticks) == {"0.5", "0.99"} and 0 < ticks["0.5"] <= ticks["0.99"], ticks
    samples = sum(len(f.samples) for f in families.values())
    print(f"metrics: {len(families)} families, {samples} samples parsed by prometheus_client; "
          f"per-agent series for all {n} agents; edges from agent {STALLED} missing "
          f"{min(ratio[(stalled, j)] for j in map(str, range(n)) if j != stalled):.2f}.."
          f"{max(ratio[(stalled, j)] for j in map(str, range(n)) if j != stalled):.2f}, "
          f"{len(healthy)}/{len(others)} other edges under {lossy_ratio}; "
          f"tick p50 {ticks['0.5'] * 1e3:.1f} ms, p99 {ticks['0.99'] * 1e3:.1f} ms")


def children(pid):
    """(pid, argv) of every child process of `pid`."""
    out = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                ppid = int(f.read().rsplit(")", 1)[1].split()[1])
            with open(f"/proc/{entry}/cmdline", "rb") as f:
                argv = f.read().decode().split("\0")
        except (OSError, IndexError, ValueError):
            continue
        if ppid == pid:
            out.append((int(entry), argv))
    return out


def agent_pid(up_pid, i):
    """The pid of `netmarl agent --id i`, a child of `netmarl up --processes`."""
    def find():
        for pid, argv in children(up_pid):
            if argv[1:2] == ["agent"] and "--id" in argv and argv[argv.index("--id") + 1] == str(i):
                return pid
        return None
    return wait(f"the process of agent {i}", 10, find)


class Staller(threading.Thread):
    """Stops and continues one process in turns until stopped (and leaves it running)."""

    def __init__(self, pid):
        super().__init__(daemon=True)
        self.pid, self.done = pid, threading.Event()

    def run(self):
        try:
            while not self.done.is_set():
                os.kill(self.pid, signal.SIGSTOP)
                self.done.wait(STOP_S)
                os.kill(self.pid, signal.SIGCONT)
                self.done.wait(RUN_S)
        except ProcessLookupError:
            pass  # it ended: `up`'s exit status says why

    def stop(self):
        self.done.set()
        if self.is_alive():
            self.join(timeout=5)
        try:
            os.kill(self.pid, signal.SIGCONT)
        except ProcessLookupError:
            pass


def lossy_from(edges, k, n):
    """`edges` when every edge from agent k (to each other agent) is flagged lossy."""
    flagged = {e["to"] for e in edges["edges"] if e["from"] == k and e["lossy"]}
    return edges if flagged == set(range(n)) - {k} else None


def headless_chromium(size="1400,1600"):
    """Debian's chromium through chromium-driver, headless (scripts/setup.sh installs both)."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    for a in ["--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              f"--window-size={size}"]:
        opts.add_argument(a)
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    driver_bin = shutil.which("chromedriver")
    if not chromium or not driver_bin:
        raise SystemExit("FAIL: chromium / chromedriver not found: run ./scripts/setup.sh as root")
    opts.binary_location = chromium
    return webdriver.Chrome(service=Service(driver_bin), options=opts)


def browser_check(base, n, shot):
    driver = headless_chromium()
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
        title = driver.find_element("id", "run-id").text
        assert f"N = {n}" in title, title

        # Each half of an edge is what the agent at its end received from the other. The
        # page redraws every second: read the drawing in one script, not element by element.
        def drawing():
            return driver.execute_script("""
              const halves = [...document.querySelectorAll("#graph g.edge line.half")].map((h) => ({
                from: +h.dataset.from, to: +h.dataset.to, band: h.classList[1],
                stroke: h.getAttribute("stroke"), width: +h.getAttribute("stroke-width")}));
              const g = document.querySelector('#graph g.edge[data-a="' + arguments[0] + '"][data-b="' + arguments[1] + '"] title');
              const rows = [...document.querySelectorAll("#edges tbody tr")].map((r) => ({
                from: +r.dataset.from, to: +r.dataset.to, band: r.className}));
              return {halves, tip: g ? g.textContent : null, rows,
                      lossy: +document.getElementById("graph").dataset.lossy};
            """, min(STALLED, 0), max(STALLED, 0))

        def lossy_drawn():
            d = drawing()
            hs = {(h["from"], h["to"]): h for h in d["halves"]}
            stalled = [hs.get((STALLED, j)) for j in range(n) if j != STALLED]
            ok = len(hs) == n * (n - 1) and all(h and h["band"] in ("lossy", "bad") for h in stalled)
            return (d, hs) if ok else None

        d, hs = wait(f"every edge from agent {STALLED} drawn lossy", 30, lossy_drawn)
        bad = [hs[(STALLED, j)] for j in range(n) if j != STALLED]
        good = [h for (f, t), h in hs.items() if STALLED not in (f, t) and h["band"] == "ok"]
        assert len(good) * 2 > (n - 1) * (n - 2), f"most other edges drawn healthy: {hs}"
        # Drawn distinctly: another colour and a heavier line than any healthy half.
        assert {h["stroke"] for h in bad}.isdisjoint({h["stroke"] for h in good}), (bad, good[:3])
        assert min(h["width"] for h in bad) > max(h["width"] for h in good), (bad, good[:3])
        assert d["lossy"] >= n - 1, d["lossy"]
        assert any(r["from"] == STALLED and r["band"] in ("lossy", "bad") for r in d["rows"]), \
            f"the edge table lists the stalled agent's edges first: {d['rows']}"
        tip = d["tip"] or ""
        assert f"{STALLED} → 0:" in tip and "LOSSY" in tip and "delivered" in tip, tip

        # The plant's clock.
        def clock():
            if not driver.find_element("id", "st-clock").is_displayed():
                return None
            f = {k: driver.find_element("id", k).text for k in ["st-period", "st-tps", "st-p50", "st-p99"]}
            return f if f["st-period"] == str(PERIOD_MS) and float(f["st-p50"]) > 0 else None

        clk = wait("the plant clock's figures on the page", 15, clock)
        assert float(clk["st-tps"]) > 0 and float(clk["st-p99"]) >= float(clk["st-p50"]), clk
        os.makedirs(os.path.dirname(os.path.abspath(shot)), exist_ok=True)
        driver.save_screenshot(shot)
        print(f"browser: plots drew {pts} points, graph {nodes} nodes and {len(hs) // 2} edges, "
              f"the {len(bad)} edges from agent {STALLED} drawn lossy ({sorted({h['stroke'] for h in bad})}, "
              f"width >= {min(h['width'] for h in bad):.3f}) and {len(good)} of "
              f"{(n - 1) * (n - 2)} other halves healthy ({good[0]['stroke']}, width <= "
              f"{max(h['width'] for h in good):.3f}); clock {clk['st-period']} ms, "
              f"{clk['st-tps']} ticks/s, p50 {clk['st-p50']} ms, p99 {clk['st-p99']} ms; "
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
        [args.bin, "up", "--processes", "--n", str(args.n), "--fresh", "--data-dir", data,
         "--base-port", str(args.port + 100), "--http-port", str(args.port + 300),
         "--dashboard", dash, "--topology", "full", "--period-ms", str(PERIOD_MS),
         "--deadlines", "fixed", "--gossip-deadline-ms", str(GOSSIP_MS),
         "--action-deadline-ms", str(ACTION_MS)],
        stdout=log, stderr=subprocess.STDOUT)
    ok = False
    staller = None
    try:
        run = wait("the dashboard to see every agent and 200 rounds", 90, lambda: (
            lambda r: r if r["agents_alive"] == args.n and (r["round"] or 0) >= 200 else None
        )(json.loads(get(base + "/api/v1/run"))))
        print(f"run: round {run['round']}, {run['agents_alive']}/{run['agents_expected']} agents alive, "
              f"clock {run['clock']}")
        assert run["clock"] and run["clock"]["period_ms"] == PERIOD_MS, run["clock"]
        # Wait for a state poll so the polled series (rejections, counters) exist.
        wait("polled counters", 30, lambda: all(
            a["gossip_sent"] is not None for a in json.loads(get(base + "/api/v1/agents"))))
        staller = Staller(agent_pid(proc.pid, STALLED))
        staller.start()
        edges = wait(f"every edge from agent {STALLED} flagged lossy", 60,
                     lambda: lossy_from(json.loads(get(base + "/api/v1/edges")), STALLED, args.n))
        flagged = [e for e in edges["edges"] if e["lossy"]]
        print(f"edges: {len(flagged)} of {len(edges['edges'])} directed edges lossy over the last "
              f"{edges['window_polls']} polls, e.g. {flagged[0]['from']} -> {flagged[0]['to']}: "
              f"{flagged[0]['window']}")
        check_metrics(base, args.n, edges["lossy_ratio"])
        browser_check(base, args.n, args.screenshot)
        ok = True
    finally:
        try:
            if staller:
                staller.stop()
        finally:
            proc.send_signal(signal.SIGINT)
        try:
            code = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            roles = children(proc.pid)
            proc.kill()
            for pid, _ in roles:  # `up --processes` leaves no role behind
                os.kill(pid, signal.SIGKILL)
            code = "killed"
        log.close()
        if not ok or code != 0:
            print(open(os.path.join(data, "up.log")).read()[-4000:], file=sys.stderr)
        if code != 0:
            raise SystemExit(f"FAIL: netmarl up exited with {code}")
        shutil.rmtree(data, ignore_errors=True)
    print("PASS: dashboard metrics parse, the page renders live data, the flaky agent's "
          "edges are flagged and drawn lossy, and the plant clock is shown")


if __name__ == "__main__":
    main()
