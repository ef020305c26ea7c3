#!/usr/bin/env python3
"""A curious agent against a running compose stack's HTTP: can agent i's container read
another role's /state or /metrics?

In a secure stack (deploy/up.sh N --secure) it must not: from inside the curious agent's
container (`docker exec ... /netmarl healthcheck --path P ADDR`, the one HTTP client the
image has) every other role's /state and /metrics, and the dashboard's API, page and
/metrics, answer 401, while the same servers' /healthz answers 200 from there (so the
refusal is the missing token, not the network); the container mounts its own key files
only (no reader token, no other role's key); and the host, with the run's reader token,
reads every one of them (what Prometheus does, deploy/prometheus/live.py --token-file).

With --expect open (a plain stack) the same reads from the same container must succeed:
the check that shows the secure assertions can fail.

Usage: deploy/chaos/secure_http.py [--project netmarl] [--n 4] [--agent 1]
           (--token-file deploy/generated/keys/http.token | --expect open) [--json FILE]
"""

import argparse
import json
import os
import subprocess
import sys
import urllib.error
import urllib.request

# What deploy/compose.py mounts for a role (compose.py's role_files, the same list as
# protocol::secure::Role::files).
sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from compose import role_files  # noqa: E402


def sh(*cmd):
    return subprocess.run(cmd, check=True, capture_output=True, text=True).stdout.strip()


def services(project):
    """service -> (container id, `ip:port` of its HTTP, inspect record)."""
    out = {}
    for c in sh("docker", "ps", "-q", "-f", f"label=com.docker.compose.project={project}").split():
        info = json.loads(sh("docker", "inspect", c))[0]
        name = info["Config"]["Labels"]["com.docker.compose.service"]
        nets = info["NetworkSettings"]["Networks"]
        ip = next(n["IPAddress"] for n in nets.values() if n.get("IPAddress"))
        cmd = info["Config"]["Cmd"] or []
        port = cmd[cmd.index("--http") + 1].rsplit(":", 1)[1] if "--http" in cmd else "8080"
        out[name] = (c, f"{ip}:{port}", info)
    return out


def from_inside(cid, addr, path):
    """GET `path` on `addr` from inside container `cid`: (ok, what it said)."""
    r = subprocess.run(["docker", "exec", cid, "/netmarl", "healthcheck", "--path", path, addr],
                       capture_output=True, text=True, timeout=20)
    return r.returncode == 0, (r.stderr or r.stdout).strip()


def from_host(addr, path, token):
    req = urllib.request.Request(f"http://{addr}{path}",
                                 headers={"Authorization": f"Bearer {token}"} if token else {})
    try:
        with urllib.request.urlopen(req, timeout=5) as r:
            return r.status, r.read()
    except urllib.error.HTTPError as e:
        return e.code, e.read()


def paths(service):
    if service == "dashboard":
        return ["/api/v1/agents", "/api/v1/run", "/", "/metrics"]
    return ["/state", "/metrics"]


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--project", default="netmarl")
    ap.add_argument("--n", type=int, default=4)
    ap.add_argument("--agent", type=int, default=1, help="the curious agent")
    how = ap.add_mutually_exclusive_group(required=True)
    how.add_argument("--token-file", help="the run's reader token: the stack is secure")
    how.add_argument("--expect", choices=["open"], help="open: a plain stack, reads must succeed")
    ap.add_argument("--json")
    a = ap.parse_args()
    secure = a.token_file is not None
    token = open(a.token_file).read().strip() if secure else None
    svc = services(a.project)
    curious = f"agent-{a.agent}"
    if curious not in svc or sum(s.startswith("agent-") for s in svc) != a.n:
        sys.exit(f"FAIL: expected {a.n} agent containers including {curious} in project {a.project}: {sorted(svc)}")
    cid = svc[curious][0]
    failures, report = [], {"curious": curious, "secure": secure, "reads": []}

    if secure:
        # Its mounts: its own key files and nothing else.
        mounted = sorted(m["Destination"] for m in svc[curious][2]["Mounts"]
                         if m["Destination"].startswith("/keys"))
        expected = sorted(f"/keys/{f}" for f in role_files(curious))
        report["mounted"] = mounted
        if mounted != expected:
            failures.append(f"{curious} mounts {mounted}, expected exactly {expected}")
        print(f"{curious}'s key files: {', '.join(m.rsplit('/', 1)[1] for m in mounted)}"
              f" ({'no reader token, no other role key' if mounted == expected else 'NOT its own only'})")

    for name, (_, addr, _) in sorted(svc.items()):
        if name == curious:
            continue
        ok, said = from_inside(cid, addr, "/healthz")
        if not ok:
            failures.append(f"{curious} cannot reach {name}'s /healthz at {addr}: {said}")
        for p in paths(name):
            ok, said = from_inside(cid, addr, p)
            refused = not ok and " 401 " in said
            row = {"from": curious, "to": name, "path": p, "read": ok, "said": said}
            if secure:
                status, body = from_host(addr, p, token)
                row["host_with_token"] = status
                if status != 200 or not body:
                    failures.append(f"the host with the reader token got {status} from {name} {p}")
                # A wrong token is refused like none.
                wrong, _ = from_host(addr, p, token[:-1] + ("x" if token[-1] != "x" else "y"))
                row["host_wrong_token"] = wrong
                if wrong != 401:
                    failures.append(f"{name} {p} answered {wrong} to a wrong token")
                if not refused:
                    failures.append(f"{curious} read {name} {p} ({said or 'answered 200'})")
            elif not ok:
                failures.append(f"plain stack: {curious} could not read {name} {p}: {said}")
            report["reads"].append(row)
            verdict = ("refused (401)" if refused else ("READ" if ok else said))
            extra = f"; host with token: {row['host_with_token']}, wrong token: {row['host_wrong_token']}" if secure else ""
            print(f"  {curious} -> {name:10} {p:15} {verdict}{extra}")

    report["failures"] = failures
    if a.json:
        with open(a.json, "w") as f:
            json.dump(report, f, indent=1)
    if failures:
        sys.exit("FAIL:\n  " + "\n  ".join(failures))
    reads = len(report["reads"])
    if secure:
        print(f"ok: {curious}'s container was refused all {reads} reads of the other roles' HTTP "
              f"(/healthz reachable), the reader token read all {reads}")
    else:
        print(f"ok: plain stack: {curious}'s container read all {reads} (no HTTP auth without --secure)")


if __name__ == "__main__":
    main()
