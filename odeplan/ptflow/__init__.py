"""PT-Flow: the dynamics encoder/decoder, the latent velocity field, its targets and loss."""

from odeplan.ptflow.loss import LossConfig, latent_velocity, ptflow_loss
from odeplan.ptflow.model import ModelConfig, PTFlow
from odeplan.ptflow.targets import SG5, Sample, TargetSampler, sg_derivative

__all__ = [
    "SG5",
    "LossConfig",
    "ModelConfig",
    "PTFlow",
    "Sample",
    "TargetSampler",
    "latent_velocity",
    "ptflow_loss",
    "sg_derivative",
]
