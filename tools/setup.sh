#!/usr/bin/env bash
# Make the project-local environment from nothing: .venv with a CPU torch where no GPU
# exists, the pinned stack, and a Vulkan device for SAPIEN (tools/setup_vulkan.sh).
# Idempotent: a second run with unchanged inputs returns in about a second. pip's own
# output goes to $VENV/setup.log (its end printed when a step fails), one line per step to
# the terminal.
set -euo pipefail
cd "$(dirname "$0")/.."
PY=${PYTHON:-python3}
VENV=${TOPIC_RL_VENV:-.venv}
TORCH_VERSION=${TOPIC_RL_TORCH_VERSION:-2.13.0}
stamp="$VENV/.topic_rl_setup"
log="$VENV/setup.log"
want=$(cat pyproject.toml tools/setup.sh tools/setup_vulkan.sh | sha256sum | cut -c1-16)

vulkan_ok() {  # what setup_vulkan.sh settled on is still in place
  case "$(cat .vendor/vulkan/mode 2>/dev/null)" in
    system) return 0 ;;
    lavapipe) [ -f .vendor/vulkan/icd.json ] ;;
    *) return 1 ;;
  esac
}
if [ -f "$stamp" ] && [ "$(cat "$stamp")" = "$want" ] && [ -x "$VENV/bin/python" ] && vulkan_ok; then
  echo "setup: up to date ($VENV)"
  exit 0
fi

# run a step with its output in the log; on failure show the log's end and where it is
logged() {
  if ! "$@" >>"$log" 2>&1; then
    tail -n 40 "$log" >&2
    echo "setup: '$*' failed; its full output: $log" >&2
    exit 1
  fi
}

if [ ! -x "$VENV/bin/python" ]; then
  if ! "$PY" -m venv "$VENV" 2>/dev/null; then
    # Debian/Ubuntu ship venv separately
    if [ "$(id -u)" = 0 ] && command -v apt-get >/dev/null; then
      ver=$("$PY" -c 'import sys; print(f"{sys.version_info[0]}.{sys.version_info[1]}")')
      echo "setup: installing python$ver-venv with apt-get"
      apt-get install -y -q "python$ver-venv" >/dev/null 2>&1 || apt-get install -y -q python3-venv
      rm -rf "$VENV"; "$PY" -m venv "$VENV"
    else
      echo "setup: '$PY -m venv' failed; install your Python's venv package (e.g. python3-venv)" >&2
      exit 1
    fi
  fi
fi
mkdir -p "$VENV/etc"
: >"$log"
pip() { "$VENV/bin/python" -m pip --disable-pip-version-check "$@"; }

# 1. torch first. These machines carry a CPU build of torch $TORCH_VERSION that pip takes; on
#    a machine without a GPU whose pip would resolve a CUDA build, set TOPIC_RL_TORCH_INDEX
#    to a CPU wheel index (PyTorch publishes one).
if ! command -v nvidia-smi >/dev/null && [ -z "${TOPIC_RL_TORCH_INDEX:-}" ]; then
  echo "setup: no GPU found; installing torch==$TORCH_VERSION (set TOPIC_RL_TORCH_INDEX to a CPU wheel index if pip picks a CUDA build)"
fi
if ! "$VENV/bin/python" -c "import torch" 2>/dev/null; then
  extra=()
  if [ -n "${TOPIC_RL_TORCH_INDEX:-}" ]; then extra=(--index-url "$TOPIC_RL_TORCH_INDEX"); fi
  echo "setup: pip install torch==$TORCH_VERSION (output in $log)"
  logged pip install "torch==$TORCH_VERSION" "${extra[@]}"
fi
# 2. Hold the installed torch (with its local label, e.g. +cpu) so nothing replaces it.
installed_torch=$("$VENV/bin/python" -c "import torch; print(torch.__version__)" 2>/dev/null) || {
  "$VENV/bin/python" -c "import torch" >&2 || true
  echo "setup: torch does not import in $VENV; remove $VENV and run make setup again" >&2; exit 1; }
echo "torch==$installed_torch" > "$VENV/etc/topic_rl_constraints.txt"
# 3. The package and its pinned stack (pyproject.toml), with the dev tools and the grid's
#    launchers (pure Python, small).
echo "setup: pip install -e .[dev,cluster] with torch==$installed_torch held (output in $log)"
logged pip install -c "$VENV/etc/topic_rl_constraints.txt" -e ".[dev,cluster]"
logged pip check

# 4. Vulkan for SAPIEN (no-op where a working device exists).
bash tools/setup_vulkan.sh "$VENV/bin/python"

echo "$want" > "$stamp"
echo "setup: done ($VENV)"
