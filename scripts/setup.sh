#!/usr/bin/env bash
# Installs every Debian 12 package pprl needs (build, tests, benchmarks, fixtures, examples). Idempotent.
# Usage: scripts/setup.sh [--no-examples] [--no-torch]
set -euo pipefail
want_examples=1
want_torch=1
for arg in "$@"; do
  case "$arg" in
    --no-examples) want_examples=0 ;;
    --no-torch) want_torch=0 ;;
    *) echo "setup.sh: unknown option '$arg'" >&2; exit 2 ;;
  esac
done
pkgs=(build-essential cmake ninja-build pkg-config
      libeigen3-dev xtl-dev libxsimd-dev libboost-dev doctest-dev libbenchmark-dev libnanoflann-dev)
if [ "$want_examples" = 1 ]; then
  pkgs+=(libdart-dev libdart-collision-bullet-dev libdart-utils-urdf-dev libdart-utils-dev libdart-external-ikfast-dev)
fi
if [ "$want_torch" = 1 ]; then
  pkgs+=(python3-torch python3-numpy)
fi
missing=()
for p in "${pkgs[@]}"; do
  dpkg-query -W -f='${Status}' "$p" 2>/dev/null | grep -q "install ok installed" || missing+=("$p")
done
if [ "${#missing[@]}" -eq 0 ]; then
  echo "setup.sh: all ${#pkgs[@]} packages already installed"
  exit 0
fi
SUDO=""
[ "$(id -u)" = 0 ] || SUDO="sudo"
export DEBIAN_FRONTEND=noninteractive
$SUDO apt-get update
$SUDO apt-get install -y --no-install-recommends "${missing[@]}"
