#!/usr/bin/env bash
# Builds the local base image for docker/Dockerfile where no container registry can be reached (docs/architecture.md, "Deployment"):
# a Debian bookworm root file system made by mmdebstrap with python3.11 (+venv), the EGL/Mesa libraries the twin's
# renderer needs and the host's CA bundle (pip inside the build needs it: TLS is intercepted here), imported with
# `docker import`. Like Debian's own container images it carries a policy-rc.d that keeps package scripts from
# starting daemons during a build. Prints the image reference as its last line of standard output; logs go to standard error.
#
# Cached where it is safe: the tarball and the image are keyed by a hash of this script, the apt sources and the CA
# bundle, and rebuilt once older than TRISYSTEM_BASE_MAX_AGE_DAYS (default 7) so security updates arrive.
# Needs root, mmdebstrap, and a running daemon (DOCKER_HOST, e.g. from `scripts/dockerd.sh env`).
set -euo pipefail

DOCKER=${TRISYSTEM_DOCKER_CLI:-/usr/bin/docker}
CACHE_DIR=${TRISYSTEM_BASE_CACHE:-/var/cache/trisystem/base}
MAX_AGE_DAYS=${TRISYSTEM_BASE_MAX_AGE_DAYS:-7}
CA_BUNDLE=${TRISYSTEM_CA_BUNDLE:-/etc/ssl/certs/ca-certificates.crt}
SUITE=bookworm
# The host's own apt sources, so the base uses whatever mirror this machine is configured for.
if [ -n "${TRISYSTEM_APT_SOURCES:-}" ]; then
  SOURCES=$TRISYSTEM_APT_SOURCES
elif [ -s /etc/apt/sources.list.d/debian.sources ]; then
  SOURCES=/etc/apt/sources.list.d/debian.sources
else
  SOURCES=/etc/apt/sources.list
fi
PACKAGES=python3.11,python3.11-venv,ca-certificates,libegl1,libegl-mesa0,libgl1-mesa-dri,libgles2,libopengl0,libgl1

log() { echo "base-image.sh: $*" >&2; }

command -v mmdebstrap >/dev/null || { log "mmdebstrap not found (apt-get install --no-install-recommends mmdebstrap)"; exit 2; }
[ -s "$CA_BUNDLE" ] || { log "CA bundle $CA_BUNDLE missing"; exit 2; }
[ -s "$SOURCES" ] || { log "apt sources $SOURCES missing"; exit 2; }

key=$(cat "$0" "$SOURCES" "$CA_BUNDLE" | sha256sum | cut -c1-12)
image=trisystem-base:$SUITE-$key
tarball=$CACHE_DIR/$SUITE-$key.tar
max_age_s=$((MAX_AGE_DAYS * 86400))
now=$(date +%s)

if created=$("$DOCKER" image inspect --format '{{.Created}}' "$image" 2>/dev/null); then
  age=$((now - $(date -d "$created" +%s)))
  if [ "$age" -lt "$max_age_s" ]; then
    log "cached image $image ($((age / 3600)) h old)"
    echo "$image"
    exit 0
  fi
  log "image $image is older than $MAX_AGE_DAYS days; rebuilding"
  "$DOCKER" image rm "$image" >/dev/null
fi

if [ -s "$tarball" ] && [ $((now - $(stat -c %Y "$tarball"))) -lt "$max_age_s" ]; then
  log "cached root file system $tarball"
else
  mkdir -p "$CACHE_DIR"
  rm -f "$CACHE_DIR/$SUITE"-*.tar "$CACHE_DIR"/*.partial
  log "mmdebstrap $SUITE with $PACKAGES"
  start=$(date +%s)
  # Documentation and translations are dead weight in a service image. ($1 in a hook is mmdebstrap's, hence '...'.)
  # shellcheck disable=SC2016
  mmdebstrap --variant=minbase --include="$PACKAGES" \
    --dpkgopt='path-exclude=/usr/share/man/*' \
    --dpkgopt='path-exclude=/usr/share/doc/*' \
    --dpkgopt='path-include=/usr/share/doc/*/copyright' \
    --dpkgopt='path-exclude=/usr/share/locale/*' \
    --customize-hook="copy-in $CA_BUNDLE /etc/ssl/certs" \
    --customize-hook='printf "#!/bin/sh\nexit 101\n" >"$1/usr/sbin/policy-rc.d" && chmod 755 "$1/usr/sbin/policy-rc.d"' \
    --format=tar "$SUITE" "$tarball.partial" "$SOURCES" >&2
  mv "$tarball.partial" "$tarball"
  log "root file system built in $(($(date +%s) - start)) s ($(du -m "$tarball" | cut -f1) MB)"
fi

# Earlier bases (another key) are superseded; the layer cache of images built on them goes with them.
"$DOCKER" image ls --format '{{.Repository}}:{{.Tag}}' trisystem-base | grep -vx "$image" | xargs -r "$DOCKER" image rm >/dev/null || true
"$DOCKER" import \
  --change 'ENV LANG=C.UTF-8' \
  --change 'CMD ["python3.11"]' \
  --message "mmdebstrap $SUITE + $PACKAGES + host CA bundle" \
  "$tarball" "$image" >/dev/null
log "imported $image"
echo "$image"
