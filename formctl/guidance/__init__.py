"""Guidance laws: batched poses in, proposed ``(v, omega)`` out (the `Guidance` protocol).

``paper`` (potential field), ``virtual`` (virtual structure + LQR slot tracking) and
``nmpc`` (casadi NMPC per formation). The NMPC law lives in `formctl.guidance.nmpc` and is
not imported here, so that importing this package never imports casadi.
"""

from formctl.guidance.design import TrackingDesign, design_tracking_gains, linearize_tracking
from formctl.guidance.potential_field import PotentialFieldGains, PotentialFieldGuidance
from formctl.guidance.virtual_structure import VirtualStructureGains, VirtualStructureGuidance
from formctl.pipeline import Guidance

__all__ = [
    "Guidance",
    "PotentialFieldGains",
    "PotentialFieldGuidance",
    "VirtualStructureGains",
    "VirtualStructureGuidance",
    "TrackingDesign",
    "design_tracking_gains",
    "linearize_tracking",
]
