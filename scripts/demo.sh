#!/usr/bin/env bash
# The main job: the streaming system on loopback with the bundled Spot model.
# sgi-server, sgi-netem at 5% Gilbert-Elliott loss and sgi-client run as three
# processes; the demo prints the live preview's URL and a summary, and the
# client's renders, contact sheet, meshes and summary.json land in out/demo
# (or the directory given as the first argument; more arguments go to sgi demo).
# Installs what is missing first.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
"$root/scripts/bootstrap.sh"
out="${1:-$root/out/demo}"
exec "${SGI_VENV:-$root/.venv}/bin/sgi" demo --out "$out" "${@:2}"
