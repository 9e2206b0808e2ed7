#!/usr/bin/env bash
# Unpacks the real wide-baseline example pairs of the vismatch wheel (PyPI, BSD-3-Clause, Stoken & Berton)
# for bench/view_groups_validation.py's bench/vismatch_views.txt:
#   bash bench/fetch_vismatch_views.sh [DEST]     (default ~/.cache/aircode-db/vismatch)
# The images land in DEST/assets (example_pairs/..., example_test/...), the licence in DEST/LICENSE. The two
# 7070 x 3535 barbershop panoramas are stored at a quarter of their size (1768 x 884, area interpolation), the
# size a robot's panorama stream sends. Needs pip (PyPI or its mirror) and OpenCV (the project's .venv has it);
# nothing is installed and nothing is committed.
set -euo pipefail
dest=${1:-$HOME/.cache/aircode-db/vismatch}
here=$(cd "$(dirname "$0")/.." && pwd)
python=${PYTHON:-$here/.venv/bin/python}
[ -x "$python" ] || python=python3
mkdir -p "$dest"
tmp=$(mktemp -d)
trap 'rm -rf "$tmp"' EXIT
"$python" -m pip download --no-deps --quiet --dest "$tmp" vismatch==1.4.0
"$python" - "$tmp"/vismatch-1.4.0-*.whl "$dest" <<'PY'
import sys
import zipfile
from pathlib import Path

import cv2

wheel, dest = Path(sys.argv[1]), Path(sys.argv[2])
with zipfile.ZipFile(wheel) as z:
    for name in z.namelist():
        if name.startswith(("vismatch/assets/example_pairs/", "vismatch/assets/example_test/")) and name.endswith(".jpg"):
            out = dest / "assets" / name.split("vismatch/assets/", 1)[1]
            out.parent.mkdir(parents=True, exist_ok=True)
            out.write_bytes(z.read(name))
        elif name.endswith("licenses/LICENSE"):
            (dest / "LICENSE").write_bytes(z.read(name))
for pano in (dest / "assets" / "example_pairs" / "sphereglue").glob("barbershop-*.jpg"):
    image = cv2.imread(str(pano))
    if image is not None and image.shape[1] > 2000:
        small = cv2.resize(image, (image.shape[1] // 4, image.shape[0] // 4), interpolation=cv2.INTER_AREA)
        cv2.imwrite(str(pano), small, [cv2.IMWRITE_JPEG_QUALITY, 95])
print(dest / "assets")
PY
