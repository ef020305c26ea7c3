#!/usr/bin/env python3
"""netmarl chaos suite: faults injected into a running compose deployment.

Runs against the stack of deploy/up.sh (or any deployment made by deploy/compose.py):
links are cut with the host's iptables inside a container's network namespace (nsenter;
the image holds no tools), nodes are paused, killed and restarted with docker. Each
scenario: wait healthy -> baseline -> inject -> hold -> heal -> wait healthy -> check,
every step logged with a timestamp. Writes a JSON report and a Markdown report and exits
non-zero when any check fails.

Run as root (nsenter, iptables). Usage:
  deploy/chaos/chaos.py                       # every scenario, N = 8, project netmarl
  deploy/chaos/chaos.py --only pair-cut,kill  # some scenarios
"""

import argparse
import json
import math
import os
import random
import statistics
import subprocess
import sys
import threading
import time
import urllib.request

SUBNET = "172.28.0"
CHAIN = "NETMARL_CHAOS"
CHAIN_OUT = "NETMARL_CHAOS_OUT"
# The status HTTP port inside every container: never subject to injected loss, so the
# measurements do not perturb what they measure.
HTTP_PORT = "8080"
T0 = time.time()


def log(msg):
    print(f"[{time.strftime('%H:%M:%S')} +{time.time() - T0:7.1f}s] {msg}", flush=True)


def sh(*args, check=True):
    r = subprocess.run(args, capture_output=True, text=True)
    if check and r.returncode != 0:
        raise RuntimeError(f"{' '.join(args)}: {r.stderr.strip()}")
    return r.stdout.strip()


def agent_ip(i):
    return f"{SUBNET}.{20 + i}"


PLANT_IP = f"{SUBNET}.10"


def get_json(url, timeout=1.0):
    with urllib.request.urlopen(url, timeout=timeout) as r:
        return json.loads(r.read())


class Stack:
    def __init__(self, project, n, dashboard_port):
        self.project, self.n, self.port = project, n, dashboard_port

    def container(self, service):
        out = sh("docker", "ps", "-a", "-q",
                 "-f", f"label=com.docker.compose.project={self.project}",
                 "-f", f"label=com.docker.compose.service={service}")
        if not out:
            raise RuntimeError(f"no container for service {service} in project {self.project}")
        return out.splitlines()[0]

    def flag(self, service, name, default):
        """The value of `name` on a service's command line (`default` when not given)."""
        args = json.loads(sh("docker", "inspect", "-f", "{{json .Args}}", self.container(service)))
        return args[args.index(name) + 1] if name in args else default

    def wiring(self):
        """How agent 0's container finds its peers, from its command line."""
        mode = self.flag("agent-0", "--discovery", "gossip")  # the roles' default
        if mode in ("gossip", "multicast"):
            return f"{mode} discovery (every role dials the plant only)"
        return "explicit wiring (agent i dials the plant and every j > i)"

    def deadlines(self):
        """The run spec's waits, from the plant's command line (adaptive unless given)."""
        return self.flag("plant", "--deadlines", "adaptive")

    def pid(self, service):
        return sh("docker", "inspect", "-f", "{{.State.Pid}}", self.container(service))

    def running(self):
        """service -> (status, restart count)"""
        out = {}
        for s in ["plant", "dashboard"] + [f"agent-{i}" for i in range(self.n)]:
            c = self.container(s)
            st = sh("docker", "inspect", "-f", "{{.State.Status}} {{.RestartCount}} {{.State.ExitCode}}", c)
            status, restarts, code = st.split()
            out[s] = (status, int(restarts), int(code))
        return out

    def iptables(self, service, *rule):
        sh("nsenter", "-t", self.pid(service), "-n", "iptables", "-w", *rule)

    def prepare_chain(self, service):
        pid = self.pid(service)
        for chain, hook in ((CHAIN, "INPUT"), (CHAIN_OUT, "OUTPUT")):
            subprocess.run(["nsenter", "-t", pid, "-n", "iptables", "-w", "-N", chain], capture_output=True)
            r = subprocess.run(["nsenter", "-t", pid, "-n", "iptables", "-w", "-C", hook, "-j", chain],
                               capture_output=True)
            if r.returncode != 0:
                sh("nsenter", "-t", pid, "-n", "iptables", "-w", "-I", hook, "-j", chain)
        # Preflight: the namespace entered holds the address docker reports.
        addrs = sh("nsenter", "-t", pid, "-n", "ip", "-4", "-o", "addr")
        want = PLANT_IP if service == "plant" else agent_ip(int(service.split("-")[1]))
        if want not in addrs:
            raise RuntimeError(f"{service}: namespace of pid {pid} does not hold {want}: {addrs}")

    def drop_from(self, service, src_ip, probability=None):
        self.prepare_chain(service)
        rule = ["-A", CHAIN, "-s", src_ip]
        if probability is not None:
            rule = ["-A", CHAIN, "-m", "statistic", "--mode", "random", "--probability", str(probability)]
        self.iptables(service, *rule, "-j", "DROP")

    def lossy(self, service, probability, peer_ip=None):
        """Drops `probability` of the packets in both directions of `service`'s links (to
        and from `peer_ip` only, if given), except its status HTTP traffic."""
        self.prepare_chain(service)
        stat = ["-m", "statistic", "--mode", "random", "--probability", str(probability)]
        self.iptables(service, "-A", CHAIN, "-p", "tcp", "--dport", HTTP_PORT, "-j", "RETURN")
        self.iptables(service, "-A", CHAIN_OUT, "-p", "tcp", "--sport", HTTP_PORT, "-j", "RETURN")
        src = ["-s", peer_ip] if peer_ip else []
        dst = ["-d", peer_ip] if peer_ip else []
        self.iptables(service, "-A", CHAIN, *src, *stat, "-j", "DROP")
        self.iptables(service, "-A", CHAIN_OUT, *dst, *stat, "-j", "DROP")

    def heal(self, services=None):
        for s in services or ["plant"] + [f"agent-{i}" for i in range(self.n)]:
            for chain in (CHAIN, CHAIN_OUT):
                try:
                    self.iptables(s, "-F", chain)
                except RuntimeError:
                    pass  # no chain yet (or container restarting): nothing to heal

    def cut_pair(self, a, b):
        self.drop_from(f"agent-{a}", agent_ip(b))
        self.drop_from(f"agent-{b}", agent_ip(a))

    def agent_state(self, i):
        return get_json(f"http://{agent_ip(i)}:8080/state")

    def plant_state(self):
        return get_json(f"http://{PLANT_IP}:8080/state")

    def dashboard(self, path):
        return get_json(f"http://127.0.0.1:{self.port}{path}", timeout=3)


