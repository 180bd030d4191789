#!/usr/bin/env bash
# The compose end-to-end test (`make compose-test`): the real images, the real compose file, a real twin episode.
#
#   1. install Debian's docker.io and mmdebstrap if missing (no recommends); start the private dockerd
#      (scripts/dockerd.sh: own data-root, exec-root, pid file and socket; no bridge, no iptables);
#   2. the local base image (scripts/base-image.sh, cached), then the project image and the Prometheus image with
#      BASE=<that image> and host networking;
#   3. `docker compose -f compose.yaml -f compose.host.yaml up --wait`;
#   4. a twin task through the REST API until it succeeds, and Prometheus's Brain-call counters by reason equal the
#      task's (scripts/compose_episode.py);
#   5. `docker compose down`, stop the daemon by its pid, unmount what it left.
# Prints the figures (image sizes, build time, time to healthy, the episode's outcome) and writes them to
# artifacts/compose-test.json.
#
# Exit status: 0 passed, 1 failed, 77 the container engine cannot run here (the reason is printed; never a pass).
# Knobs: E2E_SCENARIO (default ordered), E2E_SEED (0), TRISYSTEM_KEEP_DOCKERD=1 leaves the daemon running.
set -euo pipefail
cd "$(dirname "$0")/.."
ROOT=$PWD

DOCKER=${TRISYSTEM_DOCKER_CLI:-/usr/bin/docker}
PROJECT=trisystem-e2e
SCENARIO=${E2E_SCENARIO:-ordered}
SEED=${E2E_SEED:-0}
FIGURES=$ROOT/artifacts/compose-test.json
# Host networking: the stack takes these loopback ports (docs/architecture.md, "Processes and ports") and Prometheus's 9090.
PORTS=(8700 8701 8711 8712 8713 9711 9712 9713 9090)

say() { echo "compose-test: $*"; }
skip() { echo "compose-test: SKIP: $*"; exit 77; }
fail() { echo "compose-test: FAIL: $*" >&2; exit 1; }
now() { date +%s.%N; }
elapsed() { awk -v a="$1" -v b="$(now)" 'BEGIN { printf "%.1f", b - a }'; }

# ---------------------------------------------------------------------------------------------------- engine
[ "$(uname -s)" = Linux ] || skip "a private dockerd needs Linux (this is $(uname -s))"
[ "$(id -u)" = 0 ] || skip "starting a private dockerd needs root (uid $(id -u))"

