#!/usr/bin/env bash
# Make a Docker engine available to tests/test_compose.py, or say why not. Never fails:
# without an engine the compose system test is skipped, with the reason.
#
# Use (in .ci/run, before the tests):   eval "$(bash .ci/docker.sh)"
# It prints the environment for the tests on stdout (export lines) and logs on stderr:
#   SBIP_DOCKER=1                      an engine runs and the images can be built
#   SBIP_BASE_IMAGE=sbip-base:bookworm the local base image (no container registry here)
#   SBIP_PIP_NO_INDEX=1                builds install from docker/wheelhouse/ only
# Steps, each skipped when already done (seconds when cached): install Debian's docker.io
# and docker-compose if missing (root and apt only), start dockerd if none answers (host
# networking only: no bridge, no iptables), build the base image from Debian packages
# (docker/base-image.sh, cached), download the wheelhouse on the host
# (docker/wheelhouse.sh, cached). SBIP_DOCKER=0 in the environment turns it all off.
set -uo pipefail
cd "$(dirname "$0")/.." || exit 0

log() { echo "ci/docker: $*" >&2; }

install_engine() {
  local missing=()
  command -v dockerd >/dev/null 2>&1 || missing+=(docker.io)
  command -v docker >/dev/null 2>&1 || missing+=(docker.io)
  if ! command -v docker-compose >/dev/null 2>&1 && ! docker compose version >/dev/null 2>&1; then
    missing+=(docker-compose)
  fi
  command -v debootstrap >/dev/null 2>&1 || missing+=(debootstrap)
  [ ${#missing[@]} -eq 0 ] && return 0
  if [ "$(id -u)" != 0 ] || ! command -v apt-get >/dev/null 2>&1; then
    log "missing ${missing[*]} and no root apt-get to install them"
    return 1
  fi
  log "installing ${missing[*]} (apt)"
  export DEBIAN_FRONTEND=noninteractive
  timeout 300 apt-get update -qq >&2 || return 1
  # shellcheck disable=SC2046 # unique package names, one word each
  timeout 600 apt-get install -y -qq --no-install-recommends \
    $(printf '%s\n' "${missing[@]}" | sort -u) >/dev/null 2>&1 || return 1
}

engine_up() { timeout 20 docker info >/dev/null 2>&1; }

start_engine() {
  engine_up && return 0
  [ "$(id -u)" = 0 ] || { log "no engine answers and not root to start one"; return 1; }
  local logfile=/tmp/sbip-dockerd.log pidfile=/var/run/sbip-dockerd.pid
  for storage in "" "--storage-driver=vfs"; do
    log "starting dockerd ${storage:-(default storage driver)}; log in $logfile"
    # Containers use the host's network only: no bridge, NAT or iptables rules.
    # shellcheck disable=SC2086 # $storage is one word or none
    setsid dockerd --pidfile "$pidfile" --bridge=none --iptables=false --ip6tables=false \
      --ip-forward=false --ip-masq=false $storage >"$logfile" 2>&1 </dev/null &
    for _ in $(seq 60); do
      engine_up && return 0
      sleep 0.5
    done
    tail -5 "$logfile" >&2
    # Stop the one this script started (its pid file) before trying another way.
    if [ -s "$pidfile" ]; then
      kill "$(cat "$pidfile")" 2>/dev/null
      sleep 3
    fi
  done
  return 1
}

main() {
  if [ "${SBIP_DOCKER:-}" = 0 ]; then
    log "SBIP_DOCKER=0: not starting Docker"
    return 1
  fi
  install_engine || { log "cannot install Docker"; return 1; }
  start_engine || { log "no Docker engine could be started"; return 1; }
  # The wheelhouse pins the versions of .venv: set it up first (scripts/test.sh would).
  bash scripts/setup.sh >&2 || log "setup.sh failed (the tests will say why)"
  timeout 900 bash docker/base-image.sh >&2 || { log "base image failed"; return 1; }
  timeout 900 bash docker/wheelhouse.sh >&2 || { log "wheelhouse failed"; return 1; }
  # Images of earlier builds that no tag names any more.
  docker image prune -f >/dev/null 2>&1 || true
  return 0
}

start=$(date +%s)
if main; then
  log "Docker ready in $(($(date +%s) - start)) s: the compose system test runs"
  echo "export SBIP_DOCKER=1 SBIP_BASE_IMAGE=sbip-base:bookworm SBIP_PIP_NO_INDEX=1"
else
  log "Docker unavailable: the compose system test will be skipped"
  echo "export SBIP_DOCKER=0"
fi
exit 0
