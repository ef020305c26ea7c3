#!/usr/bin/env python3
"""Writes a docker-compose file (format 2.4, for docker-compose 1.29+) for N agents.

Services: `plant`, `agent-0` … `agent-(N-1)`, `dashboard`, on one bridge network with
static addresses (chaos rules cut by IP); with --sites 2, two site networks, a
`netmarl router` on each and a WAN network between the routers (`two_sites` below). The
plant and every agent listen on 7447. By default (--discovery gossip) every role dials the
plant only and finds the others by zenoh's gossip scouting, each pair dialed by one side
(--discovery multicast adds LAN multicast). --discovery off is the explicit wiring, one
dialer per edge: agent i dials the plant and every agent j > i, the dashboard dials
everybody (peers only see direct sessions); the secure stack and the Python plant keep
it (their default), as neither has been tried on discovery yet. Each service has a named
volume on /data (checkpoints, history), `init: true`, a restart policy and a healthcheck
through the binary itself, every 30 s: each check is a `docker exec` (runc starts a process
in the container), and at every 2 s across the 10 containers of N = 8 those bursts were the
main jitter of a plant on a 20 ms clock (tick p99 20.7-23.8 ms over 13 windows, ticks overrun; 20.1-20.4 ms
with checks every 60 s). Nothing here waits on the health status: `up.sh`, the chaos suite
and the tests read the services' HTTP. The dashboard is published on 127.0.0.1 only.

With --secure, every endpoint is QUIC and every service mounts, read-only on /keys, its
own files of the key set of `netmarl keys --mount /keys` (written next to the compose
file, in ./keys; `role_files` below) and starts with `--zenoh-config /keys/<role>.json5`:
mutual TLS, user/password and the run's default-deny ACL, and HTTP reads (`/state`,
`/metrics`, the dashboard) that need the run's reader token, which no container holds
(docs/SECURITY.md).

With --plant python, the `plant` service is the Python plant (examples/plant-python/plant.py,
image netmarl-plant-py:local from deploy/build-python-image.sh) at the same name, address
and endpoint, serving the run spec `netmarl spec` writes beside the compose file (plain
mode only). NETMARL_SUBNET (default 172.28.0) moves the single-site network, for a second
stack beside the default one.
"""

import argparse
import json
import os
import re
import subprocess
import sys

SUBNET = os.environ.get("NETMARL_SUBNET", "172.28.0")
if not re.fullmatch(r"\d{1,3}\.\d{1,3}\.\d{1,3}", SUBNET):
    sys.exit(f"error: NETMARL_SUBNET={SUBNET!r}: want the first three octets of a /24, e.g. 172.29.0")

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
# The Python plant has no HTTP: its healthcheck is a zenoh client on loopback asking the
# plant's spec queryable (what every agent asks first).
PY_HEALTH = (
    "import sys, zenoh; c = zenoh.Config(); c.insert_json5('mode', '\"client\"'); "
    "c.insert_json5('connect/endpoints', '[\"tcp/127.0.0.1:7447\"]'); "
    "c.insert_json5('scouting/multicast/enabled', 'false'); s = zenoh.open(c); "
    "ok = any(r.ok is not None for r in s.get('netmarl/{run}/spec', timeout=2.0)); "
    "s.close(); sys.exit(0 if ok else 1)")


def ip(service):
    if service == "plant":
        return f"{SUBNET}.10"
    if service == "dashboard":
        return f"{SUBNET}.5"
    return f"{SUBNET}.{20 + int(service.split('-')[1])}"


def role_files(role):
    """The files of the key set a role's container mounts, and nothing else (the same
    list as protocol::secure::Role::files): the CA certificate, the manifest, the HTTP
    reader token's digest, the role's own certificate, key and config, and its dictionary
    (the dashboard has none: nobody dials it). Never another role's key, never the reader
    token itself: a curious agent's container holds only what agent i needs."""
    files = ["ca.cert.pem", "keys.json", "http.sha256",
             f"{role}.cert.pem", f"{role}.key.pem", f"{role}.json5"]
    if role != "dashboard":
        files.append(f"{role}.dict")
    return files


