#!/usr/bin/env bash
# A stand-in for python:3.11-slim made from Debian's packages alone, for a
# machine that reaches Debian's mirror and PyPI but not Docker Hub:
#
#   scripts/docker_base.sh [TAG]          # default sgi-base:bookworm; needs root
#   SGI_BASE_IMAGE=sgi-base:bookworm docker-compose up --build --exit-code-from client
#
# Debian bookworm's Python 3.11 with a virtual environment at /opt/python
# first on PATH (where python:3.11-slim has /usr/local), and the host's own
# extra CA certificates (those of a TLS-inspecting egress proxy, say), so pip
# inside the build trusts what pip outside does.
set -euo pipefail
case "${1:-}" in
  -h|--help) sed -n '2,11p' "$0" | sed 's/^# \{0,1\}//'; exit 0 ;;
  -*) echo "docker_base: unknown option $1 (usage: scripts/docker_base.sh [TAG])" >&2; exit 2 ;;
esac
tag="${1:-sgi-base:bookworm}"
mirror="${DEBIAN_MIRROR:-http://deb.debian.org/debian}"
[ "$(id -u)" -eq 0 ] || { echo "docker_base: debootstrap and chroot need root" >&2; exit 1; }
command -v docker >/dev/null || { echo "docker_base: no docker client" >&2; exit 1; }
docker info >/dev/null 2>&1 || { echo "docker_base: no Docker engine answers (start dockerd)" >&2; exit 1; }
if ! command -v debootstrap >/dev/null; then
  apt-get update -qq && DEBIAN_FRONTEND=noninteractive apt-get install -y -qq debootstrap
fi

root="$(mktemp -d)"
trap 'rm -rf "$root"' EXIT
echo "docker_base: Debian bookworm into $root" >&2
debootstrap --variant=minbase --include=python3.11,python3.11-venv,python3-pip,ca-certificates \
  bookworm "$root" "$mirror" >&2
if compgen -G "/usr/local/share/ca-certificates/*.crt" >/dev/null; then
  cp /usr/local/share/ca-certificates/*.crt "$root/usr/local/share/ca-certificates/"
  chroot "$root" update-ca-certificates >&2
fi
chroot "$root" python3.11 -m venv /opt/python
chroot "$root" apt-get clean
rm -rf "$root"/var/lib/apt/lists/*

echo "docker_base: importing as $tag" >&2
tar -C "$root" -c . | docker import \
  --change 'ENV PATH=/opt/python/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt' \
  --change 'ENV LANG=C.UTF-8' \
  --change 'CMD ["python3"]' \
  - "$tag"
echo "$tag"
