#!/usr/bin/env bash
# Create .venv (Python >= 3.12) and install vla0 with its simulators and test tools.
# Idempotent: does nothing when pyproject.toml has not changed since the last install.
set -euo pipefail
cd "$(dirname "$0")/.."
VENV=${VENV:-.venv}
EXTRAS=${VLA0_EXTRAS:-metaworld,libero,dev}

find_python() {
  for cand in "${PYTHON:-}" python3.12 python3.13 python3; do  # 3.12: what lerobot is measured on here
    [ -n "$cand" ] || continue
    if command -v "$cand" >/dev/null 2>&1 && "$cand" -c 'import sys; sys.exit(sys.version_info < (3, 12))' 2>/dev/null; then
      echo "$cand"; return 0
    fi
  done
  if command -v pyenv >/dev/null 2>&1; then  # pyenv installs whose version is not the global one
    for v in $(pyenv versions --bare 2>/dev/null | grep -E '^3\.12\.'; pyenv versions --bare 2>/dev/null | grep -E '^3\.1[3-9]\.'); do
      p="$(pyenv prefix "$v")/bin/python"
      [ -x "$p" ] && { echo "$p"; return 0; }
    done
  fi
  echo "vla0 needs Python >= 3.12 (lerobot does); install one or set PYTHON=/path/to/python3.12" >&2
  return 1
}

if [ ! -x "$VENV/bin/python" ]; then
  PY=$(find_python)
  echo "creating $VENV with $($PY --version)"
  "$PY" -m venv "$VENV"
fi
stamp="$VENV/.vla0-installed"
want="$(cat pyproject.toml | sha256sum | cut -d' ' -f1) $EXTRAS"
if [ ! -f "$stamp" ] || [ "$(cat "$stamp")" != "$want" ]; then
  "$VENV/bin/python" -m pip install -q --upgrade pip
  "$VENV/bin/python" -m pip install -e ".[${EXTRAS}]"
  echo "$want" > "$stamp"
fi
