"""Observation backbones f_obs (observation → feature tokens s, (N, C)) and their decoders."""

from odeplan.backbones.state import StateBackbone

__all__ = ["StateBackbone"]
