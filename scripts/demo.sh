#!/usr/bin/env bash
# The main job on the bundled Spot model: install what is missing, then run it.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
out="${1:-$root/out/spot}"
exec "${SGI_VENV:-$root/.venv}/bin/sgi" spectrum --m 1200 --eps 0.04 0.01 --out "$out"
