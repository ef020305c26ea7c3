#!/usr/bin/env bash
# Brings the compose deployment up: builds netmarl:local (deploy/build-image.sh),
# writes the compose file for N agents (default 8) and a dashboard token, starts the
# stack and waits until the dashboard reports every agent alive and the run advancing.
# Usage: deploy/up.sh [N] [--secure] [--period-ms P] [--lossy-lane on|off] [--discovery gossip|multicast|off] [--sites 2] [--plant python]
# (deploy/down.sh [N] [--secure | --sites 2 | --plant python] removes it, volumes included).
# --plant python: the plant service is the Python plant (examples/plant-python, image
# netmarl-plant-py:local from deploy/build-python-image.sh); plain mode only.
# --period-ms P: the plant ticks every P ms (clock mode). --lossy-lane: every role's
# `--lossy-lane` (default: the binary's, off). --secure: a fresh key set (netmarl keys) in
# generated/keys, QUIC endpoints, every service on its role's config (mutual TLS,
# user/password, default-deny ACL, HTTP reads behind the reader token
# generated/keys/http.token, each container mounting only its own files). --sites 2: two sites (a docker network each), one
# `netmarl router` per site and a WAN network between the routers only; every role dials
# its site's router and finds its site's peers by gossip (plant and dashboard at site a).
# --discovery: how the roles find each other; gossip (the default): every role dials the
# plant only and learns the others from it; multicast: gossip and LAN multicast; off: the
# explicit wiring (agent i dials the plant and every j > i). The secure stack and the
# Python plant default to off.
set -euo pipefail
cd "$(dirname "$0")"
N=8
SECURE=0
PERIOD=0
LANE=""
DISC=""
SITES=1
PLANT=rust
USAGE="usage: deploy/up.sh [N] [--secure] [--period-ms P] [--lossy-lane on|off] [--discovery gossip|multicast|off] [--sites 2] [--plant python]"
while [ $# -gt 0 ]; do
  case "$1" in
    --secure) SECURE=1 ;;
    --period-ms)
      [ $# -ge 2 ] && [ -n "$2" ] && [ -z "${2//[0-9]/}" ] || { echo "$USAGE" >&2; exit 2; }
      PERIOD="$2"; shift ;;
    --lossy-lane)
      [ $# -ge 2 ] && { [ "$2" = on ] || [ "$2" = off ]; } || { echo "$USAGE" >&2; exit 2; }
      LANE="$2"; shift ;;
    --discovery)
      [ $# -ge 2 ] && { [ "$2" = gossip ] || [ "$2" = multicast ] || [ "$2" = off ]; } || { echo "$USAGE" >&2; exit 2; }
      DISC="$2"; shift ;;
    --sites)
      [ $# -ge 2 ] && { [ "$2" = 1 ] || [ "$2" = 2 ]; } || { echo "$USAGE" >&2; exit 2; }
      SITES="$2"; shift ;;
    --plant)
      [ $# -ge 2 ] && { [ "$2" = rust ] || [ "$2" = python ]; } || { echo "$USAGE" >&2; exit 2; }
      PLANT="$2"; shift ;;
    ''|*[!0-9]*) echo "$USAGE" >&2; exit 2 ;;
    *) N="$1" ;;
  esac
  shift
done
if [ "$PLANT" = python ]; then
  { [ "$SECURE" = 0 ] && [ "$SITES" = 1 ] && { [ -z "$DISC" ] || [ "$DISC" = off ]; } && [ -z "$LANE" ] && [ "$PERIOD" = 0 ]; } \
    || { echo "error: --plant python is plain mode only: it takes none of --secure, --sites 2, --discovery, --lossy-lane, --period-ms" >&2; exit 2; }
fi
PROJECT="${NETMARL_PROJECT:-netmarl}"
PORT="${NETMARL_DASHBOARD_PORT:-18000}"
command -v docker >/dev/null || { echo "error: docker not found" >&2; exit 1; }
command -v docker-compose >/dev/null || { echo "error: docker-compose not found (apt-get install docker-compose)" >&2; exit 1; }
./build-image.sh
[ "$PLANT" = python ] && ./build-python-image.sh
mkdir -p generated
FILE="generated/docker-compose.n$N.yml"
LANE_ARGS=()
[ -n "$LANE" ] && LANE_ARGS=(--lossy-lane "$LANE")
if [ "$PLANT" = python ]; then
  FILE="generated/docker-compose.python.n$N.yml"
  ./compose.py --n "$N" --port "$PORT" --plant python --out "$FILE"
elif [ "$SITES" = 2 ]; then
  { [ "$SECURE" = 0 ] && [ -z "$DISC" ] && [ -z "$LANE" ]; } || { echo "error: --sites 2 takes none of --secure, --discovery, --lossy-lane" >&2; exit 2; }
  FILE="generated/docker-compose.sites2.n$N.yml"
  ./compose.py --n "$N" --port "$PORT" --sites 2 --period-ms "$PERIOD" --out "$FILE"
