"""Online data-coverage guidance (paper §3.2): encoders, view-specific feature memories, the wrist-pose
memory, novelty percentiles, the live guidance service and the coverage analysis. See README.md here."""

from egoguide.workstation.guidance.config import ConfigError, EncoderSpec, GuidanceConfig
from egoguide.workstation.guidance.encoders import (
    Encoder,
    EncoderError,
    available_encoders,
    create_encoder,
    create_encoders,
    register_encoder,
)
from egoguide.workstation.guidance.engine import EpisodeData, GuidanceEngine, GuidanceScores
from egoguide.workstation.guidance.knn import KnnMemory, MemoryFormatError, MemoryScore, feature_memory
from egoguide.workstation.guidance.pose import PoseMemory, estimate_scales, pose_distance

__all__ = [
    "ConfigError", "EncoderSpec", "GuidanceConfig", "Encoder", "EncoderError", "available_encoders",
    "create_encoder", "create_encoders", "register_encoder", "EpisodeData", "GuidanceEngine", "GuidanceScores",
    "KnnMemory", "MemoryFormatError", "MemoryScore", "feature_memory", "PoseMemory", "estimate_scales",
    "pose_distance",
]
