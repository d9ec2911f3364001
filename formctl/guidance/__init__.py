"""Guidance laws: batched poses in, proposed ``(v, omega)`` out (the `Guidance` protocol)."""

from formctl.guidance.potential_field import PotentialFieldGains, PotentialFieldGuidance
from formctl.pipeline import Guidance

__all__ = ["Guidance", "PotentialFieldGains", "PotentialFieldGuidance"]
