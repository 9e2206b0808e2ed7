"""Server settings, read from the environment (prefix ``AIRCODE_``) or a ``.env`` file.

Tests build a :class:`Settings` directly and pass it to ``create_app``; nothing is read
at import time.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path
from typing import Literal

from pydantic import Field, ValidationInfo, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="AIRCODE_", env_file=".env", extra="ignore")

    data_dir: Path = Field(Path("./aircode-data"), description="SQLite file and index live here")
    keypoints: Literal["sift", "superpoint"] = Field("sift", description="key-point backend")
    weights_path: Path | None = Field(None, description="AirCode weights; default: the file shipped for the backend")
    superpoint_weights: Path | None = Field(None, description="superpoint_v1.pth-style state dict (superpoint only)")
    allow_untrained: bool = Field(False, description="run with random weights (development only; reported as untrained)")
    index_kind: str = Field(
        "auto", description="vector index: auto (exact flat while small, IVF-SQ8 above index_auto_threshold), flat, ivf, numpy"
    )
    index_auto_threshold: int = Field(100_000, ge=1, description="auto: objects at which the index switches from flat to IVF")
    index_nlist: int = Field(0, ge=0, description="IVF inverted lists; 0 = sized from the store (about sqrt(n))")
    index_nprobe: int = Field(16, ge=1, description="IVF lists scanned per query (recall vs latency)")
    index_rerank: int = Field(3, ge=0, description="approximate index: re-score k * this candidates with the float32 descriptors")
    prewarm_cache: bool = Field(
        True, description="at start-up, have the OS read the SQLite file into its page cache when it fits in half the free memory"
    )
    min_score: float | None = Field(
        None, description="default match threshold; None = the threshold recorded in the weights' model card"
    )
    frame_min_score: float = Field(
        -1.0,
        ge=-1.0,
        le=1.0,
        description="default min_score of a relocalization sent without regions; -1 = rank the stored frames with "
        "no threshold. The objects' threshold (min_score) was chosen on object pairs, and whole frames of one place "
        "seen from far apart score below it (a ScanNet same-place pair: 0.116 against 0.193)",
    )
    max_keypoints_per_object: int = Field(
        512,  # = encoder.regions.MAX_KEYPOINTS_PER_OBJECT (a test checks)
        ge=5,
        description="strongest key-points a frame posted without regions keeps (its whole-frame set and each pooling "
        "box; attention is O(n^2)). Regions a client sends follow object_max_keypoints",
    )
    object_max_keypoints: int = Field(
        128,  # = encoder.regions.OBJECT_MAX_KEYPOINTS (a test checks)
        ge=5,
        description="strongest key-points an object (a region a client sends) keeps, at every object scale: as many "
        "as the weights were trained and validated with (docs/TRAINING.md stage 35: chosen on validation objects; "
        "the model card's thresholds hold for its training view's cap); 512 = the encoding before stage 35",
    )
    box_keypoint_ownership: bool = Field(
        True,  # = encoder.regions.BOX_KEYPOINT_OWNERSHIP (a test checks)
        description="box regions posted together share out the key-points where two of them partly overlap (people "
        "side by side): each goes to the box it lies deeper in, a tie to both; a box inside another (a bag on a "
        "person) and mask or polygon regions keep every key-point inside them, and a box is never left with fewer "
        "than min_keypoints (docs/TRAINING.md 'After stage 35, fourth round': chosen on validation objects). "
        "False = each box describes every key-point inside it, as before",
    )
    object_colour: float = Field(
        0.0,
        ge=0.0,
        lt=1.0,
        description="weight w of an object's colour in its descriptor (encoder/colour.py): the region's rg-chromaticity "
        "histogram takes the descriptor's last 64 entries, so two objects score (1 - w) x their AirCode similarity + "
        "w x their colour's, and the default min_score mixes the two thresholds alike. AirCode sees gray key-points "
        "only; colour separates people in different clothes under one camera, and moves with a camera's white balance "
        "(README 'Colour': 0.2 gained on real tracks also under simulated white-balance shifts, 0.5 lost there). 0 = "
        "AirCode alone (the default; frames posted without regions are never coloured)",
    )
    object_colour_grey_world: bool = Field(
        False,
        description="with object_colour: take each frame's colour after scaling its channels to a gray mean (grey-world "
        "colour constancy), which undoes a camera's white balance (README 'Colour': on real tracks it made colour "
        "immune to simulated shifts; it moves with what the frame shows, and cost DAVIS's large objects a little)",
    )
    min_keypoints: int = Field(5, ge=1)
    frame_pooling: bool = Field(
        True,
        description="a frame posted without regions gets the normalised sum of the descriptors of the frame and of its "
        "2x2 and 3x3 grids of boxes, 70 % and 40 % of the frame (encoder.regions.FRAME_POOLING_GRIDS; chosen on "
        "validation frames, docs/TRAINING.md 'Frame pooling' and stage 27, "
        "about 4x the frame's AirCode time, bench/frame_pooling.py); False = one set per frame, as before. Regions a "
        "client sends are never pooled",
    )
    frame_scales: list[float | tuple[float, float]] = Field(
        [1.0, 0.71, 0.5, 0.35],  # = encoder.regions.FRAME_SCALES (a test checks)
        description="image scales of a frame posted without regions: key-points are detected again on the frame "
        "resized by each scale after the first (which must be 1), and the frame's descriptor is the normalised sum of "
        "the scales' pooled descriptors (docs/TRAINING.md stage 32: chosen on validation frames; about 3.3x the frame's CPU "
        "time, bench/frame_pooling.py); [1] = the frame alone; a pair [sx, sy] is a tilt, the frame resized by sx across "
        "and sy down (e.g. [0.5, 1]). Regions a client sends follow object_scales",
    )
    object_scales: list[float] = Field(
        [1.0, 0.71, 0.5, 0.35],  # = encoder.regions.OBJECT_SCALES (a test checks)
        description="image scales of an object (a region a client sends): its key-points inside the region are cut "
        "again from those detected on the frame resized by each scale after the first (which must be 1), and its "
        "descriptor is the normalised sum of the scales' descriptors (docs/TRAINING.md stage 33: chosen on validation "
        "objects; its default min_score is the weights card's validated threshold for these scales, "
        "'aircode-db object-scales'); [1] = the region alone, as before stage 33, whose objects the bare weights id names",
    )
    object_keypoint_conf: dict[str, float | int | bool] | None = Field(
        None,
        description="key-point options of a frame posted with regions (its regions' key-points, at every object "
        "scale), as a JSON object of the backend's conf keys; None = the served ones (encoder.regions."
        "OBJECT_KEYPOINT_CONF; SIFT: contrast_threshold 0.02 and no cap per frame, docs/TRAINING.md stage 34: chosen "
        "on validation objects); {} = the backend's own conf, as before stage 34. Frames posted without regions "
        "always use the backend's own",
    )
    torch_threads: int | None = Field(None, description="torch intra-op threads; None = torch default")
    encoder_precision: Literal["auto", "fp32", "bf16", "int8"] = Field(
        "auto",
        description="graph-encoder arithmetic: auto = bf16 where the CPU has native bf16 (AVX512-BF16/AMX; "
        "descriptor cosine vs fp32 >= 0.998 measured on validation objects and frames, the same validation AP "
        "within 0.001), else fp32",
    )
    relocalize_shortlist: int = Field(64, ge=1, description="neighbours fetched per query object for relocalization")

    # Limits on client input (each answered with 413/422 naming the limit).
    max_upload_bytes: int = Field(20 * 1024 * 1024, description="largest accepted request body part")
    max_image_pixels: int = Field(40_000_000, description="largest decoded image (width * height)")
    max_regions: int = Field(256, description="most regions per frame")
    max_k: int = Field(100, description="largest k for revisit queries")
    max_top_n: int = Field(100, description="largest top_n for relocalization")
    max_descriptors_per_request: int = Field(100_000)

    log_level: str = "info"
    json_logs: bool = Field(True, description="log JSON lines (one per request, with its request id); False = plain text")


    @field_validator("frame_scales", "object_scales")
    @classmethod
    def _image_scales(cls, value: list, info: ValidationInfo) -> list:
        # As encoder.regions.check_frame_scales, repeated so that loading settings imports no torch.
        what = info.field_name.split("_")[0]
        value = [v if not isinstance(v, tuple) or v[0] != v[1] else v[0] for v in value]  # [s, s] is s
        if not value or value[0] != 1.0:
            raise ValueError(f"the first {what} scale must be 1 (the {'frame' if what == 'frame' else 'region'} itself)")

        def valid(v) -> bool:
            return all(0.0 < f <= 1.0 for f in v) if isinstance(v, tuple) else 0.0 < v < 1.0

        if any(not valid(v) for v in value[1:]) or len(set(value)) != len(value):
            tilts = " or tilts [sx, sy] in (0, 1]" if what == "frame" else ""
            raise ValueError(f"after the first, {what} scales must be distinct values in (0, 1){tilts}")
        return value

    def store_options(self) -> dict:
        """Keyword arguments for ``Store`` from the index settings."""
        ivf = {"nlist": self.index_nlist, "nprobe": self.index_nprobe}
        options: dict | None = None
        if self.index_kind == "ivf":
            options = ivf
        elif self.index_kind == "auto":
            options = {"threshold": self.index_auto_threshold, "ivf": ivf}
        return {
            "index_kind": self.index_kind, "index_options": options, "rerank": self.index_rerank,
            "prewarm": self.prewarm_cache,
        }


FALLBACK_MIN_SCORE = 0.8


@lru_cache
def get_settings() -> Settings:
    return Settings()
