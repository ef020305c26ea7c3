#!/usr/bin/env bash
# Removes the compose deployment: containers, network and volumes (checkpoints, history).
# Usage: deploy/down.sh [N] [--secure | --sites 2 | --plant python]
set -euo pipefail
cd "$(dirname "$0")"
N=8
SECURE=0
SITES=1
PLANT=rust
USAGE="usage: deploy/down.sh [N] [--secure | --sites 2 | --plant python]"
while [ $# -gt 0 ]; do
  case "$1" in
    --secure) SECURE=1 ;;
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
PROJECT="${NETMARL_PROJECT:-netmarl}"
mkdir -p generated
if [ "$PLANT" = python ]; then
  FILE="generated/docker-compose.python.n$N.yml"
  [ -f "$FILE" ] || ./compose.py --n "$N" --plant python --out "$FILE"
elif [ "$SITES" = 2 ]; then
  FILE="generated/docker-compose.sites2.n$N.yml"
  [ -f "$FILE" ] || ./compose.py --n "$N" --sites 2 --out "$FILE"
elif [ "$SECURE" = 1 ]; then
  FILE="generated/docker-compose.secure.n$N.yml"
  [ -f "$FILE" ] || ./compose.py --n "$N" --secure --out "$FILE"
else
  FILE="generated/docker-compose.n$N.yml"
  [ "$N" = 8 ] && FILE=docker-compose.yml
  [ "$N" = 20 ] && FILE=docker-compose.n20.yml
  [ -f "$FILE" ] || ./compose.py --n "$N" --out "$FILE"
fi
docker-compose -p "$PROJECT" -f "$FILE" down -v --remove-orphans
