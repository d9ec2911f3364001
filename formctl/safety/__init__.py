"""Safety: the residual gate, CBF constraints and the QP safety filter."""

from formctl.safety.gate import ConstantGate, ResidualGate, compose_residual

__all__ = ["ConstantGate", "ResidualGate", "compose_residual"]
