#!/usr/bin/env bash
# Installs the Debian 12 packages pprl needs (build, tests, benchmarks; optional extras below). Idempotent.
# Usage: scripts/setup.sh [--with-torch] [--with-dart]
#   --with-torch  also Debian's python3-torch, to regenerate test fixtures and time the PyTorch peer
#   --with-dart   also DART 6.12, for the simulated-robot examples
set -euo pipefail
want_examples=0
want_torch=0
for arg in "$@"; do
  case "$arg" in
    --with-dart) want_examples=1 ;;
    --with-torch) want_torch=1 ;;
    *) echo "setup.sh: unknown option '$arg'" >&2; exit 2 ;;
  esac
done
pkgs=(build-essential cmake ninja-build pkg-config
      libeigen3-dev xtl-dev libxsimd-dev libboost-dev doctest-dev libbenchmark-dev libnanoflann-dev
      libdnnl-dev ocl-icd-opencl-dev  # oneDNN, the optional GEMM backend (PPRL_WITH_ONEDNN), which the tests also
      # run on; its CMake config requires OpenCL (Debian builds it with the OpenCL GPU runtime), only Recommended
      clang libclang-rt-14-dev  # clang++ with libFuzzer and its sanitizers, for scripts/fuzz.sh
      libopenmpi-dev openmpi-bin)  # MPI, the optional data-parallel layer (PPRL_WITH_MPI), which the tests run
      # on loopback with mpirun
if [ "$want_examples" = 1 ]; then
  pkgs+=(libdart-dev libdart-collision-bullet-dev libdart-utils-urdf-dev libdart-utils-dev libdart-external-ikfast-dev
         libpng-dev libcli11-dev  # PNG pictures of clouds (examples/dart/pictures.hpp), command lines
         libembree-dev dart-doc)  # the cameras' triangle-mesh back end; dart-doc has the URDF robots' files
fi
if [ "$want_torch" = 1 ]; then
  pkgs+=(python3-torch python3-numpy libopenblas0-pthread)  # OpenBLAS, else torch falls back to reference BLAS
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
