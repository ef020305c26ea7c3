#!/usr/bin/env bash
# Removes the compose deployment: containers, network and volumes (checkpoints, history).
# Usage: deploy/down.sh [N]
set -euo pipefail
cd "$(dirname "$0")"
N="${1:-8}"
PROJECT="${NETMARL_PROJECT:-netmarl}"
FILE="generated/docker-compose.n$N.yml"
[ "$N" = 8 ] && FILE=docker-compose.yml
[ "$N" = 20 ] && FILE=docker-compose.n20.yml
[ -f "$FILE" ] || ./compose.py --n "$N" --out "$FILE"
docker-compose -p "$PROJECT" -f "$FILE" down -v --remove-orphans
