#!/usr/bin/env bash
# One-shot setup for a fresh Debian machine (run as root or with sudo available).
# Installs the offscreen-rendering system libraries, creates .venv, installs the
# pinned CPU torch first (so nothing pulls a multi-GB CUDA build) and then evta.
#   EXTRAS=dev,rl bash scripts/setup.sh     # choose extras (default: dev)
set -euo pipefail
cd "$(dirname "$0")/.."
EXTRAS="${EXTRAS:-dev}"
PY="${PYTHON:-python3}"

need_apt=0
for lib in libEGL.so.1 libOSMesa.so.8 libGL.so.1; do
  ldconfig -p | grep -q "$lib" || need_apt=1
done
if [ "$need_apt" = 1 ] && command -v apt-get >/dev/null; then
  SUDO=""; [ "$(id -u)" = 0 ] || SUDO="sudo"
  $SUDO apt-get update -qq
  DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq \
    libegl1 libegl-mesa0 libgl1-mesa-dri libgles2 libosmesa6 >/dev/null
fi

[ -x .venv/bin/python ] || "$PY" -m venv .venv
.venv/bin/python -m pip install -q --upgrade pip
# The CPU build of torch lies on this kind of machine's disk; a bare `torch` would
# download a CUDA build. Install it first so later requirements are already met.
.venv/bin/python -m pip install -q "torch==2.13.0"
.venv/bin/python -m pip install -q -e ".[${EXTRAS}]"
# The RLinf plug-in's tests run on RLinf's own reward-model and history classes. The rlinf wheel declares
# Ray, wandb, triton and more; those modules need only torch, numpy and omegaconf (in the extra): no deps.
case ",${EXTRAS}," in
  *,dev,*|*,rlinf,*) .venv/bin/python -m pip install -q --no-deps "rlinf==0.3.0" ;;
esac
echo "evta set up in .venv (extras: ${EXTRAS})"