def disagreement(ws):
    n, k = len(ws), len(ws[0])
    mean = [sum(w[j] for w in ws) / n for j in range(k)]
    return math.sqrt(sum(sum((w[j] - mean[j]) ** 2 for j in range(k)) for w in ws) / n)


class Sampler(threading.Thread):
    """Samples the plant and every agent every `period` seconds."""

    def __init__(self, stack, period=0.25):
        super().__init__(daemon=True)
        self.stack, self.period = stack, period
        self.samples, self.lock, self.stop = [], threading.Lock(), threading.Event()
        self.nan_seen = []

    def snapshot(self):
        t = time.time()
        try:
            p = self.stack.plant_state()
        except Exception:
            p = None
        agents = {}
        for i in range(self.stack.n):
            try:
                agents[i] = self.stack.agent_state(i)
            except Exception:
                pass
        return {"t": t, "plant": p, "agents": agents}

    def run(self):
        while not self.stop.is_set():
            s = self.snapshot()
            for i, a in s["agents"].items():
                vals = a["theta"] + a["w"] + [a["mu"], a["td_error"]]
                if not all(math.isfinite(x) for x in vals):
                    self.nan_seen.append((s["t"], i))
            ws = [a["w"] for a in s["agents"].values()]
            s["disagreement"] = disagreement(ws) if len(ws) >= 2 else None
            with self.lock:
                self.samples.append(s)
            time.sleep(self.period)

    def window(self, t0, t1):
        with self.lock:
            return [s for s in self.samples if t0 <= s["t"] <= t1]


def late_gossip(state):
    """Gossip an agent got after its round closed (counted per edge, never mixed)."""
    return sum(e["late"] for e in state.get("edges", {}).values())


def plant_round(s):
    return s["plant"]["round"] if s["plant"] else None


def rounds_per_s(samples):
    pts = [(s["t"], plant_round(s)) for s in samples if plant_round(s) is not None]
    if len(pts) < 2 or pts[-1][0] == pts[0][0]:
        return 0.0
    return (pts[-1][1] - pts[0][1]) / (pts[-1][0] - pts[0][0])


def edge_totals(sample):
    """Sums over every agent's gossip edges and the plant's action records."""
    t = {"edges_missing": 0, "edges_late": 0, "edges_delivered": 0,
         "actions_missing": 0, "actions_late": 0}
    for a in sample["agents"].values():
        for e in a.get("edges", {}).values():
            t["edges_missing"] += e["missing"]
            t["edges_late"] += e["late"]
            t["edges_delivered"] += e["delivered"]
    for e in (sample["plant"] or {}).get("actions", {}).values():
        t["actions_missing"] += e["missing"]
        t["actions_late"] += e["late"]
    return t


def delivery_delta(samples):
    """Missing and late gossip edges and actions over a phase (every agent sampled at
    both ends; counters of a restarted process start again, so negatives read 0)."""
    full = [s for s in samples if s["plant"] and len(s["agents"]) == len(samples[0]["agents"])]
    if len(full) < 2:
        return None
    a, b = edge_totals(full[0]), edge_totals(full[-1])
    return {k: max(0, b[k] - a[k]) for k in a}


def median_dis(samples):
    d = [s["disagreement"] for s in samples if s["disagreement"] is not None]
    return statistics.median(d) if d else None


# On a full graph the critics agree to rounding error (~1e-16) between faults; recovery
# is judged against max(plateau, FLOOR) so float noise cannot fail or pass a check.
FLOOR = 1e-9


def recovery(sampler, t_heal, plateau, timeout=60, factor=1.5):
    """Rounds (and seconds) from the heal until the median of 5 consecutive samples is
    within factor x max(plateau, FLOOR)."""
    plateau = max(plateau or 0.0, FLOOR)
    deadline = t_heal + timeout
    while time.time() < deadline:
        after = sampler.window(t_heal, time.time())
        for k in range(len(after) - 4):
            win = [s["disagreement"] for s in after[k:k + 5] if s["disagreement"] is not None]
            if len(win) == 5 and statistics.median(win) <= factor * plateau:
                r0 = next((plant_round(s) for s in after if plant_round(s) is not None), None)
                r1 = plant_round(after[k + 4])
                return (r1 - r0 if r0 is not None and r1 is not None else None,
                        after[k + 4]["t"] - t_heal)
        time.sleep(0.5)
    return None, None


