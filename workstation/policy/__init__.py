"""GERP policy learning (paper §4): wrist-relative action chunks, a flow-matching base policy, the gated
egocentric residual branch, the Wrist-Only and Wrist+Ego-Direct baselines, training and inference.

Import what you need from the sub-modules; ``load_policy`` is the entry point for deployment.
"""

from egoguide.workstation.policy.config import ACTION_DIM, DataConfig, ModelConfig, PolicyConfig, TrainConfig

__all__ = ["ACTION_DIM", "DataConfig", "ModelConfig", "PolicyConfig", "TrainConfig", "load_policy"]


def load_policy(path, device="cpu", seed: int = 0, use_ema: bool = True):
    """A checkpoint (or run folder) as an inference ``Policy``; see inference.py."""
    from egoguide.workstation.policy.inference import Policy

    return Policy.load(path, device=device, seed=seed, use_ema=use_ema)
