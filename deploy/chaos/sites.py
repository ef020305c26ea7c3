#!/usr/bin/env python3
"""netmarl two-site chaos: faults on the path between two sites.

Runs against `deploy/up.sh N --sites 2`: site a (the plant, the dashboard, agents
0 .. ceil(N/2)-1, router-a) and site b (the other agents, router-b) on networks of their
own, the routers joined by a WAN network. Checks, in order:

- healthy: every agent alive and learning, every cross-site gossip edge delivering
  (counted per edge), router-b holding a session with router-a;
- site-partition: the WAN cut (iptables in router-b's namespace, both directions) and
  healed: detection (the plant's liveliness loses site b), site a runs on and learns,
  site b cannot step (the plant is at site a), then reconnection and consensus back;
- router-kill: router-b's container killed (SIGKILL) and, after the hold, started
  again: the same measurements;
- readdress: an agent of site b stopped, moved to a new address on its network and
  started again with no configuration change: found again and learning.

Writes a JSON report (chaos.py --with-sites renders it in docs/CHAOS-REPORT.md) and
exits non-zero when a check fails. Run as root (nsenter, iptables).
"""

import argparse
import json
import os
import sys
import time

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import chaos  # noqa: E402
from chaos import get_json, log, median_dis, recovery, rounds_per_s, sh  # noqa: E402

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from compose import SITES, WAN, site_of, sites_ip  # noqa: E402

CHAIN = "NETMARL_SITES"


class SitesStack(chaos.Stack):
    """chaos.py's stack (containers, namespaces, iptables) at the two-site addresses."""

    def __init__(self, project, n, port):
        super().__init__(project, n, port)
        self.addr = {i: list(sites_ip(f"agent-{i}", n).values())[0] for i in range(n)}
        self.plant_ip = sites_ip("plant", n)["site-a"]

    def site(self, x):
        return [i for i in range(self.n) if site_of(i, self.n) == x]

    def agent_state(self, i):
        return get_json(f"http://{self.addr[i]}:8080/state")

    def plant_state(self):
        return get_json(f"http://{self.plant_ip}:8080/state")

    def router_state(self, x):
        return get_json(f"http://{sites_ip(f'router-{x}', self.n)[f'site-{x}']}:8080/state")

    def cut_wan(self):
        """Drops everything between the two routers' WAN addresses, in router-b."""
        peer = sites_ip("router-a", self.n)["wan"]
        for hook, flag in (("INPUT", "-s"), ("OUTPUT", "-d")):
            chain = f"{CHAIN}_{hook}"
            try:
                self.iptables("router-b", "-N", chain)
            except RuntimeError:
                pass  # exists from an earlier cut
            try:
                self.iptables("router-b", "-C", hook, "-j", chain)
            except RuntimeError:
                self.iptables("router-b", "-I", hook, "-j", chain)
            self.iptables("router-b", "-A", chain, flag, peer, "-j", "DROP")

    def heal(self):
        for hook in ("INPUT", "OUTPUT"):
            try:
                self.iptables("router-b", "-F", f"{CHAIN}_{hook}")
            except RuntimeError:
                pass


def alive(stack):
    try:
        return sorted(stack.plant_state()["alive"])
    except Exception:
        return None


def steps(stack, ids, tries=5):
    """Learning steps per agent; None for an agent that did not answer `tries` reads."""
    out = {}
    for i in ids:
        out[i] = None
        for _ in range(tries):
            try:
                out[i] = stack.agent_state(i)["steps"]
                break
            except Exception:
                time.sleep(0.1)
    return out


def wait_until(cond, since, timeout, every=0.05):
    """Seconds from `since` until `cond()` holds, or None after `timeout` seconds."""
    while time.time() - since < timeout:
        if cond():
            return time.time() - since
        time.sleep(every)
    return None


def deltas(s0, s1):
    """Per-agent increase, None where either reading is missing."""
    return {i: (s1[i] - s0[i] if s0[i] is not None and s1[i] is not None else None) for i in s0}