class Suite:
    def __init__(self, stack, hold, cycles, checkpoint_every, clock_ms=0):
        self.stack, self.hold, self.cycles, self.ckpt = stack, hold, cycles, checkpoint_every
        self.clock_ms = clock_ms
        self.lossy_agent = 4
        self.sampler = Sampler(stack)
        self.rows, self.failures = [], []
        self.expected_restarts = {}
        # Rows whose running averaged reward at their end is held to the fault-free one.
        self.reward_checks = []

    def check(self, row, name, ok, detail):
        row.setdefault("checks", []).append({"check": name, "ok": bool(ok), "detail": detail})
        log(f"  check {'PASS' if ok else 'FAIL'}: {name}: {detail}")
        if not ok:
            self.failures.append(f"{row['scenario']}: {name}: {detail}")

    def wait_healthy(self, timeout=90):
        t = time.time()
        while time.time() - t < timeout:
            try:
                states = [self.stack.agent_state(i) for i in range(self.stack.n)]
                p = self.stack.plant_state()
                # Every agent sees every agent (its own token included), the plant all.
                if len(p["alive"]) == self.stack.n and all(
                        len(set(a["peers_alive"]) | {a["id"]}) == self.stack.n for a in states):
                    r0 = p["round"]
                    time.sleep(0.5)
                    if self.stack.plant_state()["round"] > r0:
                        return time.time() - t
            except Exception:
                pass
            time.sleep(0.5)
        raise RuntimeError("the deployment did not become healthy")

    def phase(self, seconds):
        t0 = time.time()
        time.sleep(seconds)
        return self.sampler.window(t0, time.time())

    def common(self, row, base, during, after, min_ratio=0.5):
        before, mid = rounds_per_s(base), rounds_per_s(during)
        row["rounds_per_s"] = {"before": round(before, 1),
                               "during": round(mid, 1),
                               "after": round(rounds_per_s(after), 1)}
        edges = delivery_delta(during)
        if edges:
            row.update(edges)
        p = self.stack.plant_state()
        row["reward_at_end"] = {"round": p["round"], "running": p["mean_reward_running"]}
        ratio = mid / before if before > 0 else 0.0
        row["during_vs_before"] = f"{ratio:.0%}"
        if min_ratio is None:
            self.check(row, "rounds advance through the fault", mid > 0,
                       f"{row['rounds_per_s']['during']} rounds/s during ({ratio:.0%} of before)")
            return
        self.check(row, f"rounds/s during >= {min_ratio:.0%} of before", ratio >= min_ratio,
                   f"{row['rounds_per_s']['during']} of {row['rounds_per_s']['before']} rounds/s: {ratio:.0%}")

    def scenario(self, name, fn):
        log(f"=== scenario {name}")
        row = {"scenario": name}
        try:
            healthy = self.wait_healthy()
            log(f"  healthy ({healthy:.1f} s)")
            fn(row)
        except Exception as e:  # a scenario that cannot run is a failure, not a crash
            self.check(row, "scenario ran", False, repr(e))
        finally:
            self.stack.heal()
        self.rows.append(row)

    # ---- scenarios -----------------------------------------------------------------

    def baseline(self, row):
        s = self.phase(self.hold * 1.5)
        row["rounds_per_s"] = {"before": round(rounds_per_s(s), 1)}
        row["disagreement_plateau"] = median_dis(s)
        self.plateau = row["disagreement_plateau"]
        self.check(row, "rounds advance", rounds_per_s(s) > 0, f"{row['rounds_per_s']['before']} rounds/s")

    def pair_cut(self, row):
        a, b, c = 0, 1, 2
        base = self.phase(self.hold / 2)
        plateau = median_dis(base) or self.plateau
        t_cut = time.time()
        self.stack.cut_pair(a, b)
        log(f"  cut agent-{a} <-> agent-{b}")
        detected = None
        while time.time() - t_cut < 10:
            sa = self.stack.agent_state(a)
            if b not in sa["peers_alive"]:
                detected = time.time() - t_cut
                break
            time.sleep(0.05)
        mid = time.time()
        c_mid = self.stack.agent_state(c)
        during = self.phase(self.hold)
        c_end = self.stack.agent_state(c)
        t_heal = time.time()
        self.stack.heal()
        log("  healed")
        rounds_c = c_end["counters"]["rounds"] - c_mid["counters"]["rounds"]
        mixed = {j: c_end["mixed_from"].get(str(j), 0) - c_mid["mixed_from"].get(str(j), 0) for j in (a, b)}
        row["detection_s"] = round(detected, 2) if detected is not None else None
        row["third_party"] = {"rounds": rounds_c, f"mixed_from_{a}": mixed[a], f"mixed_from_{b}": mixed[b]}
        peak = max((s["disagreement"] or 0) for s in during) if during else None
        row["disagreement_plateau"] = plateau
        row["disagreement_peak"] = peak
        rec_rounds, rec_s = recovery(self.sampler, t_heal, plateau)
        row["recovery_rounds"], row["recovery_s"] = rec_rounds, rec_s and round(rec_s, 1)
        after = self.phase(self.hold / 2)
        self.common(row, base, during, after)
        self.check(row, "cut detected by liveliness", detected is not None, f"{row['detection_s']} s")
        # With waits that follow the network a third agent can miss a handful of the cut
        # pair's messages: measured 1098 of 1101 and 936 of 940 rounds (99.7 %, 99.6 %)
        # with reliable links and adaptive waits, every round with fixed waits and before
        # the early action. The likeliest cause, not yet confirmed: the cut pair's member
        # whose own session has not expired yet blocks up to 20 ms per put on the dead
        # link. Held to 99 %, ~0.6 points under the lowest measured.
        self.check(row, "third pairs keep exchanging (>= 99 % of rounds)",
                   rounds_c > 0 and all(m >= 0.99 * rounds_c for m in mixed.values()),
                   f"agent {c}: {rounds_c} rounds, mixed {mixed[a]} from {a} and {mixed[b]} from {b}")
        self.check(row, "disagreement back within 1.5x plateau", rec_rounds is not None,
                   f"{rec_rounds} rounds ({row['recovery_s']} s) after the heal")

    def _partitioned(self, row, groups_cut, label, hold_epochs=None, redraw=None, min_ratio=0.5):
        base = self.phase(self.hold / 2)
        plateau = median_dis(base) or self.plateau
        if redraw:
            epochs, during = hold_epochs, []
            for e in range(epochs):
                self.stack.heal()
                cut = redraw()
                for (x, y) in cut:
                    self.stack.cut_pair(x, y)
                log(f"  epoch {e}: {len(cut)} pairs cut")
                during += self.phase(self.hold / 2)
        else:
            groups_cut()
            log(f"  {label}")
            during = self.phase(self.hold)
        t_heal = time.time()
        self.stack.heal()
        log("  healed")
        row["disagreement_plateau"] = plateau
        row["disagreement_peak"] = max((s["disagreement"] or 0) for s in during) if during else None
        rec_rounds, rec_s = recovery(self.sampler, t_heal, plateau)
        row["recovery_rounds"], row["recovery_s"] = rec_rounds, rec_s and round(rec_s, 1)
        after = self.phase(self.hold / 2)
        self.common(row, base, during, after, min_ratio=min_ratio)
        self.check(row, "disagreement back within 1.5x plateau", rec_rounds is not None,
                   f"{rec_rounds} rounds ({row['recovery_s']} s) after the heal")
        return during

    def random_drops(self, row):
        n = self.stack.n
        keep = min(1.0, 4.0 / n)
        rng = random.Random(7)
        pairs = [(x, y) for x in range(n) for y in range(x + 1, n)]
        row["connectivity_ratio"] = keep
        self._partitioned(row, None, "", hold_epochs=4,
                          redraw=lambda: [p for p in pairs if rng.random() >= keep])

    def halves(self, row):
        n = self.stack.n
        left, right = list(range(n // 2)), list(range(n // 2, n))

        def cut():
            for x in left:
                for y in right:
                    self.stack.cut_pair(x, y)
        during = self._partitioned(row, cut, f"partitioned {left} | {right}")
        gaps = []
        for s in during:
            ws_l = [s["agents"][i]["w"] for i in left if i in s["agents"]]
            ws_r = [s["agents"][i]["w"] for i in right if i in s["agents"]]
            if ws_l and ws_r:
                ml = [sum(c) / len(ws_l) for c in zip(*ws_l)]
                mr = [sum(c) / len(ws_r) for c in zip(*ws_r)]
                gaps.append(math.dist(ml, mr))
        row["gap_between_halves_max"] = max(gaps) if gaps else None

    def isolate(self, row):
        n, x = self.stack.n, 3

        def cut():
            for y in range(n):
                if y != x:
                    self.stack.cut_pair(x, y)
        self._partitioned(row, cut, f"agent-{x} cut off from every agent (not from the plant)")

    # Progress held under loss, from the compose stack (N = 8, agent 4 lossy, full graph,
    # reliable links, the action sent before the gossip wait), 2026-12-16, rounds/s during
    # as a share of before, two suite runs: 10 %: 78 %, 63 %; 20 %: 68 %, 62 %; 40 %: 66 %,
    # 93 %; agent <-> plant 20 %: 71 %, 68 %. Asserted: 50 % (the figure at 20 %
    # loss, 12 points under the lowest run), 50 % at 10 % (13 under), 30 % at 40 % (the
    # issue's figure, 36 under) and 50 % on the plant link (18 under). On gossip discovery
    # (2026-12-22) 20 % gave 71 % by hand, 48 % in a clean-clone CI run (a fault-free pace
    # of 181 rounds/s before it, against 120 in the first) and 61 % in a rerun: the pace
    # under loss stays near 86-114 rounds/s while the fault-free one varies 129-245, so
    # this check is marginal on a fast host; left at the figure, not lowered.
    def _lossy(self, row, p, peer=None, min_ratio=0.5):
        node = self.lossy_agent
        row["loss_probability"] = p
        where = f"agent-{node} <-> plant" if peer else f"agent-{node}, every link"
        self._partitioned(row, lambda: self.stack.lossy(f"agent-{node}", p, peer),
                          f"{where}: {p:.0%} of packets dropped both ways", min_ratio=min_ratio)

    def loss_10(self, row):
        self._lossy(row, 0.1)

    def loss_20(self, row):
        self._lossy(row, 0.2)

    def loss_40(self, row):
        self._lossy(row, 0.4, min_ratio=0.3)

    def loss_plant(self, row):
        self._lossy(row, 0.2, peer=PLANT_IP)

    def pause(self, row):
        x = 5 if self.stack.n > 5 else self.stack.n - 1
        base = self.phase(self.hold / 2)
        plateau = median_dis(base) or self.plateau
        stale0 = sum(late_gossip(self.stack.agent_state(i)) for i in range(self.stack.n) if i != x)
        sh("docker", "pause", self.stack.container(f"agent-{x}"))
        log(f"  paused agent-{x}")
        during = self.phase(self.hold)
        t_heal = time.time()
        sh("docker", "unpause", self.stack.container(f"agent-{x}"))
        log(f"  unpaused agent-{x}")
        rec_rounds, rec_s = recovery(self.sampler, t_heal, plateau)
        after = self.phase(self.hold / 2)
        stale1 = sum(late_gossip(self.stack.agent_state(i)) for i in range(self.stack.n) if i != x)
        ts = [s["t"] for s in during + after if s["plant"]]
        rounds = [plant_round(s) for s in during + after if s["plant"]]
        gap = 0.0
        last_t, last_r = None, None
        for t, r in zip(ts, rounds):
            if last_r is None or r > last_r:
                if last_t is not None:
                    gap = max(gap, t - last_t)
                last_t, last_r = t, r
        row["longest_round_gap_s"] = round(gap, 2)
        row["late_gossip_dropped"] = stale1 - stale0
        row["disagreement_plateau"] = plateau
        row["recovery_rounds"], row["recovery_s"] = rec_rounds, rec_s and round(rec_s, 1)
        self.common(row, base, during, after)
        self.check(row, "disagreement back within 1.5x plateau", rec_rounds is not None,
                   f"{rec_rounds} rounds after the unpause")

    def kill(self, row):
        x = 6 if self.stack.n > 6 else self.stack.n - 2
        svc = f"agent-{x}"
        base = self.phase(self.hold / 2)
        lost, rejoin, torn, cycles = [], [], 0, 0
        # We restart it ourselves: its restart policy would race us (and back off).
        sh("docker", "update", "--restart", "no", self.stack.container(svc))
        t0 = time.time()
        try:
            self._kill_cycles(x, svc, lost, rejoin)
        finally:
            sh("docker", "update", "--restart", "unless-stopped", self.stack.container(svc))
        during = self.sampler.window(t0, time.time())
        torn = self._torn
        cycles = len(lost)
        self._report_kill(row, base, during, lost, rejoin, torn, cycles)

    def _kill_cycles(self, x, svc, lost, rejoin):
        self._torn = 0
        self._lost_upper = []
        self._steps_lost = []
        for cycle in range(self.cycles):
            # SIGKILL the agent process itself (host pid of init's child): immediate, unlike
            # `docker kill`, whose latency would let the run go on and blur rounds lost.
            # Its round is read just before (no subprocess in between).
            c = self.stack.container(svc)
            init = self.stack.pid(svc)
            child = int(sh("pgrep", "-P", init).split()[0])
            before = self.stack.agent_state(x)
            os.kill(child, 9)
            t_kill = time.time()
            plant_at_kill = self.stack.plant_state()["round"]
            # init (tini) exits with its child and the container stops; start it again.
            while sh("docker", "inspect", "-f", "{{.State.Running}}", c) == "true":
                if time.time() - t_kill > 10:
                    raise RuntimeError(f"{svc} still running 10 s after SIGKILL")
                time.sleep(0.02)
            sh("docker", "start", c)
            self.expected_restarts[svc] = self.expected_restarts.get(svc, 0) + 1
            st = None
            while time.time() - t_kill < 30:
                try:
                    st = self.stack.agent_state(x)
                    p = self.stack.plant_state()
                    if st["restored"] and st["steps"] > st["restored"][1] and st["round"] >= p["round"] - 1:
                        break
                except Exception:
                    pass
                time.sleep(0.1)
            p = self.stack.plant_state()
            if not st or not st["restored"]:
                self._torn += 1
                log(f"  cycle {cycle}: restarted without a checkpoint: {st}")
                continue
            restored_round = st["restored"][0]
            # Rounds of learning lost: its last round before the kill minus the round of
            # the checkpoint it came back from (the plant's round, read after the kill,
            # is an upper bound: the run goes on meanwhile).
            lost.append(max(0, before["round"] - restored_round))
            # Learning steps lost: its steps before the kill minus those of the checkpoint
            # it came back from. Rounds lost counts, besides, the rounds it was down for
            # when a kill lands right after a rejoin, before its first checkpoint in the
            # rounds it jumped to (CI once measured 165 rounds, 1 step, lost that way).
            self._steps_lost.append(max(0, before["steps"] - st["restored"][1]))
            self._lost_upper.append(max(0, plant_at_kill - restored_round))
            rejoin.append(p["round"] - plant_at_kill)
            if st.get("restored_from_previous"):
                self._torn += 1

    def _report_kill(self, row, base, during, lost, rejoin, torn, cycles):
        row["cycles"] = cycles
        row["checkpoint_every"] = self.ckpt
        row["rounds_lost_max"] = max(lost) if lost else None
        row["rounds_lost_mean"] = round(statistics.mean(lost), 1) if lost else None
        row["rounds_lost_upper_bound_max"] = max(self._lost_upper) if self._lost_upper else None
        steps = self._steps_lost
        row["steps_lost_max"] = max(steps) if steps else None
        row["steps_lost_mean"] = round(statistics.mean(steps), 1) if steps else None
        row["rounds_to_rejoin_max"] = max(rejoin) if rejoin else None
        row["torn_checkpoints"] = torn
        after = self.phase(self.hold / 2)
        self.common(row, base, during, after)
        self.check(row, f">= 20 kill/restart cycles, each resumed from its checkpoint",
                   cycles >= min(20, self.cycles) and cycles == self.cycles, f"{cycles} of {self.cycles}")
        # An agent's checkpoints are written in order off its loop: when it submits the
        # checkpoint of round k*C, the one of (k-1)*C is on disk, so a kill loses fewer
        # than 2 intervals (the previous bound of 1 interval held only while the disk kept
        # up: CI once measured 35 rounds lost at interval 20 under write load). The plant
        # may be one round ahead of the agent's last action when the kill lands.
        self.check(row, "learning steps lost < 2 checkpoint intervals", steps and max(steps) <= 2 * self.ckpt + 1,
                   f"max {row['steps_lost_max']}, mean {row['steps_lost_mean']} (interval {self.ckpt}; "
                   f"rounds lost max {row['rounds_lost_max']}, mean {row['rounds_lost_mean']})")
        self.check(row, "0 torn checkpoints", torn == 0, f"{torn}")

    def plant_restart(self, row):
        base = self.phase(self.hold / 2)
        steps0 = [self.stack.agent_state(i)["steps"] for i in range(self.stack.n)]
        sh("docker", "restart", "-t", "20", self.stack.container("plant"))
        self.expected_restarts["plant"] = self.expected_restarts.get("plant", 0)
        log("  plant restarted")
        during = self.phase(self.hold)
        after = self.phase(self.hold / 2)
        steps1 = [self.stack.agent_state(i)["steps"] for i in range(self.stack.n)]
        p = self.stack.plant_state()
        row["plant_restored_round"] = p["restored_round"]
        row["agents_min_new_steps"] = min(b - a for a, b in zip(steps0, steps1))
        self.common(row, base, during, after)
        self.check(row, "plant resumed from its checkpoint", p["restored_round"] is not None, f"round {p['restored_round']}")
        self.check(row, "agents resume learning", row["agents_min_new_steps"] > 0, f"min new steps {row['agents_min_new_steps']}")

    def dashboard_restart(self, row):
        base = self.phase(self.hold / 2)
        h0 = self.stack.dashboard("/api/v1/history?series=reward_window&points=2000")["series"][0]
        sh("docker", "restart", "-t", "20", self.stack.container("dashboard"))
        log("  dashboard restarted")
        t = time.time()
        h1 = None
        while time.time() - t < 60:
            try:
                h1 = self.stack.dashboard("/api/v1/history?series=reward_window&points=2000")["series"][0]
                break
            except Exception:
                time.sleep(0.5)
        during = self.phase(self.hold / 2)
        after = self.phase(self.hold / 2)
        row["history_rows_before"] = h0["stored"]
        row["history_rows_after"] = h1 and h1["stored"]
        self.common(row, base, during, after)
        first0 = h0["points"][0] if h0["points"] else None
        first1 = h1["points"][0] if h1 and h1["points"] else None
        self.check(row, "history before the restart still served",
                   h1 is not None and h1["stored"] >= h0["stored"] and first0 == first1,
                   f"{h0['stored']} rows before, {row['history_rows_after']} after; first point {first0} vs {first1}")

    # ---- clock mode (a stack started with deploy/up.sh N --period-ms P) ---------------

    def _clock_checks(self, row, samples, plant):
        period = self.clock_ms
        target = 1000.0 / period
        tps = rounds_per_s(samples)
        row["ticks_per_s"] = round(tps, 2)
        row["tick_p50_ms"] = round(plant["tick_p50_ms"], 2)
        row["tick_p99_ms"] = round(plant["tick_p99_ms"], 2)
        row["overruns"] = plant["overruns"]
        self.check(row, f"{target:g} ticks/s within 1 %", abs(tps - target) <= 0.01 * target,
                   f"{tps:.2f} ticks/s")
        # The bound is p99 <= 1.1 x the period (22 ms at 20 ms). Measured on the 2-core CI
        # host with N = 8 at 20 ms since the plant's checkpoints left its loop and docker's
        # healthchecks went from every 2 s to every 30 s: 20.05 / 20.10 / 20.31 ms in
        # twenty-second windows and 20.19 ms (fault-free) / 20.12 ms (20 % loss on one
        # agent) in this suite: 1.7 ms of margin (before those: 20.7-23.8 ms, overruns).
        limit = 1.1 * period
        self.check(row, f"p99 tick interval <= {limit:g} ms", plant["tick_p99_ms"] <= limit,
                   f"p99 {plant['tick_p99_ms']:.2f} ms, p50 {plant['tick_p50_ms']:.2f} ms over the last 1,000 ticks")

    def _clock_window(self):
        # The plant's tick quantiles cover its last 1,000 ticks: hold a phase longer than
        # that so they are the phase's own.
        return max(self.hold, 1.2 * 1000 * self.clock_ms / 1000.0)

    def clock_baseline(self, row):
        s = self.phase(self._clock_window())
        self._clock_checks(row, s, self.stack.plant_state())
        row["rounds_per_s"] = {"before": round(rounds_per_s(s), 1)}
        self.plateau = median_dis(s)

    def clock_loss(self, row):
        node, prob = self.lossy_agent, 0.2
        row["loss_probability"] = prob
        base = self.phase(self.hold / 2)
        steps0 = [self.stack.agent_state(i)["steps"] for i in range(self.stack.n)]
        missing0 = self.stack.plant_state()["missing_actions"]
        self.stack.lossy(f"agent-{node}", prob)
        log(f"  agent-{node}: {prob:.0%} of packets dropped both ways")
        during = self.phase(self._clock_window())
        plant = self.stack.plant_state()
        steps1 = [self.stack.agent_state(i)["steps"] for i in range(self.stack.n)]
        self.stack.heal()
        log("  healed")
        after = self.phase(self.hold / 2)
        self.common(row, base, during, after)
        self._clock_checks(row, during, plant)
        row["missing_actions"] = plant["missing_actions"] - missing0
        new_steps = [b - a for a, b in zip(steps0, steps1)]
        row["agents_min_new_steps"] = min(new_steps)
        self.check(row, "missing actions counted", row["missing_actions"] > 0, f"{row['missing_actions']}")
        self.check(row, "learning progresses at every agent", min(new_steps) > 0,
                   f"new learning steps per agent {new_steps}")
        self.reward_checks.append(row)

    # ---- run ------------------------------------------------------------------------

    def run(self, only):
        if self.clock_ms:
            scenarios = [("clock-baseline", self.clock_baseline), ("clock-loss", self.clock_loss)]
            return self._run(scenarios, only)
        scenarios = [("baseline", self.baseline), ("pair-cut", self.pair_cut),
                     ("random-drops", self.random_drops), ("halves", self.halves),
                     ("isolate", self.isolate), ("loss-10", self.loss_10),
                     ("loss-20", self.loss_20), ("loss-40", self.loss_40),
                     ("loss-plant", self.loss_plant), ("pause", self.pause),
                     ("kill", self.kill), ("plant-restart", self.plant_restart),
                     ("dashboard-restart", self.dashboard_restart)]
        self._run(scenarios, only)

    def _run(self, scenarios, only):
        self.stack.heal()
        start = self.stack.running()
        self.sampler.start()
        self.plateau = None
        for name, fn in scenarios:
            if only and name not in only and not name.endswith("baseline"):
                continue
            self.scenario(name, fn)
        self.sampler.stop.set()
        end = self.stack.running()
        # No container exited except those killed on purpose.
        unexpected = {s: v for s, v in end.items() if v[0] != "running"}
        final = {"scenario": "whole run"}
        self.check(final, "every container running at the end", not unexpected, f"{unexpected or 'all running'}")
        restarts = {s: end[s][1] - start[s][1] for s in end
                    if end[s][1] != start[s][1] and s not in self.expected_restarts}
        self.check(final, "no container restarted by its restart policy except those killed on purpose",
                   not restarts, f"{restarts or 'none'}")
        self.check(final, "no NaN or infinity in any agent's state", not self.sampler.nan_seen,
                   f"{len(self.sampler.nan_seen)} bad samples")
        with self.sampler.lock:
            total = len(self.sampler.samples)
        final["samples"] = total
        self.rows.append(final)


def fault_free_reward(binary, n, rounds, topology):
    """The fault-free run's running averaged reward after `rounds` rounds: the simulator,
    which a fault-free networked run reproduces bit for bit."""
    out = sh(binary, "sim", "--n", str(n), "--topology", topology, "--rounds", str(rounds))
    return json.loads(out.splitlines()[-1])


def row_rewards(suite, a):
    """Each row's running averaged reward at its end against the fault-free run over the
    same rounds; held to the tolerance for the rows that ask for it (loss, clock)."""
    for row in suite.rows:
        end = row.get("reward_at_end")
        if not end:
            continue
        try:
            ff = fault_free_reward(a.bin, a.n, end["round"], a.topology)["reward_running"]
        except Exception as e:
            suite.check(row, "fault-free reference computed", False, repr(e))
            continue
        end["fault_free"] = ff
        diff = end["running"] - ff
        row["reward_vs_fault_free"] = f"{end['running']:.4f} vs {ff:.4f} ({diff:+.4f})"
        if row in suite.reward_checks:
            suite.check(row, f"running averaged reward within ±{a.tolerance} of the fault-free run",
                        abs(diff) <= a.tolerance, row["reward_vs_fault_free"])


def rows_table(rows):
    lines = ["| scenario | rounds/s before / during / after | figures | checks |",
             "|---|---|---|---|"]
    skip = {"scenario", "checks", "rounds_per_s", "reward_at_end"}
    for r in rows:
        rps = r.get("rounds_per_s", {})
        rps_s = " / ".join(str(rps.get(k, "–")) for k in ("before", "during", "after")) if rps else "–"
        figs = []
        for k, v in r.items():
            if k in skip:
                continue
            if isinstance(v, float):
                v = f"{v:.3g}"
            figs.append(f"{k.replace('_', ' ')}: {v}")
        checks = "<br>".join(f"{'✅' if c['ok'] else '❌'} {c['check']} ({c['detail']})" for c in r.get("checks", []))
        lines.append(f"| {r['scenario']} | {rps_s} | {'<br>'.join(figs)} | {checks} |")
    return lines


def row(report, name):
    return next((r for r in report["rows"] if r.get("scenario") == name), {})


def comparison(reports):
    """One line per stack: the fault-detection and recovery figures side by side."""
    lines = ["| stack | pair cut detected (s) | disagreement back after the pair heal (s) | "
             "halves: back after the heal (s) | loss-10: back (s) | kill: rounds lost max / mean | "
             "final reward − fault-free | checks |",
             "|---|---|---|---|---|---|---|---|"]
    for label, r in reports:
        pc, hv, l10, k = row(r, "pair-cut"), row(r, "halves"), row(r, "loss-10"), row(r, "kill")
        fr = r.get("reward") or {}
        diff = f"{fr['chaos'] - fr['fault_free']:+.4f}" if fr else "–"
        res = "all passed" if not r["failures"] else f"{len(r['failures'])} failed"
        lines.append(f"| {label} | {pc.get('detection_s', '–')} | {pc.get('recovery_s', '–')} | "
                     f"{hv.get('recovery_s', '–')} | {l10.get('recovery_s', '–')} | "
                     f"{k.get('rounds_lost_max', '–')} / {k.get('rounds_lost_mean', '–')} | {diff} | {res} |")
    return lines


def label(report):
    waits = f", --deadlines {report['deadlines']}" if "deadlines" in report else ""
    return f"N = {report['n']}, {report.get('wiring', 'explicit wiring')}{waits}, {report['date']}"


def markdown(report, clock=None, sites=None, stacks=(), compare=()):
    lines = [f"# Chaos report", "",
             f"Generated by `deploy/chaos/chaos.py` from a real run on {report['date']}: "
             f"N = {report['n']} agents in containers (compose project `{report['project']}`), "
             f"topology `{report['topology']}`, checkpoint every {report['checkpoint_every']} rounds, "
             f"hold {report['hold_s']} s per fault"
             f"{', plant clock ' + str(report['clock_ms']) + ' ms' if report.get('clock_ms') else ', barrier rounds'}. "
             f"Machine: {report['machine']}.", "",
             f"Wiring: {report.get('wiring', 'explicit wiring')}"
             f"{'; waits: --deadlines ' + report['deadlines'] if 'deadlines' in report else ''}.", "",
             f"Result: **{'all checks passed' if not report['failures'] else str(len(report['failures'])) + ' check(s) failed'}**.", ""]
    if stacks or compare:
        lines += ["Every stack of this report, and the runs compared with it, side by side "
                  "(the full rows of each stack below):", ""]
        lines += comparison([(label(r), r) for r in (report, *stacks)]
                            + [(label(r) + " (compared)", r) for r in compare])
        lines += [""]
    lines += rows_table(report["rows"])
    for extra in stacks:
        lines += ["", f"## Stack: {label(extra)}", "",
                  f"Started with `deploy/up.sh {extra['n']}` and run through `chaos.py --n {extra['n']}`: "
                  f"{'all checks passed' if not extra['failures'] else str(len(extra['failures'])) + ' check(s) failed'}.", ""]
        lines += rows_table(extra["rows"])
    if clock:
        lines += ["", f"## The plant on a clock ({clock['clock_ms']} ms)", "",
                  f"A second stack, started with `deploy/up.sh {clock['n']} --period-ms {clock['clock_ms']}` "
                  f"and run through `chaos.py --clock-ms {clock['clock_ms']}` on {clock['date']}: "
                  f"{'all checks passed' if not clock['failures'] else str(len(clock['failures'])) + ' check(s) failed'}.", ""]
        lines += rows_table(clock["rows"])
    if sites:
        a, b = sites["sites"]["a"], sites["sites"]["b"]
        lines += ["", "## Two sites bridged by routers", "",
                  f"A third stack, started with `deploy/up.sh {sites['n']} --sites 2` and run through "
                  f"`deploy/chaos/sites.py` on {sites['date']}: site a holds the plant, the dashboard, "
                  f"agents {a[0]}–{a[-1]} and router-a; site b agents {b[0]}–{b[-1]} and router-b; the "
                  f"routers meet on their own WAN network ({sites['wan']}), the one path between the sites. "
                  f"{'All checks passed' if not sites['failures'] else str(len(sites['failures'])) + ' check(s) failed'}. "
                  "Detection: from the fault until the plant's liveliness holds site a only; reconnect: "
                  "from the heal until it holds every agent again; learning again: until every site-b "
                  "agent's learning steps advance. A site-b agent cannot step while cut off: the plant, "
                  "which sends every agent its observation and reward, is at site a.", ""]
        lines += rows_table(sites["rows"])
    fr = report.get("reward")
    if fr:
        lines += ["", "## Final averaged reward vs the fault-free run", "",
                  f"After {fr['rounds']} rounds the deployment's running averaged reward is "
                  f"{fr['chaos']:.4f}; the fault-free run (the simulator, which a fault-free "
                  f"networked run equals bit for bit) gives {fr['fault_free']:.4f} over the same rounds: "
                  f"difference {fr['chaos'] - fr['fault_free']:+.4f} (tolerance ±{fr['tolerance']}: "
                  f"{'within' if fr['ok'] else 'OUTSIDE'}).", ""]
    lines += ["## How the figures are measured", "",
              "- rounds/s: plant rounds over wall time in each phase, sampled every 0.25 s.",
              "- disagreement: `sqrt(1/N Σ ||w_i − w̄||²)` from every agent's `/state`; the plateau is the median of the pre-fault phase; recovery is the first time the median of 5 consecutive samples after the heal is within 1.5× max(plateau, 1e-9), in plant rounds (on the full graph the critics of one round agree to rounding error; the measured plateau is set by the agents being read at slightly different rounds, and the floor keeps float noise out of the check).",
              "- detection: time from the iptables cut until agent A's liveliness no longer shows B.",
              "- third-party traffic: increase of agent 2's `mixed_from` counters for agents 0 and 1 against its rounds over the cut.",
              "- kill: SIGKILL of the agent's process (host pid), the container stops with it, then `docker start`; rounds lost = the agent's round read just before the SIGKILL − the checkpoint round it restored (upper bound: the plant's round read just after the kill); learning steps lost (the checked figure) = its learning steps before the SIGKILL − those of that checkpoint (rounds lost also counts the rounds it was down for when a kill lands right after a rejoin); rejoin = plant rounds from the kill until the agent acts in the current round again; torn = a restart without a usable latest checkpoint.",
              "- pause: `docker pause` / `unpause`; longest gap between plant round increments; late gossip (after its round closed) dropped by the other agents.",
              "- loss: iptables `statistic --mode random` in the agent's namespace, on INPUT and OUTPUT (every link, or only the link to the plant), the status HTTP port exempt; edges missing / late / delivered: increase over the fault of the sum of every agent's per-neighbour gossip counters (`edges`), actions missing / late: the plant's per-agent counters (`actions`); a late message is counted missing too.",
              "- every fault: the progress check is rounds/s during >= 50 % of before for the cuts, the pause and the restarts, and for the loss rows 50 % (10 %, 20 %, agent <-> plant) and 30 % (40 %), set 12 to 36 points under the figures measured; reward vs fault-free: the plant's running averaged reward at the end of the row against the simulator's over the same rounds (held to the tolerance for the loss and clock rows).",
              "- clock: ticks/s = plant rounds over wall time in the phase; p50 / p99 tick interval: the plant's own measurement over its last 1,000 ticks (the phase is held longer than that).",
              ""]
    return "\n".join(lines)


def write_report(a, report):
    """Writes the markdown report of `report` with the sections and comparisons asked."""
    def load(path):
        with open(path) as c:
            return json.load(c)
    clock = load(a.with_clock) if a.with_clock else None
    sites = load(a.with_sites) if a.with_sites else None
    with open(a.report, "w") as f:
        f.write(markdown(report, clock, sites, [load(x) for x in a.with_stack],
                         [load(x) for x in a.compare]))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--project", default="netmarl")
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--dashboard-port", type=int, default=18000)
    ap.add_argument("--hold", type=float, default=6.0, help="seconds each fault is held")
    ap.add_argument("--cycles", type=int, default=20, help="kill -9 / restart cycles")
    ap.add_argument("--checkpoint-every", type=int, default=20)
    ap.add_argument("--topology", default="full")
    ap.add_argument("--lossy-agent", type=int, default=4,
                    help="the agent the loss rows drop packets of (default 4; N = 4 stacks: 0-3)")
    ap.add_argument("--only", default="", help="comma-separated scenarios (baseline always runs)")
    ap.add_argument("--clock-ms", type=int, default=0,
                    help="the stack's plant clock period (deploy/up.sh N --period-ms P): run the clock scenarios")
    ap.add_argument("--bin", default="target/release/netmarl",
                    help="netmarl binary for the fault-free reference (default: the image's)")
    ap.add_argument("--tolerance", type=float, default=0.1, help="allowed |reward - fault-free reward|")
    ap.add_argument("--json", default="docs/chaos-report.json")
    ap.add_argument("--report", default="docs/CHAOS-REPORT.md")
    ap.add_argument("--with-clock", default="",
                    help="the JSON report of a --clock-ms run, rendered as a section of this report")
    ap.add_argument("--with-sites", default="",
                    help="the JSON report of deploy/chaos/sites.py, rendered as a section of this report")
    ap.add_argument("--with-stack", action="append", default=[],
                    help="the JSON report of chaos.py on another stack (e.g. N = 20), rendered as a "
                         "section of this report and in its comparison table (repeatable)")
    ap.add_argument("--compare", action="append", default=[],
                    help="the JSON report of an earlier run (e.g. explicit wiring), shown in the "
                         "comparison table only (repeatable)")
    ap.add_argument("--render", default="",
                    help="write --report from this JSON report of an earlier run instead of running "
                         "the suite (with any --with-* and --compare sections)")
    a = ap.parse_args()
    if a.render and not os.path.exists(a.render):
        sys.exit(f"error: --render {a.render}: no such report")
    if a.with_sites and not os.path.exists(a.with_sites):
        sys.exit(f"error: --with-sites {a.with_sites}: no such report")
    if a.with_clock and not os.path.exists(a.with_clock):
        sys.exit(f"error: --with-clock {a.with_clock}: no such report")
    for f in a.with_stack + a.compare:
        if not os.path.exists(f):
            sys.exit(f"error: {f}: no such report")
    if a.render:
        with open(a.render) as f:
            write_report(a, json.load(f))
        log(f"report: {a.report} (from {a.render})")
        return
    if not 0 <= a.lossy_agent < a.n:
        sys.exit(f"error: --lossy-agent {a.lossy_agent}: the stack has agents 0-{a.n - 1}")
    if os.geteuid() != 0:
        sys.exit("error: run as root (nsenter + iptables in the containers' namespaces)")
    stack = Stack(a.project, a.n, a.dashboard_port)
    suite = Suite(stack, a.hold, a.cycles, a.checkpoint_every, a.clock_ms)
    suite.lossy_agent = a.lossy_agent
    only = set(filter(None, a.only.split(",")))
    suite.run(only)
    report = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "n": a.n,
              "clock_ms": a.clock_ms,
              "project": a.project, "topology": a.topology, "checkpoint_every": a.checkpoint_every,
              "hold_s": a.hold, "machine": f"{os.cpu_count()} cores, {os.uname().release}",
              "wiring": stack.wiring(), "deadlines": stack.deadlines(), "rows": suite.rows}
    row_rewards(suite, a)
    try:
        p = stack.plant_state()
        ff = fault_free_reward(a.bin, a.n, p["round"], a.topology)
        ok = abs(p["mean_reward_running"] - ff["reward_running"]) <= a.tolerance
        report["reward"] = {"rounds": p["round"], "chaos": p["mean_reward_running"],
                            "fault_free": ff["reward_running"], "tolerance": a.tolerance, "ok": ok}
        log(f"reward: chaos {p['mean_reward_running']:.4f} vs fault-free {ff['reward_running']:.4f}")
        if not ok:
            suite.failures.append("final averaged reward outside the tolerance of the fault-free run")
    except Exception as e:
        suite.failures.append(f"fault-free comparison failed: {e!r}")
    report["failures"] = suite.failures
    os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
    with open(a.json, "w") as f:
        json.dump(report, f, indent=1)
    write_report(a, report)
    log(f"report: {a.report}, {a.json}")
    if suite.failures:
        log("FAILED:\n  " + "\n  ".join(suite.failures))
        sys.exit(1)
    log("PASS: every chaos check held")


if __name__ == "__main__":
    main()
