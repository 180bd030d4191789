#!/usr/bin/env bash
# `make observe`: runs Debian's Prometheus in the foreground on loopback, scraping the orchestrator (8700) and the
# three model servers (9711-9713) with docker/prometheus/prometheus.yml. Ctrl-C stops it.
# Env: PROMETHEUS_LISTEN (default 127.0.0.1:9090), TRISYSTEM_HOME (its data goes under .trisystem/prometheus there).
set -euo pipefail
cd "$(dirname "$0")/.."

if ! command -v prometheus >/dev/null 2>&1; then
  echo "observe: prometheus is not installed; run 'make setup' (it installs Debian's prometheus package)" >&2
  exit 1
fi
config=docker/prometheus/prometheus.yml
listen=${PROMETHEUS_LISTEN:-127.0.0.1:9090}
data="${TRISYSTEM_HOME:-$PWD}/.trisystem/prometheus"
mkdir -p "$data"
promtool check config "$config" >/dev/null
echo "observe: Prometheus on http://$listen (data in $data); start the stack with 'trisystem up'"
exec prometheus --config.file="$config" --web.listen-address="$listen" --storage.tsdb.path="$data" \
  --storage.tsdb.retention.time=7d
