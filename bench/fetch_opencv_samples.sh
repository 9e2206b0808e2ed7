#!/usr/bin/env bash
# Unpacks OpenCV's sample images (Debian's opencv-doc package) for bench/view_groups_validation.py:
#   bash bench/fetch_opencv_samples.sh [DEST]     (default ~/.cache/aircode-db/opencv-doc)
# The images land in DEST/usr/share/doc/opencv-doc/examples/data. Needs apt (Debian or Ubuntu); nothing is
# installed and nothing is committed; the images come with OpenCV under its licence (the package's copyright file).
set -euo pipefail
dest=${1:-$HOME/.cache/aircode-db/opencv-doc}
mkdir -p "$dest"
cd "$dest"
apt-get download opencv-doc
dpkg-deb -x opencv-doc_*.deb .
rm -f opencv-doc_*.deb
echo "$dest/usr/share/doc/opencv-doc/examples/data"
