#!/usr/bin/env python3
"""A real Prometheus server against a running compose stack (deploy/up.sh N): every
role's series arrive, and killing one agent fires NetmarlAgentDown.

Starts the Debian `prometheus` binary on 127.0.0.1 with deploy/prometheus's
configuration and rules, the targets written from `docker inspect` of the compose
project (each container's address on its network and the port of its `--http`, labels
`role` and `agent`); waits until every target is up and every agent's series are in; shows that
with PromQL; then SIGKILLs one agent's container (restart policy off for the kill) and
measures the time from the kill until the alert is firing, which must be within its `for`
window plus two scrape intervals (by the intervals, at most one scrape interval + the 2 s
scrape timeout + one 1 s rule evaluation + `for` = 38 s). The agent is started again at the end.

With --token-file (a secure stack: deploy/up.sh N --secure), every scrape job carries
the run's HTTP reader token (`authorization: {credentials_file: ...}`), the only way to
read a secure role's /metrics.

Usage: deploy/prometheus/live.py [--project netmarl] [--n 8] [--agent 3] [--token-file F] [--json FILE]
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
import urllib.parse
import urllib.request

HERE = os.path.dirname(os.path.abspath(__file__))


def free_port():
    import socket
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


PORT = free_port()
# From prometheus.yml and rules.yml (checked below against the files).
SCRAPE_S, FOR_S = 5.0, 30.0


def sh(*cmd):
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip()


def containers(project):
    """service -> (container id, `address:port` of its /metrics: its IPv4 address on its
    first network and the port of its `--http` flag)."""
    ids = sh("docker", "ps", "-q", "-f", f"label=com.docker.compose.project={project}").split()
    out = {}
    for c in ids:
        info = json.loads(sh("docker", "inspect", c))[0]
        service = info["Config"]["Labels"]["com.docker.compose.service"]
        nets = info["NetworkSettings"]["Networks"]
        ip = next(n["IPAddress"] for n in nets.values() if n.get("IPAddress"))
        cmd = info["Config"]["Cmd"] or []
        port = cmd[cmd.index("--http") + 1].rsplit(":", 1)[1] if "--http" in cmd else "8080"
        out[service] = (c, f"{ip}:{port}")
    return out


def write_targets(dir_, services):
    jobs = {"netmarl-plant": [], "netmarl-agents": [], "netmarl-dashboard": [], "netmarl-routers": []}
    for service, (_, target) in sorted(services.items()):
        if service == "plant":
            jobs["netmarl-plant"].append({"targets": [target], "labels": {"role": "plant"}})
        elif service.startswith("agent-"):
            jobs["netmarl-agents"].append({"targets": [target],
                                           "labels": {"role": "agent", "agent": service.split("-", 1)[1]}})
        elif service == "dashboard":
            jobs["netmarl-dashboard"].append({"targets": [target], "labels": {"role": "dashboard"}})
        elif service.startswith("router"):
            jobs["netmarl-routers"].append({"targets": [target], "labels": {"role": "router"}})
    os.makedirs(f"{dir_}/targets", exist_ok=True)
    for job, entries in jobs.items():
        with open(f"{dir_}/targets/{job}.json", "w") as f:
            json.dump(entries, f)
    return jobs


def with_token(conf, token_file):
    """prometheus.yml with `authorization: {credentials_file: token_file}` in every job."""
    out = []
    for line in conf.splitlines():
        out.append(line)
        if line.startswith("  - job_name: "):
            out.append(f"    authorization: {{credentials_file: {token_file}}}")
    added = sum(line.startswith("    authorization: ") for line in out)
    assert added == conf.count("\n  - job_name: ") > 0, "one authorization per job"
    return "\n".join(out) + "\n"


def query(expr):
    url = f"http://127.0.0.1:{PORT}/api/v1/query?" + urllib.parse.urlencode({"query": expr})
    with urllib.request.urlopen(url, timeout=5) as r:
        body = json.load(r)
    if body.get("status") != "success":
        raise RuntimeError(f"{expr}: {body}")
    return body["data"]["result"]


def scalar(expr):
    r = query(expr)
    return float(r[0]["value"][1]) if r else 0.0


def wait_until(what, timeout, probe):
    deadline = time.time() + timeout
    last = None
    while time.time() < deadline:
        try:
            last = probe()
            if last:
                return last
        except (OSError, RuntimeError) as e:
            last = e
        time.sleep(0.2)
    sys.exit(f"FAIL: {what} within {timeout} s (last: {last})")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--project", default="netmarl")
    ap.add_argument("--n", type=int, default=8)
    ap.add_argument("--agent", type=int, default=3, help="the agent to kill")
    ap.add_argument("--token-file", help="the run's HTTP reader token (a secure stack's http.token)")
    ap.add_argument("--json")
    a = ap.parse_args()
    if not shutil.which("prometheus"):
        sys.exit("error: prometheus not found: apt-get install prometheus (scripts/setup.sh does, as root)")
    with open(f"{HERE}/prometheus.yml") as f:
        conf = f.read()
    with open(f"{HERE}/rules.yml") as f:
        rules = f.read()
    down_rule = rules[rules.index("alert: NetmarlAgentDown"):].split("- alert:")[0]
    assert f"scrape_interval: {int(SCRAPE_S)}s" in conf and f"for: {int(FOR_S)}s" in down_rule, \
        "live.py's SCRAPE_S / FOR_S no longer match prometheus.yml / rules.yml"
    services = containers(a.project)
    agents = sorted(s for s in services if s.startswith("agent-"))
    if len(agents) != a.n:
        sys.exit(f"FAIL: {len(agents)} agent containers in project {a.project}, expected {a.n}")
    tmp = tempfile.mkdtemp(prefix="netmarl-prometheus-")
    for name in ("prometheus.yml", "rules.yml"):
        shutil.copy(f"{HERE}/{name}", tmp)
    if a.token_file:
        # Every job presents the reader token as a bearer token (Prometheus reads the file
        # at each scrape, so a regenerated key set needs no reload).
        token = os.path.abspath(a.token_file)
        if not os.path.isfile(token):
            sys.exit(f"error: --token-file {token}: no such file")
        with open(f"{tmp}/prometheus.yml", "w") as f:
            f.write(with_token(conf, token))
    jobs = write_targets(tmp, services)
    server = subprocess.Popen(["prometheus", f"--config.file={tmp}/prometheus.yml",
                               f"--storage.tsdb.path={tmp}/data", f"--web.listen-address=127.0.0.1:{PORT}"],
                              stdout=subprocess.DEVNULL, stderr=open(f"{tmp}/prometheus.log", "w"),
                              start_new_session=True)
    victim = f"agent-{a.agent}"
    cid = services[victim][0]
    report = {"targets": {j: len(e) for j, e in jobs.items()}, "bearer_token": bool(a.token_file)}
    try:
        targets = sum(len(e) for e in jobs.values())
        wait_until(f"all {targets} targets up", 60, lambda: scalar("count(up == 1)") == targets)
        wait_until(f"series of all {a.n} agents", 60,
                   lambda: scalar('count(count by (agent) (netmarl_agent_rounds_total{job="netmarl-agents"}))') == a.n)
        wait_until("the recording rule counting every agent up", 30,
                   lambda: scalar("netmarl:agents_up:count") == a.n)
        rounds = query('netmarl_agent_rounds_total{job="netmarl-agents"}')
        report["agent_series"] = sorted(r["metric"]["agent"] for r in rounds)
        report["plant_round"] = scalar('netmarl_plant_round{job="netmarl-plant"}')
        report["run_rounds_per_second"] = scalar('netmarl_run_rounds_per_second{job="netmarl-dashboard"}')
        report["agents_up"] = scalar("netmarl:agents_up:count")
        print(f"ok: Prometheus scrapes every role: targets {report['targets']}, netmarl_agent_rounds_total "
              f"from agents {report['agent_series']}, plant round {report['plant_round']:.0f}, "
              f"{report['run_rounds_per_second']:.0f} rounds/s, netmarl:agents_up:count {report['agents_up']:.0f}")
        if scalar('count(ALERTS{alertstate="firing"})') != 0:
            sys.exit(f"FAIL: alerts firing before the kill: {query('ALERTS')}")
        sh("docker", "update", "--restart", "no", cid)
        sh("docker", "kill", cid)
        t0 = time.time()
        firing = f'ALERTS{{alertname="NetmarlAgentDown",alertstate="firing",agent="{a.agent}"}}'
        wait_until(f"NetmarlAgentDown firing for {victim}", FOR_S + 60, lambda: query(firing))
        took = time.time() - t0
        bound = FOR_S + 2 * SCRAPE_S
        report.update(killed=victim, fired_after_s=round(took, 1), bound_s=bound)
        others = query('ALERTS{alertname="NetmarlAgentDown",alertstate="firing"}')
        report["firing_for"] = sorted(r["metric"]["agent"] for r in others)
        if took > bound or report["firing_for"] != [str(a.agent)]:
            sys.exit(f"FAIL: NetmarlAgentDown for {report['firing_for']} after {took:.1f} s (bound {bound:.0f} s)")
        print(f"ok: {victim} killed: NetmarlAgentDown firing for agent {a.agent} only after {took:.1f} s "
              f"(bound: its for {FOR_S:.0f} s + 2 scrape intervals = {bound:.0f} s)")
    finally:
        subprocess.run(["docker", "start", cid], capture_output=True)
        subprocess.run(["docker", "update", "--restart", "unless-stopped", cid], capture_output=True)
        os.killpg(server.pid, signal.SIGTERM)
        try:
            server.wait(timeout=30)
        except subprocess.TimeoutExpired:
            os.killpg(server.pid, signal.SIGKILL)
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)


if __name__ == "__main__":
    main()