class Suite(chaos.Suite):
    """chaos.py's suite (check, scenario, phase, sampler) with the two-site scenarios."""

    def __init__(self, stack, hold):
        super().__init__(stack, hold, cycles=0, checkpoint_every=0)

    def wait_healthy(self, timeout=90):
        t = time.time()
        every = list(range(self.stack.n))
        while time.time() - t < timeout:
            s0 = steps(self.stack, every)
            if alive(self.stack) == every and None not in s0.values():
                time.sleep(1.0)
                s1 = steps(self.stack, every)
                if all(s1[i] is not None and s1[i] > s0[i] for i in every):
                    return time.time() - t
            time.sleep(0.5)
        raise RuntimeError("the two-site deployment did not become healthy")

    # ---- scenarios ----

    def healthy(self, row):
        a, b = self.stack.site("a"), self.stack.site("b")
        before = {i: self.stack.agent_state(i)["edges"] for i in range(self.stack.n)}
        base = self.phase(self.hold)
        after = {i: self.stack.agent_state(i)["edges"] for i in range(self.stack.n)}
        self.plateau = median_dis(base)
        cross = {}
        for i in range(self.stack.n):
            other = set(b if i in a else a)
            for j, e in after[i].items():
                if int(j) in other:
                    cross[f"{j}->{i}"] = e["delivered"] - before[i].get(j, {}).get("delivered", 0)
        row["rounds_per_s"] = {"before": round(rounds_per_s(base), 1)}
        row["disagreement_plateau"] = self.plateau
        row["cross_site_delivered"] = cross
        rounds = max(0, (base[-1]["plant"] or {}).get("round", 0) - (base[0]["plant"] or {}).get("round", 0)) if base else 0
        row["rounds"] = rounds
        self.check(row, "rounds advance", row["rounds_per_s"]["before"] > 0, f"{row['rounds_per_s']['before']} rounds/s")
        low = min(cross.values()) if cross else 0
        self.check(row, f"every cross-site edge delivers ({len(cross)} directed edges)",
                   cross and low > 0,
                   f"least {low} gossip messages in {rounds} rounds; per edge: {cross}")
        rb = self.stack.router_state("b")
        kinds = sorted(s["whatami"] for s in rb["sessions"].values())
        self.check(row, "router-b holds a session with router-a", "router" in kinds, f"router-b sessions: {kinds}")

    def _site_b_lost(self, row, inject, restore, label):
        a, b = self.stack.site("a"), self.stack.site("b")
        every = list(range(self.stack.n))
        base = self.phase(self.hold / 2)
        plateau = median_dis(base) or self.plateau
        t0 = time.time()
        inject()
        log(f"  {label}")
        detected = wait_until(lambda: alive(self.stack) == a, t0, 15)
        s_a0, s_b0 = steps(self.stack, a), steps(self.stack, b)
        during = self.phase(self.hold)
        s_a1, s_b1 = steps(self.stack, a), steps(self.stack, b)
        t_heal = time.time()
        restore()
        log("  restored")
        back = wait_until(lambda: alive(self.stack) == every, t_heal, 30)
        s_b2 = steps(self.stack, b)
        learning = wait_until(lambda: all(d is not None and d > 0 for d in deltas(s_b2, steps(self.stack, b)).values()),
                              t_heal, 40, every=0.1)
        rec_rounds, rec_s = recovery(self.sampler, t_heal, plateau)
        row["detection_s"] = detected and round(detected, 2)
        row["reconnect_s"] = back and round(back, 2)
        row["site_b_learning_again_s"] = learning and round(learning, 2)
        row["rounds_per_s"] = {"before": round(rounds_per_s(base), 1), "during": round(rounds_per_s(during), 1)}
        row["site_a_steps_during"] = deltas(s_a0, s_a1)
        row["site_b_steps_during"] = deltas(s_b0, s_b1)
        row["disagreement_plateau"] = plateau
        row["disagreement_peak"] = max((s["disagreement"] or 0) for s in during) if during else None
        row["recovery_rounds"], row["recovery_s"] = rec_rounds, rec_s and round(rec_s, 1)
        self.check(row, "site b lost by the plant's liveliness", detected is not None, f"{row['detection_s']} s")
        da, db = row["site_a_steps_during"].values(), row["site_b_steps_during"].values()
        read = None not in da
        self.check(row, "site a keeps learning", read and min(da) > 0,
                   f"least {min(da) if read else 'no reading'} steps per site-a agent in {self.hold} s; "
                   f"{row['rounds_per_s']['during']} rounds/s")
        read = None not in db
        # A site-b agent finishes the round it was in at the cut; nothing more without a plant.
        self.check(row, "site b stands still (no path to the plant)", read and max(db) <= 1,
                   f"most {max(db) if read else 'no reading'} steps per site-b agent")
        self.check(row, "site b back in the plant's liveliness", back is not None, f"{row['reconnect_s']} s after the heal")
        self.check(row, "site b learning again", learning is not None, f"{row['site_b_learning_again_s']} s after the heal")
        self.check(row, "disagreement back within 1.5x plateau", rec_rounds is not None,
                   f"{rec_rounds} rounds ({row['recovery_s']} s) after the heal")

    def site_partition(self, row):
        self._site_b_lost(row, self.stack.cut_wan, self.stack.heal, "WAN cut: router-b <-/-> router-a")

    def router_kill(self, row):
        # `docker kill` (SIGKILL to the container's init, which takes the router with it):
        # no graceful close, and docker's restart policy leaves a killed container down, so
        # the outage lasts the hold; `docker start` brings it back with its command line.
        c = self.stack.container("router-b")
        self._site_b_lost(row, lambda: sh("docker", "kill", "-s", "KILL", c),
                          lambda: sh("docker", "start", c), "router-b killed (docker kill -s KILL)")

    def _move(self, x, new):
        """Stops agent x, gives it address `new` on its site's network, starts it again
        (same command line) and waits until the run has it back: seconds, or None."""
        c = self.stack.container(f"agent-{x}")
        nets = sh("docker", "inspect", "-f", "{{range $k, $v := .NetworkSettings.Networks}}{{$k}} {{end}}", c).split()
        net = next((n for n in nets if n.endswith("site-b")), f"{self.stack.project}_site-b")
        before = steps(self.stack, [x])[x] or 0
        t0 = time.time()
        sh("docker", "stop", "-t", "20", c)
        sh("docker", "network", "disconnect", net, c, check=False)
        sh("docker", "network", "connect", "--ip", new, net, c)
        sh("docker", "start", c)
        self.stack.addr[x] = new

        def back():
            try:
                st = self.stack.agent_state(x)
            except Exception:
                return False
            return alive(self.stack) == list(range(self.stack.n)) and st["steps"] > before \
                and len(set(st["peers_alive"]) | {x}) == self.stack.n

        return wait_until(back, t0, 60, every=0.2)

    def readdress(self, row):
        x = self.stack.site("b")[-1]
        old = self.stack.addr[x]
        host = 20 + self.stack.n + x  # above every agent's compose address
        if host > 254:
            raise RuntimeError(f"no free address above the agents' for N = {self.stack.n}")
        new = f"{SITES['b']}.{host}"
        row["agent"], row["old_address"], row["new_address"] = x, old, new
        try:
            found = self._move(x, new)
            row["found_again_s"] = found and round(found, 1)
            self.check(row, f"agent {x} moved {old} -> {new} found again and learning",
                       found is not None, f"{row['found_again_s']} s from the stop (graceful stop, restore included)")
        finally:
            # Always back to its compose address: a later run (or scenario) expects it there.
            back = self._move(x, old)
        row["moved_back_s"] = back and round(back, 1)
        self.check(row, f"agent {x} moved back to {old} found again", back is not None, f"{row['moved_back_s']} s")

    def run(self, only):
        self.sampler.start()
        plan = [("healthy", self.healthy), ("site-partition", self.site_partition),
                ("router-kill", self.router_kill), ("readdress", self.readdress)]
        for name, fn in plan:
            if name == "healthy" or not only or name in only:
                self.scenario(name, fn)
        self.sampler.stop.set()


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--project", default=os.environ.get("NETMARL_PROJECT", "netmarl"))
    ap.add_argument("--n", type=int, default=0, help="agents (default: what the plant's /state says)")
    ap.add_argument("--dashboard-port", type=int, default=int(os.environ.get("NETMARL_DASHBOARD_PORT", "18000")))
    ap.add_argument("--hold", type=float, default=6.0, help="seconds each fault is held")
    ap.add_argument("--only", default="", help="comma-separated scenarios (healthy always runs)")
    ap.add_argument("--json", default="target/ci-chaos/chaos-sites.json")
    a = ap.parse_args()
    if os.geteuid() != 0:
        sys.exit("error: run as root (nsenter + iptables in the containers' namespaces)")
    if not a.n:
        try:
            a.n = get_json(f"http://{sites_ip('plant', 0)['site-a']}:8080/state")["n"]
        except Exception as e:
            sys.exit(f"error: cannot read N from the plant ({e!r}); is `deploy/up.sh N --sites 2` up? (or pass --n)")
    stack = SitesStack(a.project, a.n, a.dashboard_port)
    suite = Suite(stack, a.hold)
    suite.run(set(filter(None, a.only.split(","))))
    try:
        run = get_json(f"http://127.0.0.1:{a.dashboard_port}/api/v1/run", timeout=3)
        dash = {"agents_alive": run.get("agents_alive"), "round": run.get("round")}
    except Exception as e:
        dash = {"error": repr(e)}
    report = {"date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime()), "n": a.n,
              "sites": {"a": stack.site("a"), "b": stack.site("b")}, "wan": f"{WAN}.0/24",
              "hold_s": a.hold, "machine": f"{os.cpu_count()} cores, {os.uname().release}",
              "dashboard": dash, "rows": suite.rows, "failures": suite.failures}
    if dash.get("agents_alive") != a.n:
        suite.failures.append(f"dashboard at the end: {dash}")
    os.makedirs(os.path.dirname(os.path.abspath(a.json)), exist_ok=True)
    with open(a.json, "w") as f:
        json.dump(report, f, indent=1)
    log(f"report: {a.json}")
    if suite.failures:
        log("FAILED:\n  " + "\n  ".join(suite.failures))
        sys.exit(1)
    log("PASS: every two-site check held")


if __name__ == "__main__":
    main()
