#!/usr/bin/env bash
# Install what the project needs, once: Debian libraries, a virtual
# environment in .venv, and the Python packages. A second run checks and
# returns in about a second, changing nothing.
set -euo pipefail
root="$(cd "$(dirname "${BASH_SOURCE[0]}")/.." && pwd)"
venv="${SGI_VENV:-$root/.venv}"
python="${PYTHON:-python3}"

sudo=""
[ "$(id -u)" -eq 0 ] || sudo="sudo"

apt_install() {
  echo "bootstrap: installing Debian packages: $*" >&2
  $sudo apt-get update -qq >&2
  DEBIAN_FRONTEND=noninteractive $sudo apt-get install -y -qq "$@" >&2
}

# libopenjp2-7: JPEG 2000 for glymur; libosmesa6: offscreen OpenGL for pyrender;
# libx11-6, libgl1, libglu1-mesa: pyglet loads them when pyrender is imported.
# The tests also use: chromium and its driver (the live preview is checked in a
# headless browser), docker-compose (validates docker-compose.yml; no engine is
# needed) and iproute2 (network namespaces for the three-host test).
missing=()
for pkg in libopenjp2-7 libosmesa6 libx11-6 libgl1 libglu1-mesa chromium chromium-driver docker-compose iproute2; do
  dpkg-query -W -f='${Status}' "$pkg" 2>/dev/null | grep -q "install ok installed" || missing+=("$pkg")
done
[ ${#missing[@]} -eq 0 ] || apt_install "${missing[@]}"

if ! "$python" -c 'import sys; sys.exit(sys.version_info < (3, 11))' 2>/dev/null; then
  echo "bootstrap: need Python 3.11 or newer as '$python' (set PYTHON=...)" >&2
  exit 1
fi
if [ ! -x "$venv/bin/python" ]; then
  echo "bootstrap: creating virtual environment $venv" >&2
  if ! "$python" -m venv "$venv" 2>/dev/null; then
    rm -rf "$venv"
    apt_install python3-venv
    "$python" -m venv "$venv"
  fi
fi

stamp="$venv/.sgi-bootstrap"
want="$(cat "$root/pyproject.toml" "$root/scripts/bootstrap.sh" | sha256sum | cut -d' ' -f1)"
if [ "$(cat "$stamp" 2>/dev/null)" != "$want" ]; then
  echo "bootstrap: installing Python packages into $venv" >&2
  log="$venv/bootstrap.log"
  pip=("$venv/bin/python" -m pip install -q --disable-pip-version-check)
  # A venv from before pyrender's fork was declared holds pyrender 0.1.45
  # (installed with --no-deps): its files are arcade-pyrender's, so it goes first.
  if ! { "${pip[@]}" --upgrade pip &&
         { ! "$venv/bin/python" -m pip show -q pyrender 2>/dev/null ||
           "$venv/bin/python" -m pip uninstall -q -y pyrender; } &&
         "${pip[@]}" -e "$root[dev]" &&
         "$venv/bin/python" -m pip check; } >"$log" 2>&1; then
    cat "$log" >&2
    echo "bootstrap: pip failed; the log above is also in $log" >&2
    exit 1
  fi
  echo "$want" >"$stamp"
fi
