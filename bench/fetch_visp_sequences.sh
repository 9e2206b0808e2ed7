#!/usr/bin/env bash
# Unpacks ViSP's real camera sequences (Debian's visp-images-data package) for bench/sequence_validation.py:
#   bash bench/fetch_visp_sequences.sh [DEST]     (default ~/.cache/aircode-db/visp)
# Keeps four grey-level camera paths, each a folder of PGM frames in name order (prints their paths):
#   cube (80 frames, a dotted cube on comic posters), mbt/cube (218, a camera moving around a desk with a cube),
#   mire-2 (501, a target box moved before a street scene), mbt-depth/castel/castel (30, a model castle).
# Needs apt (Debian or Ubuntu); nothing is installed and nothing is committed; the images come with ViSP
# (Inria) under the GPL-2 (the package's copyright file, kept in DEST).
set -euo pipefail
dest=${1:-$HOME/.cache/aircode-db/visp}
mkdir -p "$dest"
cd "$dest"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
(cd "$tmp" && apt-get download visp-images-data >/dev/null)
dpkg-deb -x "$tmp"/visp-images-data_*.deb "$tmp/x"
src="$tmp/x/usr/share/visp-images-data/ViSP-images"
for seq in cube mbt/cube mire-2 mbt-depth/castel/castel; do
  mkdir -p "$seq"
  cp "$src/$seq"/*.pgm "$seq"/
done
cp "$tmp/x/usr/share/doc/visp-images-data/copyright" .
for seq in cube mbt/cube mire-2 mbt-depth/castel/castel; do echo "$dest/$seq"; done
