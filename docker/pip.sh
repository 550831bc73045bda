#!/bin/sh
# pip in the image's venv (/opt/sbip), with the wheelhouse copied into the build
# (docker/wheelhouse/, made on the host by docker/wheelhouse.sh) as a source and, unless
# SBIP_PIP_NO_INDEX=1, the package index too. Usage: pip.sh install|wheel [pip args].
set -eu
command=$1
shift
index=""
if [ "${SBIP_PIP_NO_INDEX:-0}" = "1" ]; then
  index="--no-index"
fi
# shellcheck disable=SC2086 # $index is one word or none
exec /opt/sbip/bin/python -m pip "$command" --no-cache-dir --disable-pip-version-check \
  $index --find-links /build/wheelhouse "$@"