def service(name, command, volume, extra="", secure=False, nets=None, image="netmarl:local",
            health=None, mounts=()):
    if secure:
        command = command + ["--zenoh-config", f"/keys/{name}.json5"]
    cmd = "\n".join(f"      - {c!r}" for c in command)
    nets = "".join(f"      {net}:\n        ipv4_address: {addr}\n"
                   for net, addr in (nets or {"netmarl": ip(name)}).items())
    keys = "".join(f"      - ./keys/{f}:/keys/{f}:ro\n" for f in role_files(name)) if secure else ""
    vol = f"    volumes:\n      - {volume}:/data\n" if volume else ""
    vol += "".join(f"      - {m}\n" for m in mounts)
    if volume and secure:
        vol = vol + keys
        keys = ""
    elif secure:
        keys = "    volumes:\n" + keys
    test = json.dumps(health or ["CMD", "/netmarl", "healthcheck", "127.0.0.1:8080"])
    return f"""  {name}:
    image: {image}
    init: true
    restart: unless-stopped
    stop_grace_period: 20s
    command:
{cmd}
{vol}{keys}    networks:
{nets}    healthcheck:
      test: {test}
      interval: 30s
      timeout: 3s
      retries: 3
      start_period: 10s
{extra}"""


# Two sites (--sites 2): a LAN per site and a WAN between the two routers only.
SITES = {"a": "172.28.1", "b": "172.28.2"}
WAN = "172.28.3"


def site_of(i, n):
    """Agents 0 .. ceil(n/2)-1 are at site a, the rest at site b."""
    return "a" if i < (n + 1) // 2 else "b"


def sites_ip(service, n):
    """The address of `service` on each network it joins (deploy/chaos/sites.py reads it)."""
    if service.startswith("router-"):
        x = service[-1]
        return {f"site-{x}": f"{SITES[x]}.2", "wan": f"{WAN}.{2 if x == 'a' else 3}"}
    if service == "plant":
        return {"site-a": f"{SITES['a']}.10"}
    if service == "dashboard":
        return {"site-a": f"{SITES['a']}.5"}
    i = int(service.split("-")[1])
    return {f"site-{site_of(i, n)}": f"{SITES[site_of(i, n)]}.{20 + i}"}


def two_sites(a):
    """Two sites bridged by two `netmarl router`s: every role dials its site's router only
    and finds its site's peers by gossip discovery; router-b dials router-a across the WAN,
    the one path between the sites. The plant and the dashboard are at site a."""
    n = a.n
    out = [f"# Generated by deploy/compose.py --n {n} --sites 2: edit the generator, not this file.",
           'version: "2.4"', "services:"]
    disc = ["--discovery", "gossip"]
    http = ["--http", "0.0.0.0:8080"]
    for x in SITES:
        cmd = ["router", "--listen", "tcp/0.0.0.0:7447", *http]
        if x == "b":
            cmd += ["--connect", "tcp/router-a:7447"]
        out.append(service(f"router-{x}", cmd, None, nets=sites_ip(f"router-{x}", n)))
    out.append(service("plant", [
        "plant", "--n", str(n), "--topology", a.topology,
        "--checkpoint-every", str(a.checkpoint_every),
        *(["--period-ms", str(a.period_ms)] if a.period_ms else []),
        "--listen", "tcp/0.0.0.0:7447", "--connect", "tcp/router-a:7447", *http,
        "--data-dir", "/data", "--start-timeout-ms", "60000", *disc],
        "plant-data", nets=sites_ip("plant", n)))
    for i in range(n):
        cmd = ["agent", "--id", str(i), "--listen", "tcp/0.0.0.0:7447",
               "--connect", f"tcp/router-{site_of(i, n)}:7447", *http, "--data-dir", "/data", *disc]
        out.append(service(f"agent-{i}", cmd, f"agent-{i}-data", nets=sites_ip(f"agent-{i}", n)))
    dash = ["dashboard", "--http", "0.0.0.0:18000", "--db", "/data/dashboard.sqlite",
            "--connect", "tcp/router-a:7447", *disc]
    extra = f"""    environment:
      - NETMARL_DASHBOARD_TOKEN=${{NETMARL_DASHBOARD_TOKEN:-}}
    ports:
      - "127.0.0.1:{a.port}:18000"
"""
    d = service("dashboard", dash, "dashboard-data", extra, nets=sites_ip("dashboard", n))
    out.append(d.replace('"127.0.0.1:8080"]', '"127.0.0.1:18000"]'))
    nets = [(f"site-{x}", sub) for x, sub in SITES.items()] + [("wan", WAN)]
    out.append("networks:\n" + "".join(
        f"  {name}:\n    driver: bridge\n    ipam:\n      config:\n        - subnet: {sub}.0/24\n"
        for name, sub in nets))
    vols = ["plant-data", "dashboard-data"] + [f"agent-{i}-data" for i in range(n)]
    out.append("volumes:\n" + "".join(f"  {v}:\n" for v in vols))
    return "\n".join(out)


