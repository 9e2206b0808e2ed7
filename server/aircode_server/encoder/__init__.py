"""AirCode object encoder: regions -> key-points -> graph attention -> sparsity layer -> descriptor.

The only server package (with training/) that imports torch.
"""

from .aircode import AirCode
from .errors import WeightsError
from .keypoints import KEYPOINT_DIMS, build_keypoint_extractor
from .pipeline import EncodedFrame, EncodedObject, EncoderPipeline, SkippedRegion
from .regions import RegionSpec, keypoints_in_region, normalize_positions, prepare_regions
from .weights import WeightsInfo, default_weights_path, load_weights, save_weights

__all__ = [
    "AirCode",
    "EncodedFrame",
    "EncodedObject",
    "EncoderPipeline",
    "KEYPOINT_DIMS",
    "RegionSpec",
    "SkippedRegion",
    "WeightsError",
    "WeightsInfo",
    "build_keypoint_extractor",
    "default_weights_path",
    "keypoints_in_region",
    "load_weights",
    "normalize_positions",
    "prepare_regions",
    "save_weights",
]
