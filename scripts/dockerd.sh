#!/usr/bin/env bash
# A private Docker daemon for the project's container builds and the compose end-to-end test (docs/architecture.md, "Deployment").
#
#   scripts/dockerd.sh start    start it (no-op when ours already runs), wait until it answers
#   scripts/dockerd.sh stop     stop it by its pid file, then unmount what it left under its exec-root
#   scripts/dockerd.sh status   exit 0 when ours answers
#   scripts/dockerd.sh env      print `export DOCKER_HOST=...` for eval
#
# It never touches a system daemon: its own --data-root (kept between runs, so the layer cache survives),
# --exec-root, --pidfile and unix socket; no bridge, no iptables, no masquerading — containers and builds use
# host networking only. Paths are overridable with TRISYSTEM_DOCKER_DATA and TRISYSTEM_DOCKER_RUN.
set -euo pipefail

DATA_ROOT=${TRISYSTEM_DOCKER_DATA:-/var/lib/trisystem-docker}
# Short on purpose: containerd's sockets live under the exec-root and unix socket paths are limited to 108 bytes.
RUN_DIR=${TRISYSTEM_DOCKER_RUN:-/run/trisystem-docker}
EXEC_ROOT=$RUN_DIR/exec
PIDFILE=$RUN_DIR/dockerd.pid
SOCKET=$RUN_DIR/docker.sock
LOG=$RUN_DIR/dockerd.log
# Debian's CLI: the first `docker` on PATH may be another build.
DOCKER=${TRISYSTEM_DOCKER_CLI:-/usr/bin/docker}
DOCKERD=${TRISYSTEM_DOCKERD:-/usr/sbin/dockerd}
START_TIMEOUT_S=${TRISYSTEM_DOCKER_START_TIMEOUT:-60}

answers() {
  DOCKER_HOST=unix://$SOCKET "$DOCKER" version --format '{{.Server.Version}}' >/dev/null 2>&1
}

our_pid() {
  # The pid in our pid file, if that process is alive.
  [ -s "$PIDFILE" ] || return 1
  local pid
  pid=$(cat "$PIDFILE")
  kill -0 "$pid" 2>/dev/null || return 1
  echo "$pid"
}

unmount_leftovers() {
  # Deepest first; lazy unmount only when a plain one is refused.
  local target
  while read -r target; do
    [ -n "$target" ] || continue
    umount "$target" 2>/dev/null || umount -l "$target" 2>/dev/null || echo "dockerd.sh: could not unmount $target" >&2
  done < <(awk -v a="$EXEC_ROOT" -v b="$DATA_ROOT" '$5 ~ "^"a || $5 ~ "^"b {print $5}' /proc/self/mountinfo | sort -r)
}

start() {
  if our_pid >/dev/null && answers; then
    echo "dockerd.sh: already running (pid $(cat "$PIDFILE")), socket $SOCKET"
    return 0
  fi
  [ -x "$DOCKERD" ] || { echo "dockerd.sh: $DOCKERD not found (install Debian's docker.io)" >&2; return 2; }
  mkdir -p "$DATA_ROOT" "$EXEC_ROOT"
  unmount_leftovers
  rm -f "$PIDFILE" "$SOCKET"
  # setsid: the daemon outlives this shell and does not get the terminal's signals.
  setsid "$DOCKERD" \
    --data-root "$DATA_ROOT" \
    --exec-root "$EXEC_ROOT" \
    --pidfile "$PIDFILE" \
    --host "unix://$SOCKET" \
    --bridge=none --iptables=false --ip-masq=false \
    --log-level warn \
    </dev/null >"$LOG" 2>&1 &
  local launcher=$! waited=0
  until answers; do
    if ! kill -0 "$launcher" 2>/dev/null; then
      echo "dockerd.sh: dockerd exited during start; last lines of $LOG:" >&2
      tail -n 20 "$LOG" >&2
      return 1
    fi
    if [ "$waited" -ge "$START_TIMEOUT_S" ]; then
      echo "dockerd.sh: dockerd did not answer within ${START_TIMEOUT_S}s; stopping it" >&2
      tail -n 20 "$LOG" >&2
      stop
      return 1
    fi
    sleep 1
    waited=$((waited + 1))
  done
  echo "dockerd.sh: started (pid $(cat "$PIDFILE")), socket $SOCKET, data-root $DATA_ROOT"
}

stop() {
  local pid waited=0
  if pid=$(our_pid); then
    kill -TERM "$pid"
    while kill -0 "$pid" 2>/dev/null; do
      if [ "$waited" -ge 30 ]; then
        echo "dockerd.sh: dockerd (pid $pid) ignored SIGTERM for 30s; killing it" >&2
        kill -KILL "$pid" 2>/dev/null || true
        break
      fi
      sleep 1
      waited=$((waited + 1))
    done
    echo "dockerd.sh: stopped (pid $pid)"
  else
    echo "dockerd.sh: not running"
  fi
  # The containerd that dockerd manages normally exits with it; after a SIGKILL it may not.
  local cpidfile=$EXEC_ROOT/containerd/containerd.pid
  if [ -s "$cpidfile" ] && kill -0 "$(cat "$cpidfile")" 2>/dev/null; then
    kill -TERM "$(cat "$cpidfile")" 2>/dev/null || true
    sleep 2
  fi
  unmount_leftovers
  rm -f "$PIDFILE" "$SOCKET"
}

case "${1:-}" in
  start) start ;;
  stop) stop ;;
  status) answers ;;
  env) echo "export DOCKER_HOST=unix://$SOCKET" ;;
  *) echo "usage: $0 start|stop|status|env" >&2; exit 2 ;;
esac