def python_plant(a):
    """The `plant` service as the Python plant (--plant python): the run spec the Rust
    plant's flags above make (`netmarl spec` with the same --n, --topology,
    --checkpoint-every and --start-timeout-ms; plant.py has no such flags, it serves a
    spec file), written beside the compose file and mounted read-only; the plant's state
    file on its /data volume (saved every checkpoint_every rounds and on SIGTERM, resumed
    on a restart)."""
    if a.out == "-":
        sys.exit("error: --plant python writes the run spec beside the compose file: give --out FILE")
    binary = os.environ.get("NETMARL_BIN", os.path.join(ROOT, "target", "release", "netmarl"))
    name = f"plant-spec.n{a.n}.json"
    try:
        spec = subprocess.run(
            [binary, "spec", "--n", str(a.n), "--topology", a.topology,
             "--checkpoint-every", str(a.checkpoint_every), "--start-timeout-ms", "60000"],
            check=True, capture_output=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError) as e:
        sys.exit(f"error: `{binary} spec` failed ({e}): build it first (deploy/build-image.sh), or set NETMARL_BIN")
    sys.path.insert(0, os.path.join(ROOT, "examples", "plant-python"))
    import netmarl_wire  # the plant's codec (no dependency): the protocol version it speaks
    v = json.loads(spec)["v"]
    if v != netmarl_wire.PROTOCOL_VERSION:
        sys.exit(f"error: `netmarl spec` writes protocol version {v}, examples/plant-python "
                 f"speaks {netmarl_wire.PROTOCOL_VERSION}: the Python plant would refuse the spec")
    run = json.loads(spec)["run"]
    with open(os.path.join(os.path.dirname(os.path.abspath(a.out)), name), "w") as f:
        f.write(spec)
    cmd = ["python3", "/plant/plant.py", "--spec", "/spec.json", "--listen", "tcp/0.0.0.0:7447",
           "--state-file", "/data/plant-state.json"]
    return service("plant", cmd, "plant-data", image="netmarl-plant-py:local",
                   health=["CMD", "python3", "-c", PY_HEALTH.format(run=run)],
                   mounts=[f"./{name}:/spec.json:ro"])


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--n", type=int, default=8, help="agents (default 8)")
    ap.add_argument("--checkpoint-every", type=int, default=20)
    # `full`: the chaos suite makes the real graph random by dropping links (4/N).
    ap.add_argument("--topology", default="full")
    ap.add_argument("--port", type=int, default=18000, help="dashboard port on 127.0.0.1")
    ap.add_argument("--out", default="-", help="output file (default stdout)")
    ap.add_argument("--period-ms", type=int, default=0,
                    help="plant clock period (0: barrier rounds, the default)")
    ap.add_argument("--lossy-lane", choices=["on", "off"], default=None,
                    help="--lossy-lane of every role (default: the binary's, off)")
    ap.add_argument("--deadlines", choices=["adaptive", "loaded", "fixed"], default="adaptive",
                    help="the run spec's waits (netmarl plant --deadlines); loaded: a message late "
                         "within the clean floor is slow, not lost (the committed N = 20 file: "
                         "22 containers on two cores)")
    ap.add_argument("--discovery", choices=["off", "gossip", "multicast"], default=None,
                    help="gossip (the default; off with --secure or --plant python): every role "
                         "dials the plant only and finds the rest; multicast: gossip and LAN "
                         "multicast; off: explicit wiring, agent i dials the plant and every j > i")
    ap.add_argument("--secure", action="store_true",
                    help="QUIC endpoints and the key set in ./keys (netmarl keys --mount /keys)")
    ap.add_argument("--sites", type=int, choices=[1, 2], default=1,
                    help="2: two sites, one netmarl router each, linked by a WAN network (gossip discovery inside a site)")
    ap.add_argument("--plant", choices=["rust", "python"], default="rust",
                    help="python: the `plant` service is examples/plant-python/plant.py "
                         "(image netmarl-plant-py:local; plain mode only)")
    a = ap.parse_args()
    if not 2 <= a.n <= 200:
        sys.exit("error: --n must be between 2 and 200")
    default_discovery = "off" if a.secure or a.plant == "python" or a.sites == 2 else "gossip"
    if a.discovery is None:
        a.discovery = default_discovery
    if a.plant == "python" and (a.sites == 2 or a.secure or a.discovery != "off" or a.lossy_lane
                                or a.period_ms):
        sys.exit("error: --plant python is plain mode only: it takes none of --secure, --sites 2, "
                 "--discovery, --lossy-lane, --period-ms")
    if a.sites == 2:
        if a.secure or a.discovery != "off" or a.lossy_lane:  # gossip inside each site, always
            sys.exit("error: --sites 2 takes none of --secure, --discovery, --lossy-lane")
        text = two_sites(a)
        if a.out == "-":
            sys.stdout.write(text)
        else:
            with open(a.out, "w") as f:
                f.write(text)
        return
    t = "quic" if a.secure else "tcp"
    flag = ((" --secure" if a.secure else "") + (f" --period-ms {a.period_ms}" if a.period_ms else "")
            + (f" --lossy-lane {a.lossy_lane}" if a.lossy_lane else "")
            + (f" --deadlines {a.deadlines}" if a.deadlines != "adaptive" else "")
            + (f" --discovery {a.discovery}" if a.discovery != default_discovery else "")
            + (" --plant python" if a.plant == "python" else ""))
    disc = ["--discovery", a.discovery]
    lane = ["--lossy-lane", a.lossy_lane] if a.lossy_lane else []
    out = [f"# Generated by deploy/compose.py --n {a.n}{flag}: edit the generator, not this file.",
           'version: "2.4"', "services:"]
    out.append(python_plant(a) if a.plant == "python" else service("plant", [
        "plant", "--n", str(a.n), "--topology", a.topology,
        "--checkpoint-every", str(a.checkpoint_every),
        *(["--period-ms", str(a.period_ms)] if a.period_ms else []),
        *(["--deadlines", a.deadlines] if a.deadlines != "adaptive" else []),
        "--listen", f"{t}/0.0.0.0:7447", "--http", "0.0.0.0:8080", "--data-dir", "/data",
        "--start-timeout-ms", "60000", *lane, *disc], "plant-data", secure=a.secure))
    for i in range(a.n):
        cmd = ["agent", "--id", str(i), "--listen", f"{t}/0.0.0.0:7447",
               "--connect", f"{t}/plant:7447"]
        for j in range(i + 1, a.n) if a.discovery == "off" else []:
            cmd += ["--connect", f"{t}/agent-{j}:7447"]
        cmd += ["--http", "0.0.0.0:8080", "--data-dir", "/data", *lane, *disc]
        out.append(service(f"agent-{i}", cmd, f"agent-{i}-data", secure=a.secure))
    dash = ["dashboard", "--http", "0.0.0.0:18000", "--db", "/data/dashboard.sqlite"]
    for s in ["plant"] + ([f"agent-{i}" for i in range(a.n)] if a.discovery == "off" else []):
        dash += ["--connect", f"{t}/{s}:7447"]
    dash += lane + disc
    extra = f"""    environment:
      - NETMARL_DASHBOARD_TOKEN=${{NETMARL_DASHBOARD_TOKEN:-}}
    ports:
      - "127.0.0.1:{a.port}:18000"
"""
    d = service("dashboard", dash, "dashboard-data", extra, secure=a.secure)
    d = d.replace('"127.0.0.1:8080"]', '"127.0.0.1:18000"]')
    out.append(d)
    out.append("networks:\n  netmarl:\n    driver: bridge\n    ipam:\n      config:\n"
               f"        - subnet: {SUBNET}.0/24\n")
    out.append("volumes:\n" + "".join(f"  {v}:\n" for v in
               ["plant-data", "dashboard-data"] + [f"agent-{i}-data" for i in range(a.n)]))
    text = "\n".join(out)
    if a.out == "-":
        sys.stdout.write(text)
    else:
        with open(a.out, "w") as f:
            f.write(text)


if __name__ == "__main__":
    main()
