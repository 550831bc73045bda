#!/usr/bin/env bash
# Build the local base image sbip-base:bookworm from Debian packages alone, for machines
# that reach Debian's archive but no container registry:
#     bash docker/base-image.sh && SBIP_BASE_IMAGE=sbip-base:bookworm docker compose build
# Debian bookworm's python3 is CPython 3.11, as python:3.11-slim. Needs root, debootstrap
# (apt-get install debootstrap) and a running Docker engine. Cached: the image itself, and
# its root file system as a tarball in $SBIP_DOCKER_CACHE (default ~/.cache/sbip-docker)
# to re-import after the engine's storage was wiped. A second run does nothing.
set -euo pipefail
image=${SBIP_BASE_IMAGE:-sbip-base:bookworm}
suite=bookworm
mirror=${SBIP_DEBIAN_MIRROR:-http://deb.debian.org/debian}
# libgomp1: Pinocchio's wheel links the system OpenMP runtime.
packages=python3,python3-venv,libgomp1
cache=${SBIP_DOCKER_CACHE:-$HOME/.cache/sbip-docker}
tarball="$cache/base-$suite-${packages//,/-}.tar"

if [ "$(docker image inspect --format '{{index .Config.Labels "sbip.base.packages"}}' "$image" 2>/dev/null)" = "$packages" ]; then
  echo "base-image: $image is there"
  exit 0
fi
if [ ! -s "$tarball" ]; then
  command -v debootstrap >/dev/null || { echo "base-image: debootstrap missing (apt-get install debootstrap)" >&2; exit 1; }
  root=$(mktemp -d)
  trap 'rm -rf "$root"' EXIT
  echo "base-image: debootstrap $suite ($packages) from $mirror"
  debootstrap --variant=minbase --include="$packages" "$suite" "$root" "$mirror" > "$root.log" 2>&1 \
    || { tail -20 "$root.log" >&2; rm -f "$root.log"; exit 1; }
  rm -f "$root.log"
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/lib/apt/lists/* "$root"/tmp/*
  mkdir -p "$cache"
  tar -C "$root" -cf "$tarball.tmp" . && mv "$tarball.tmp" "$tarball"
fi
echo "base-image: importing $tarball as $image"
docker import \
  --change "LABEL sbip.base.packages=$packages" \
  --change "ENV LANG=C.UTF-8 PATH=/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin" \
  --change 'CMD ["python3"]' \
  "$tarball" "$image" > /dev/null
echo "base-image: $image ready"
