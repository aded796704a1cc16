#!/bin/sh
# Make a Python 3.11 base image from Debian's packages alone, for machines that cannot pull
# python:3.11-slim (no registry in reach, an air-gapped lab): debootstrap bookworm, add python3
# and venv, `docker import` it. The Dockerfile then builds on it with
#   --build-arg PYTHON_IMAGE=<name>        (make deploy-test: DEPLOY_BASE=<name>)
#
#   deploy/make-base-image.sh [--name NAME] [--mirror URL] [--ca-bundle FILE]
#     --name       image name (default local/python:3.11-bookworm)
#     --mirror     Debian mirror (default http://deb.debian.org/debian)
#     --ca-bundle  a CA bundle (PEM) that pip inside the image must trust, e.g. a proxy's; it is
#                  installed as the image's system bundle and set as PIP_CERT (default: none,
#                  Debian's own CA certificates)
# Needs root (debootstrap, chroot) and a running Docker engine.
set -eu
name=local/python:3.11-bookworm
mirror=http://deb.debian.org/debian
ca=""
while [ $# -gt 0 ]; do
  case "$1" in
    --name) name=$2; shift 2 ;;
    --mirror) mirror=$2; shift 2 ;;
    --ca-bundle) ca=$2; shift 2 ;;
    -h|--help) sed -n '2,13p' "$0"; exit 0 ;;
    *) echo "make-base-image: unknown argument $1" >&2; exit 2 ;;
  esac
done
command -v debootstrap >/dev/null || { echo "make-base-image: needs debootstrap (apt-get install debootstrap)" >&2; exit 1; }
[ -z "$ca" ] || [ -r "$ca" ] || { echo "make-base-image: cannot read CA bundle $ca" >&2; exit 1; }
root=$(mktemp -d)
trap 'rm -rf "$root"' EXIT
debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates bookworm "$root" "$mirror" >/dev/null
# the same trimming python:3.11-slim does: no apt lists, no docs
rm -rf "$root"/var/lib/apt/lists/* "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/var/cache/apt/*.bin
ln -sf python3 "$root/usr/bin/python"
if [ -n "$ca" ]; then
  cp "$ca" "$root/etc/ssl/certs/ca-certificates.crt"
  tar -C "$root" -c . | docker import --change 'ENV LANG=C.UTF-8' \
    --change 'ENV PIP_CERT=/etc/ssl/certs/ca-certificates.crt' --change 'CMD ["python3"]' - "$name" >/dev/null
else
  tar -C "$root" -c . | docker import --change 'ENV LANG=C.UTF-8' --change 'CMD ["python3"]' - "$name" >/dev/null
fi
echo "base image $name ($(docker image inspect -f '{{.Size}}' "$name" | awk '{printf "%.0f MB", $1/1e6}'))"
