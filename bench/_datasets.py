"""Where the bench scripts find the shared datasets: ``../shared/datasets`` beside the checkout."""

from pathlib import Path

DATASETS = Path(__file__).resolve().parents[2] / "shared" / "datasets"
VALIDATION = f"{DATASETS / 'coco128'}::val2017"  # the trainer's validation split (aircode-db train --val-data)
VALIDATION_IMAGES = DATASETS / "coco128" / "images" / "val2017"
