"""Online data-coverage guidance (paper §3.2): encoders, view-specific feature memories, the wrist-pose
memory, novelty percentiles, the live guidance service and the coverage analysis. See README.md here."""

from .config import ConfigError, EncoderSpec, GuidanceConfig
from .encoders import (
    Encoder,
    EncoderError,
    available_encoders,
    create_encoder,
    create_encoders,
    register_encoder,
)
from .engine import EpisodeData, GuidanceEngine, GuidanceScores
from .knn import KnnMemory, MemoryFormatError, MemoryScore, feature_memory
from .pose import PoseMemory, estimate_scales, pose_distance

__all__ = [
    "ConfigError", "EncoderSpec", "GuidanceConfig", "Encoder", "EncoderError", "available_encoders",
    "create_encoder", "create_encoders", "register_encoder", "EpisodeData", "GuidanceEngine", "GuidanceScores",
    "KnnMemory", "MemoryFormatError", "MemoryScore", "feature_memory", "PoseMemory", "estimate_scales",
    "pose_distance",
]
