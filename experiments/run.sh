#!/usr/bin/env bash
# The two README commands live here: `bash experiments/run.sh main` and `bash experiments/run.sh test`.
# Each creates (or reuses) ./.venv with python3.11 and installs torchcell with its dev extra, once:
# the install is skipped while pyproject.toml is unchanged since the last successful install.
set -euo pipefail
cd "$(dirname "$0")/.."
venv=.venv
stamp="$venv/.torchcell-installed"

if [ ! -x "$venv/bin/python" ]; then
  echo "[torchcell] creating $venv with python3.11" >&2
  python3.11 -m venv "$venv"
fi
want=$(sha256sum pyproject.toml | cut -d' ' -f1)
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "[torchcell] installing torchcell[dev] into $venv" >&2
  # Install torch first at a fixed version: on this machine the CPU build lies on disk, while an
  # unpinned torch would pull a multi-GB CUDA build. A torch you installed yourself is kept.
  "$venv/bin/python" -c "import torch" 2>/dev/null || "$venv/bin/pip" install -q torch==2.13.0
  "$venv/bin/pip" install -q -e '.[dev]'
  echo "$want" > "$stamp"
fi

cmd="${1:-}"
shift || true
case "$cmd" in
  main) exec "$venv/bin/python" experiments/fit_loocv.py "$@" ;;
  test) exec "$venv/bin/python" -m pytest "$@" ;;
  *) echo "usage: bash experiments/run.sh main|test [args...]" >&2; exit 2 ;;
esac
