#!/usr/bin/env bash
# Make the project-local environment from nothing: .venv with a CPU torch where no GPU
# exists, the pinned stack, and a Vulkan device for SAPIEN (tools/setup_vulkan.sh).
# Idempotent: a second run with unchanged inputs returns in about a second.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${TOPIC_RL_VENV:-.venv}
TORCH_VERSION=${TOPIC_RL_TORCH_VERSION:-2.13.0}
stamp="$VENV/.topic_rl_setup"
want=$(cat pyproject.toml tools/setup.sh tools/setup_vulkan.sh | sha256sum | cut -c1-16)

if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$VENV/bin/python" ]; then
  echo "setup: up to date ($VENV)"
  exit 0
fi

[ -x "$VENV/bin/python" ] || "$PY" -m venv "$VENV"
pip() { "$VENV/bin/python" -m pip --disable-pip-version-check "$@"; }

# 1. torch first. Where no NVIDIA driver answers, a CPU build: set TOPIC_RL_TORCH_INDEX to a
#    CPU wheel index if your pip would otherwise resolve a CUDA build.
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  extra=()
  if [ -n "${TOPIC_RL_TORCH_INDEX:-}" ]; then extra=(--index-url "$TOPIC_RL_TORCH_INDEX"); fi
  pip install "torch==$TORCH_VERSION" "${extra[@]}"
fi
# 2. Hold the installed torch so no later resolution replaces it.
installed_torch=$("$VENV/bin/python" -c "import torch; print(torch.__version__.split('+')[0])")
mkdir -p "$VENV/etc"
echo "torch==$installed_torch" > "$VENV/etc/topic_rl_constraints.txt"
# 3. The package and its pinned stack (pyproject.toml), with the dev tools.
pip install -c "$VENV/etc/topic_rl_constraints.txt" -e ".[dev]"
pip check || { echo "setup: pip check failed" >&2; exit 1; }

# 4. Vulkan for SAPIEN (no-op where a working device exists).
bash tools/setup_vulkan.sh "$VENV/bin/python"

echo "$want" > "$stamp"
echo "setup: done ($VENV)"
