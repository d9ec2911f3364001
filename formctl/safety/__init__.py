"""Safety: the residual gate, CBF constraints and the QP safety filter."""

from formctl.safety.gate import ConstantGate, ResidualGate, compose_residual

__all__ = [
    "ConstantGate",
    "ResidualGate",
    "compose_residual",
    "BarrierParams",
    "CentralCbfFilter",
    "DecentralCbfFilter",
    "make_central_filter",
    "make_decentral_filter",
    "SafeKabschProjection",
    "KabschControlTerm",
    "make_control_projection",
]

_LAZY = {
    "BarrierParams": "formctl.safety.barriers",
    "CentralCbfFilter": "formctl.safety.cbf_qp",
    "DecentralCbfFilter": "formctl.safety.cbf_qp",
    "make_central_filter": "formctl.safety.cbf_qp",
    "make_decentral_filter": "formctl.safety.cbf_qp",
    "SafeKabschProjection": "formctl.safety.projection",
    "KabschControlTerm": "formctl.safety.projection",
    "make_control_projection": "formctl.safety.projection",
}


def __getattr__(name: str):  # noqa: ANN202 - lazy exports keep `import formctl.safety.gate` light
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'formctl.safety' has no attribute {name!r}")