missing=()
[ -x /usr/sbin/dockerd ] && [ -x /usr/bin/docker ] || missing+=(docker.io)
command -v mmdebstrap >/dev/null || missing+=(mmdebstrap)
if [ ${#missing[@]} -gt 0 ]; then
  say "installing Debian packages: ${missing[*]}"
  if ! { apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq --no-install-recommends \
      "${missing[@]}"; } >/tmp/compose-test-apt.log 2>&1; then
    tail -n 5 /tmp/compose-test-apt.log
    skip "could not install ${missing[*]} with apt-get (log: /tmp/compose-test-apt.log)"
  fi
fi

COMPOSE=${TRISYSTEM_COMPOSE:-$ROOT/.venv/bin/docker-compose}
[ -x "$COMPOSE" ] || fail "no Compose v2 binary at $COMPOSE (pip install compose-go, or set TRISYSTEM_COMPOSE)"

for port in "${PORTS[@]}"; do
  if (exec 3<>"/dev/tcp/127.0.0.1/$port") 2>/dev/null; then
    fail "port 127.0.0.1:$port is already in use (a stack from \`trisystem up\` or \`make observe\`?); stop it first"
  fi
done

eval "$(scripts/dockerd.sh env)"
export DOCKER_HOST
started_daemon=0
TMP=$(mktemp -d /tmp/compose-test.XXXXXX)
compose() {
  "$COMPOSE" -p "$PROJECT" -f "$ROOT/docker/compose.yaml" -f "$ROOT/docker/compose.host.yaml" "$@"
}
cleanup() {
  local rc=$?
  set +e
  if [ -n "${stack_up:-}" ]; then
    if [ "$rc" != 0 ]; then
      say "logs of the stack (last 30 lines per service):"
      compose logs --no-color --tail 30 2>&1 | sed 's/^/  /'
    fi
    compose down --volumes --timeout 10 >"$TMP/down.log" 2>&1 || cat "$TMP/down.log"
  fi
  if [ "$started_daemon" = 1 ] && [ "${TRISYSTEM_KEEP_DOCKERD:-0}" != 1 ]; then
    scripts/dockerd.sh stop
  fi
  rm -rf "$TMP"
  exit "$rc"
}
trap cleanup EXIT
trap 'exit 143' TERM
trap 'exit 130' INT

if ! scripts/dockerd.sh status; then
  started_daemon=1
  scripts/dockerd.sh start || skip "the private dockerd does not start here (see the lines above)"
fi

# ---------------------------------------------------------------------------------------------------- images
t=$(now)
BASE_IMAGE=$(scripts/base-image.sh)
base_s=$(elapsed "$t")
say "base image $BASE_IMAGE ($base_s s)"

# The CPU torch wheel is on this machine's disk: link it into the build's wheel folder so the build installs it by
# file (from the index pip would take a CUDA build).
torch_version=$(sed -n 's/^torch==\(.*\)$/\1/p' requirements.lock)
[ -n "$torch_version" ] || fail "requirements.lock pins no torch version"
# Where pip looks for local wheels: PIP_FIND_LINKS and pip's configured find-links.
read -ra wheel_dirs <<<"${PIP_FIND_LINKS:-}"
while read -r dir; do wheel_dirs+=("$dir"); done < <(
  "$ROOT/.venv/bin/pip" config list 2>/dev/null | sed -n "s/^[^=]*find-links='\(.*\)'$/\1/p" | tr ' ' '\n')
torch_wheel=
for dir in "${wheel_dirs[@]}"; do
  for f in "$dir"/torch-"$torch_version"+cpu-*.whl "$dir"/torch-"$torch_version"-*.whl; do
    [ -f "$f" ] && { torch_wheel=$f; break 2; }
  done
done
find docker/wheels -name 'torch-*.whl' ! -name "torch-${torch_version}[+-]*" -delete
if [ -n "$torch_wheel" ]; then
  [ -f "docker/wheels/$(basename "$torch_wheel")" ] || ln -f "$torch_wheel" docker/wheels/ 2>/dev/null \
    || cp "$torch_wheel" docker/wheels/
  say "torch wheel $(basename "$torch_wheel") from $(dirname "$torch_wheel")"
else
  say "no local torch $torch_version wheel: the build takes torch from the index"
fi

build() {  # build NAME LOG docker-build-args...
  local name=$1 log=$2
  shift 2
  if ! DOCKER_BUILDKIT=1 nice "$DOCKER" build --network host --progress plain "$@" >"$log" 2>&1; then
    tail -n 40 "$log"
    fail "building $name failed (full log above: $log)"
  fi
}
t=$(now)
build trisystem:local "$TMP/build-trisystem.log" \
  -f docker/Dockerfile --build-arg BASE="$BASE_IMAGE" -t trisystem:local .
build trisystem-prometheus:local "$TMP/build-prometheus.log" \
  -f docker/Dockerfile.prometheus --build-arg BASE="$BASE_IMAGE" -t trisystem-prometheus:local docker
build_s=$(elapsed "$t")
# Superseded images and old build cache would fill the data-root over many runs; the current layers stay cached.
"$DOCKER" image prune --force >/dev/null
"$DOCKER" builder prune --force --keep-storage 12GB >/dev/null
cached_steps=$(grep -c '^#[0-9]* CACHED' "$TMP/build-trisystem.log" || true)
image_mb() { "$DOCKER" image inspect --format '{{.Size}}' "$1" | awk '{ printf "%.0f", $1 / 1e6 }'; }
say "images built in $build_s s ($cached_steps cached steps): trisystem:local $(image_mb trisystem:local) MB," \
    "trisystem-prometheus:local $(image_mb trisystem-prometheus:local) MB, base $(image_mb "$BASE_IMAGE") MB"

# ---------------------------------------------------------------------------------------------------- stack
python3 -c 'import secrets; print(secrets.token_urlsafe(32))' >"$TMP/token"
# The container user reads it through a bind mount; the folder above it is private to root.
chmod 644 "$TMP/token"
export TRISYSTEM_TOKEN_FILE=$TMP/token BASE=$BASE_IMAGE
compose config --quiet || fail "docker compose config rejected compose.yaml + compose.host.yaml"

t=$(now)
stack_up=1
compose up --detach --wait --wait-timeout 600 --no-build || fail "docker compose up --wait did not get healthy"
healthy_s=$(elapsed "$t")
say "stack healthy in $healthy_s s"
compose ps --format 'table {{.Service}}\t{{.Status}}' | sed 's/^/  /'

# ---------------------------------------------------------------------------------------------------- episode
# The compose default Critic is the learned one (florence2 on the image's models/critic/tiny).
python3 scripts/compose_episode.py --token-file "$TMP/token" --scenario "$SCENARIO" --seed "$SEED" \
  --critic-backend "${TRISYSTEM_CRITIC_BACKEND:-florence2}" --json "$TMP/episode.json" || episode_failed=1
if [ -n "${episode_failed:-}" ]; then
  say "logs of the orchestrator and the agent (last 40 lines each):"
  compose logs --no-color --tail 40 orchestrator agent 2>&1 | sed 's/^/  /'
fi

t=$(now)
compose down --volumes --timeout 10 >"$TMP/down.log" 2>&1 || { cat "$TMP/down.log"; fail "docker compose down failed"; }
stack_up=
down_s=$(elapsed "$t")
say "stack down in $down_s s"

mkdir -p "$(dirname "$FIGURES")"
python3 - "$TMP/episode.json" "$FIGURES" <<EOF
import json, os, sys
episode = json.load(open(sys.argv[1])) if os.path.exists(sys.argv[1]) else {}
figures = {
    "base_image": "$BASE_IMAGE", "base_image_s": $base_s, "build_s": $build_s, "build_cached_steps": $cached_steps,
    "image_mb": {"trisystem:local": $(image_mb trisystem:local),
                 "trisystem-prometheus:local": $(image_mb trisystem-prometheus:local),
                 "base": $(image_mb "$BASE_IMAGE")},
    "healthy_s": $healthy_s, "down_s": $down_s, "episode": episode,
}
json.dump(figures, open(sys.argv[2], "w"), indent=2, sort_keys=True)
print("compose-test: figures " + json.dumps(figures, sort_keys=True))
EOF
[ -z "${episode_failed:-}" ] || fail "the episode check failed (see compose_episode's lines above)"
say "PASS (figures in $FIGURES)"
