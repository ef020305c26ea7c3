#!/usr/bin/env bash
# Removes the compose deployment: containers, network and volumes (checkpoints, history).
# Usage: deploy/down.sh [N] [--secure]
set -euo pipefail
cd "$(dirname "$0")"
N=8
SECURE=0
for arg in "$@"; do
  case "$arg" in
    --secure) SECURE=1 ;;
    ''|*[!0-9]*) echo "usage: deploy/down.sh [N] [--secure]" >&2; exit 2 ;;
    *) N="$arg" ;;
  esac
done
PROJECT="${NETMARL_PROJECT:-netmarl}"
mkdir -p generated
if [ "$SECURE" = 1 ]; then
  FILE="generated/docker-compose.secure.n$N.yml"
  [ -f "$FILE" ] || ./compose.py --n "$N" --secure --out "$FILE"
else
  FILE="generated/docker-compose.n$N.yml"
  [ "$N" = 8 ] && FILE=docker-compose.yml
  [ "$N" = 20 ] && FILE=docker-compose.n20.yml
  [ -f "$FILE" ] || ./compose.py --n "$N" --out "$FILE"
fi
docker-compose -p "$PROJECT" -f "$FILE" down -v --remove-orphans
