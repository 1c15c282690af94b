#!/usr/bin/env bash
# Lint, format check and type check, as `make test` runs them.
#   scripts/lint.sh            the whole tree (ruff check, ruff format --check, mypy on every package)
#   scripts/lint.sh --fix      apply ruff's fixes and formatting first
# mypy reads the namespaced packages (atlasvla.model -> model/, ...) through links under build/typecheck/.
set -euo pipefail
root="$(cd "$(dirname "$0")/.." && pwd)"
cd "$root"
bin="${VENV:-$root/.venv}/bin"
if [ "${1:-}" = "--fix" ]; then
  "$bin/ruff" check --fix --quiet . || true
  "$bin/ruff" format --quiet .
fi
mkdir -p build/typecheck/atlasvla
for d in model server training cli; do ln -sfn "../../../$d" "build/typecheck/atlasvla/$d"; done
"$bin/ruff" check .
"$bin/ruff" format --check --quiet . || { echo "ruff format: files above need formatting (scripts/lint.sh --fix)" >&2; exit 1; }
"$bin/mypy"
echo "lint: ruff and mypy clean"