elif [ "$SECURE" = 1 ]; then
  FILE="generated/docker-compose.secure.n$N.yml"
  ./compose.py --n "$N" --port "$PORT" --secure --discovery "${DISC:-off}" "${LANE_ARGS[@]}" --out "$FILE"
  # Fresh credentials for every deployment; the CA key is never written.
  ../target/release/netmarl keys --agents "$N" \
    --out generated/keys --mount /keys --force
else
  DISC="${DISC:-gossip}"
  # The committed files: compose.py's defaults for N = 8, and for N = 20 with
  # --deadlines loaded (22 containers on two cores: delays spread, a late message within
  # the clean floor is slow, not lost; ARCHITECTURE.md, "Deadlines that follow the network").
  COMMITTED=""
  if [ "$DISC" = gossip ] && [ "$PERIOD" = 0 ] && [ -z "$LANE" ] && [ "$PORT" = 18000 ]; then
    case "$N" in
      8) COMMITTED=docker-compose.yml ;;
      20) COMMITTED=docker-compose.n20.yml ;;
    esac
  fi
  if [ -n "$COMMITTED" ]; then
    FILE="$COMMITTED"
  else
    # gossip/multicast: every role dials the plant only and finds the rest; off: explicit.
    FILE="generated/docker-compose.$DISC.clock$PERIOD.lane${LANE:-default}.n$N.yml"
    ./compose.py --n "$N" --port "$PORT" --discovery "$DISC" --period-ms "$PERIOD" "${LANE_ARGS[@]}" --out "$FILE"
  fi
fi
# A fresh token per deployment, readable only by its owner.
umask 077
if [ ! -s generated/dashboard.token ]; then
  head -c 16 /dev/urandom | od -An -tx1 | tr -d ' \n' > generated/dashboard.token
fi
printf 'NETMARL_DASHBOARD_TOKEN=%s\n' "$(cat generated/dashboard.token)" > generated/env
echo "up: $FILE (project $PROJECT, N = $N$([ "$SECURE" = 1 ] && echo ', secure')$([ "$PERIOD" != 0 ] && echo ", clock $PERIOD ms")$([ "$SITES" = 2 ] && echo ', two sites')$([ -n "$DISC" ] && [ "$SITES" = 1 ] && echo ", discovery $DISC")$([ "$PLANT" = python ] && echo ', Python plant'))"
T0="$(date +%s.%N)"
docker-compose -p "$PROJECT" -f "$FILE" --env-file generated/env up -d --remove-orphans
echo "up: waiting for the dashboard to see $N agents alive and the run advancing"
# Secure: the dashboard's reads need the run's HTTP reader token (generated/keys/http.token).
READER=""
[ "$SECURE" = 1 ] && READER="$(pwd)/generated/keys/http.token"
python3 - "$PORT" "$N" "$PROJECT" "$READER" "$T0" <<'PY'
import json, subprocess, sys, time, urllib.request
port, n, project, reader = sys.argv[1], int(sys.argv[2]), sys.argv[3], sys.argv[4]
t0 = float(sys.argv[5])
headers = {"Authorization": "Bearer " + open(reader).read().strip()} if reader else {}
def get(path):
    req = urllib.request.Request(f"http://127.0.0.1:{port}/api/v1/{path}", headers=headers)
    return json.load(urllib.request.urlopen(req, timeout=2))
start = time.time()
deadline, first, restarted = start + 180, None, set()
while time.time() < deadline:
    try:
        r = get("run")
        rows = get("agents")
        # Healthy: every agent alive and learning, and the run advancing.
        idle = [a["id"] for a in rows if not a["steps"]]
        if r["agents_alive"] == n and r["round"] and len(rows) == n and not idle:
            if first is None:
                first = r["round"]
            elif r["round"] > first:
                print(f"up: round {r['round']}, {r['rounds_per_second']:.0f} rounds/s, "
                      f"{r['agents_alive']}/{n} agents alive and learning, "
                      f"{time.time() - t0:.1f} s after docker-compose up")
                sys.exit(0)
        elif r["round"] and r["round"] > 500 and time.time() - start > 20:
            # Rare (measured: 1 of 10 fresh starts): zenoh leaves one agent's UDP link to
            # the plant open but unread, so the agent is alive and hears its neighbours
            # but never gets a Step while the run goes on without it. A restart of that
            # agent clears it; say so, once per agent.
            for i in idle:
                if i not in restarted:
                    restarted.add(i)
                    print(f"up: agent {i} is alive but has not learned after {r['round']} rounds: restarting it", file=sys.stderr)
                    subprocess.run(["docker", "restart", f"{project}_agent-{i}_1"], check=False,
                                   capture_output=True)
    except Exception:
        pass
    time.sleep(1)
sys.exit("error: the stack did not become healthy within 180 s (docker-compose logs)")
PY
echo "dashboard: http://127.0.0.1:$PORT/   token (pause/resume): deploy/generated/dashboard.token"
if [ "$SECURE" = 1 ]; then
  echo "secure: every HTTP read (/state, /metrics, the dashboard) needs the reader token deploy/generated/keys/http.token"
  echo "  (Authorization: Bearer <token>; a browser asks: any user, the token as password); no container holds it"
fi
