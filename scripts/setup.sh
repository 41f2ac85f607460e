#!/usr/bin/env bash
# Idempotent set-up: Debian packages for headless GL, a virtual environment, torch==2.13.0 first
# (any other torch requirement would pull a multi-GB CUDA build), then baku (the distribution baku-policy)
# with its extras and the torch-free client (baku-policy-client). Re-running it is cheap: each step is
# skipped when already done.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${BAKU_VENV:-.venv}
PY=${PYTHON:-python3}
EXTRAS=${BAKU_EXTRAS:-metaworld,libero,lerobot,onnx,dmc,dev}
mkdir -p .cache/mesa  # Mesa's shader cache (the Makefile points MESA_SHADER_CACHE_DIR here)

need_apt=()
# gcc: baku.kernels compiles its fused CPU kernels on first use (PyTorch layers without it).
# g++: meshoptimizer (the lowpoly render setting, metaworld extra) is a C++ source package on PyPI.
# libgl1 libglib2.0-0: opencv-python (a dependency of the LIBERO simulator) loads libGL.so.1 and GLib.
for pkg in libegl1 libegl-mesa0 libgl1-mesa-dri libopengl0 libosmesa6 ffmpeg gcc g++ libc6-dev libgl1 libglib2.0-0; do
  dpkg -s "$pkg" >/dev/null 2>&1 || need_apt+=("$pkg")
done
if [ ${#need_apt[@]} -gt 0 ]; then
  echo "[setup] installing Debian packages: ${need_apt[*]}"
  SUDO=""; [ "$(id -u)" -ne 0 ] && SUDO="sudo"
  $SUDO apt-get update -qq && DEBIAN_FRONTEND=noninteractive $SUDO apt-get install -y -qq "${need_apt[@]}" >/dev/null
fi

[ -x "$VENV/bin/python" ] || { echo "[setup] creating $VENV"; $PY -m venv "$VENV"; }
PIP="$VENV/bin/python -m pip --disable-pip-version-check -q"
stamp="$VENV/.baku-setup"
# Build metadata left by the former distribution names (baku, baku-client): pip would list them as installed.
rm -rf src/baku.egg-info clients/python/baku_client.egg-info
want="$(cat pyproject.toml clients/python/pyproject.toml 2>/dev/null | sha256sum | cut -c1-16) $EXTRAS"
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ]; then
  echo "[setup] environment up to date ($VENV)"
  exit 0
fi
"$VENV/bin/python" -c "import torch, sys; sys.exit(torch.__version__.split('+')[0] != '2.13.0')" 2>/dev/null \
  || { echo "[setup] installing torch==2.13.0 (CPU build)"; $PIP install torch==2.13.0; }
# baku's distribution is baku-policy, its client's baku-policy-client. An environment made when they were
# named baku and baku-client drops those first: two distributions must not both own the baku package.
for old in baku baku-client; do
  if $PIP show "$old" >/dev/null 2>&1; then
    echo "[setup] removing the former distribution name $old"
    $PIP uninstall -y "$old" || echo "[setup] could not remove $old; remove it by hand if 'import baku' fails"
  fi
done
echo "[setup] installing baku-policy[$EXTRAS] and baku-policy-client"
# One command: baku-policy requires baku-policy-client, which pip takes from clients/python.
$PIP install -e clients/python -e ".[$EXTRAS]"
"$VENV/bin/python" -c "import torch; assert torch.__version__.startswith('2.13.0'), torch.__version__"
echo "$want" > "$stamp"
echo "[setup] done ($VENV)"
