#!/usr/bin/env bash
# Build a local stand-in for the official python:3.11-slim image, for hosts that cannot reach an image registry.
#   scripts/local_base_image.sh [NAME]        default NAME: atlasvla-base:bookworm-py311
# Debian bookworm minbase + python3 (3.11), python3-venv and ca-certificates from the Debian mirror in the host's
# apt sources, with a venv at /opt/venv first on PATH (so `python` and `pip` behave as in the python image).
# Needs root, debootstrap and a running dockerd. The trimmed root filesystem is cached as a tarball under
# $ATLASVLA_CACHE_DIR (default /var/cache/atlasvla, else ~/.cache/atlasvla); an image already present is kept.
# Pass the result to the Dockerfile: docker build --network host --build-arg BASE_IMAGE=atlasvla-base:bookworm-py311 ...
set -euo pipefail
name="${1:-atlasvla-base:bookworm-py311}"
suite="bookworm"

if docker image inspect "$name" >/dev/null 2>&1; then
  echo "base image: $name present"
  exit 0
fi

cache="${ATLASVLA_CACHE_DIR:-/var/cache/atlasvla}"
if ! mkdir -p "$cache" 2>/dev/null || [ ! -w "$cache" ]; then
  cache="${XDG_CACHE_HOME:-$HOME/.cache}/atlasvla"
  mkdir -p "$cache"
fi
tarball="$cache/base-$suite-python3.tar"

mirror() {
  # The first Debian mirror serving $suite in the host's apt sources (deb822 .sources or one-line lists).
  local f url
  for f in /etc/apt/sources.list.d/*.sources; do
    [ -f "$f" ] || continue
    url=$(awk -v suite="$suite" '
      /^URIs:/ {uri=$2} /^Suites:/ {for (i = 2; i <= NF; i++) if ($i == suite) ok=1}
      /^$/ {if (ok && uri != "") {print uri; exit} ok=0; uri=""}
      END {if (ok && uri != "") print uri}' "$f" | head -n1)
    [ -n "$url" ] && { echo "$url"; return; }
  done
  for f in /etc/apt/sources.list /etc/apt/sources.list.d/*.list; do
    [ -f "$f" ] || continue
    url=$(awk -v suite="$suite" '$1 == "deb" && $0 !~ /security/ {
      for (i = 2; i <= NF; i++) if ($i == suite) {print ($2 ~ /^\[/ ? $3 : $2); exit}}' "$f")
    [ -n "$url" ] && { echo "$url"; return; }
  done
  echo "http://deb.debian.org/debian"
}

if [ ! -s "$tarball" ]; then
  command -v debootstrap >/dev/null || { echo "local_base_image.sh: needs debootstrap (apt-get install debootstrap)" >&2; exit 1; }
  root="$(mktemp -d)"
  trap 'rm -rf "$root"' EXIT
  url="$(mirror)"
  echo "base image: debootstrap $suite from $url"
  debootstrap --variant=minbase --include=python3,python3-venv,ca-certificates "$suite" "$root" "$url" >/dev/null
  chroot "$root" /usr/bin/python3 -m venv /opt/venv
  # What the image never needs: downloaded packages, package lists, documentation, translations.
  rm -rf "$root"/var/cache/apt/archives/*.deb "$root"/var/cache/apt/*.bin "$root"/var/lib/apt/lists/* \
    "$root"/usr/share/doc/* "$root"/usr/share/man/* "$root"/usr/share/info/* "$root"/usr/share/locale/* \
    "$root"/var/log/*.log "$root"/var/log/apt/*
  tar -C "$root" -cf "$tarball.part" .
  mv "$tarball.part" "$tarball"
fi

docker import \
  --change 'ENV PATH=/opt/venv/bin:/usr/local/sbin:/usr/local/bin:/usr/sbin:/usr/bin:/sbin:/bin' \
  --change 'ENV LANG=C.UTF-8' \
  --change 'CMD ["python3"]' \
  "$tarball" "$name" >/dev/null
echo "base image: $name imported from $tarball ($(docker image inspect -f '{{.Size}}' "$name" | awk '{printf "%.0f MB", $1/1e6}'))"
