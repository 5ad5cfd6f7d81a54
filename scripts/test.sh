#!/usr/bin/env bash
# The whole test suite: install what is missing, then run pytest.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
cd "$root"
exec "${SGI_VENV:-$root/.venv}/bin/python" -m pytest "$@"
