"""Descriptor quality of the shipped weights on real photos that training never saw.

The 14 coco128 val2017 photos among the 40 that training holds out for validation
(``--val-max-images 40``) that have 3 objects with both box sides >= 64 px: their 3 largest
boxes are stored, then each photo is seen again through 3 seeded changed views (homography,
brightness, noise) and every box must find its own stored object first among all 42.
126 queries: every trained weights file so far scores 122-123 (96.8-97.6 %), a random
initialisation 9, so the 95 % floor catches a broken or regressed encoder while one near-tie
between two large boxes (which can flip between weight files of equal quality) does not fail it.
"""

from __future__ import annotations

import numpy as np
import pytest

from aircode_server.samples import changed_view, load_photo_scenes
from conftest import SHARED

COCO128 = SHARED / "coco128"
VALIDATION_FILES = 40  # coco128 val2017 images 1-40: held out of every training run
SEEDS = (100, 200, 300)

pytestmark = pytest.mark.skipif(not COCO128.is_dir(), reason="needs ../shared/datasets/coco128 photos")


def test_shipped_weights_find_held_out_objects_again_in_changed_views():
    from aircode_server.encoder import EncoderPipeline

    pipeline = EncoderPipeline()
    assert pipeline.trained
    scenes = load_photo_scenes(COCO128, VALIDATION_FILES, first_files=VALIDATION_FILES)
    assert len(scenes) == 14
    stored, owner = [], []
    for i, scene in enumerate(scenes):
        for obj in pipeline.encode(scene.image, [{"bbox": b} for b in scene.boxes]).objects:
            stored.append(obj.descriptor)
            owner.append((i, obj.region_index))
    assert len(stored) == 42
    stored = np.stack(stored)
    hits, queries, misses = 0, 0, []
    for seed in SEEDS:
        for i, scene in enumerate(scenes):
            view = changed_view(scene, seed=seed + i)
            for obj in pipeline.encode(view.image, [{"bbox": b} for b in view.boxes]).objects:
                scores = stored @ obj.descriptor
                right = owner.index((i, obj.region_index))
                queries += 1
                if int(np.argmax(scores)) == right:
                    hits += 1
                else:
                    misses.append((seed, i, obj.region_index, round(float(scores.max()), 3), round(float(scores[right]), 3)))
    assert queries == 126
    print(f"descriptor quality: top-1 {hits}/{queries}")
    assert hits >= 0.95 * queries, f"top-1 {hits}/{queries}; misses (seed, photo, box, best, right): {misses}"
