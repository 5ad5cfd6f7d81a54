#!/usr/bin/env bash
# Rewrite the demo's shipped model (common/data/spot.sgi) and its fingerprint
# (spot.sgi.json): Spot encoded as `sgi demo`'s server encodes it now.  Run it
# when tests/test_demo_model.py says the shipped model is stale.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
exec "${SGI_VENV:-$root/.venv}/bin/python" -m sgi.tools.studies.demo --refresh
