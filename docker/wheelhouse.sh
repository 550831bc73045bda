#!/usr/bin/env bash
# Download every wheel the images need into docker/wheelhouse/, on the host.
#
# For machines whose containers cannot reach PyPI (no route, or an HTTPS proxy whose CA
# only the host trusts): the host's pip downloads, the image build installs offline:
#     bash docker/wheelhouse.sh && SBIP_PIP_NO_INDEX=1 docker compose build
# Wheels are for CPython 3.11 on glibc Linux (python:3.11-slim, Debian bookworm), this
# machine's architecture. Versions are pinned to the repository's .venv when it exists,
# so the containers run what the native tests ran. Idempotent: a second run with the same
# requirements does nothing; wheels are kept in $SBIP_DOCKER_CACHE (~/.cache/sbip-docker).
set -euo pipefail
cd "$(dirname "$0")/.."
out=docker/wheelhouse
PY=${PYTHON:-}
if [ -z "$PY" ]; then
  if [ -x .venv/bin/python ]; then PY=.venv/bin/python; else PY=python3; fi
fi
arch=$(uname -m)
work=$(mktemp -d)
trap 'rm -rf "$work"' EXIT
"$PY" docker/deps.py . wheelhouse > "$work/requirements.txt"
"$PY" docker/deps.py . build > "$work/build-requirements.txt"
: > "$work/constraints.txt"
if [ -x .venv/bin/python ]; then
  .venv/bin/python -m pip freeze --exclude-editable 2>/dev/null | grep '==' > "$work/constraints.txt" || true
fi
# glibc 2.36 (bookworm): every manylinux tag up to it, plus the legacy aliases.
platforms=()
for minor in $(seq 36 -1 5); do platforms+=(--platform "manylinux_2_${minor}_${arch}"); done
platforms+=(--platform "manylinux2014_${arch}" --platform "manylinux2010_${arch}" --platform "manylinux1_${arch}")
stamp=$(cd "$work" && sha1sum requirements.txt build-requirements.txt constraints.txt | sha1sum | cut -d' ' -f1)-$arch
if [ -f "$out/.stamp" ] && [ "$(cat "$out/.stamp")" = "$stamp" ]; then
  echo "wheelhouse: up to date ($(find "$out" -name '*.whl' | wc -l) wheels in $out)"
  exit 0
fi
# One copy per requirement set on this machine, shared by every clone of the repository
# (identical files keep the image build's cache valid across clones).
cache=${SBIP_DOCKER_CACHE:-$HOME/.cache/sbip-docker}
cached="$cache/wheelhouse-$stamp"
if [ ! -f "$cached/.stamp" ]; then
  echo "wheelhouse: downloading into $cached"
  # The services' dependencies, then the build backends in build/: the image build
  # copies them separately, so that a new hatchling release leaves the dependency
  # layers cached.
  for spec in requirements:wheels build-requirements:wheels/build; do
    "$PY" -m pip download -q -d "$work/${spec#*:}" --only-binary=:all: \
      --python-version 3.11 --implementation cp --abi cp311 "${platforms[@]}" \
      -r "$work/${spec%%:*}.txt" -c "$work/constraints.txt" 2> "$work/pip.err" \
      || { cat "$work/pip.err" >&2; exit 1; }
    grep -v "^WARNING: Location" "$work/pip.err" >&2 || true  # this machine's empty mirrors
  done
  echo "$stamp" > "$work/wheels/.stamp"
  mkdir -p "$cache"
  rm -rf "$cached"
  mv "$work/wheels" "$cached"
  # Keep the two newest sets.
  ls -dt "$cache"/wheelhouse-* 2>/dev/null | tail -n +3 | xargs -r rm -rf
fi
rm -rf "$out"
mkdir -p "$(dirname "$out")"
cp -al "$cached" "$out" 2>/dev/null || cp -a "$cached" "$out"
echo "wheelhouse: $(find "$out" -name '*.whl' | wc -l) wheels, $(du -sh "$out" | cut -f1) in $out"
