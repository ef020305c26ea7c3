#!/usr/bin/env bash
# Removes the compose deployment: containers, network and volumes (checkpoints, history).
# Usage: deploy/down.sh [N] [--secure | --sites 2]
set -euo pipefail
cd "$(dirname "$0")"
N=8
SECURE=0
SITES=1
while [ $# -gt 0 ]; do
  case "$1" in
    --secure) SECURE=1 ;;
    --sites)
      [ $# -ge 2 ] && { [ "$2" = 1 ] || [ "$2" = 2 ]; } || { echo "usage: deploy/down.sh [N] [--secure | --sites 2]" >&2; exit 2; }
      SITES="$2"; shift ;;
    ''|*[!0-9]*) echo "usage: deploy/down.sh [N] [--secure | --sites 2]" >&2; exit 2 ;;
    *) N="$1" ;;
  esac
  shift
done
PROJECT="${NETMARL_PROJECT:-netmarl}"
mkdir -p generated
if [ "$SITES" = 2 ]; then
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
