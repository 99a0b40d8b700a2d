"""Policy networks: encoders, the flow-matching expert, FlowPolicy (base / direct / branch) and GERP."""

from egoguide.workstation.policy.models.policy import (
    GERP,
    BasePolicy,
    FlowPolicy,
    Gate,
    euler_sample,
    masked_mse,
)

__all__ = ["GERP", "BasePolicy", "FlowPolicy", "Gate", "euler_sample", "masked_mse"]
