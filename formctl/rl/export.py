"""Export a trained residual policy to the torch-free forms of `formctl.rl.exported`.

``export_policy(policy_or_path, out, format)`` writes an ``.npz`` (numpy arrays, see
`formctl.rl.exported` for the keys) or an ``.onnx`` graph built here from the same arrays
with ``onnx.helper`` (``Mul`` by obs_scale, ``Gemm`` per layer, ``Relu``, ``Tanh``); torch's
own ONNX exporter is not used. Writes are atomic (`formctl.io.atomic_write`). Reading a
``.pt`` source needs torch (the ``rl`` extra), writing ``.onnx`` needs the ``onnx`` package
(the ``export`` extra); both are imported only when needed.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from formctl.errors import ConfigError
from formctl.io import atomic_write
from formctl.rl.exported import (
    ACT_DIM,
    EXPORT_FORMAT,
    EXPORT_VERSION,
    ONNX_INPUT,
    ONNX_OUTPUT,
    NumpyPolicy,
    OnnxPolicy,
    load_policy_file,
)
from formctl.rl.observations import OBS_DIM

__all__ = ["FORMATS", "ONNX_OPSET", "to_numpy_policy", "onnx_model", "export_policy", "max_residual_difference"]

FORMATS = ("npz", "onnx")
#: ONNX operator set of the exported graph (Mul, Gemm, Relu, Tanh are unchanged since opset 14).
ONNX_OPSET = 17
#: IR version written (readable by onnxruntime >= 1.15).
_ONNX_IR_VERSION = 8


def to_numpy_policy(policy: Any) -> NumpyPolicy:
    """The `NumpyPolicy` of a torch `formctl.rl.residual.ResidualPolicy` (exact float32 weights).

    Parameters
    ----------
    policy : ResidualPolicy or NumpyPolicy
        A torch policy (its ``actor`` is the `formctl.rl.td3.Actor` MLP), or an already exported one.

    Returns
    -------
    NumpyPolicy
        Same weights, ``obs_scale``, ``residual_scale``, ``name`` and ``meta``.

    Raises
    ------
    ConfigError
        ``policy`` is not a residual policy with a Linear/ReLU/.../Linear actor.
    """
    if isinstance(policy, NumpyPolicy):
        return policy
    actor = getattr(policy, "actor", None)
    net = getattr(actor, "net", None)
    if net is None or not hasattr(actor, "obs_scale"):
        raise ConfigError(f"policy: {type(policy).__name__} is not an exportable residual policy (no actor network)")
    kinds = [type(m).__name__ for m in net]
    expected = ["Linear", *["ReLU", "Linear"] * ((len(kinds) - 1) // 2)]
    if kinds != expected:
        raise ConfigError(f"policy: actor layers {kinds} are not Linear, ReLU, ..., Linear")

    def arr(t: Any) -> np.ndarray:
        return t.detach().cpu().numpy().copy()

    layers = [m for m in net if type(m).__name__ == "Linear"]
    return NumpyPolicy(
        [arr(m.weight) for m in layers], [arr(m.bias) for m in layers], arr(actor.obs_scale),
        float(policy.residual_scale), str(policy.name), dict(policy.meta),
    )


def onnx_model(policy: NumpyPolicy) -> Any:
    """The ONNX graph of ``policy``: ``action = tanh(Gemm(... relu(Gemm(obs * obs_scale))))``.

    Parameters
    ----------
    policy : NumpyPolicy
        The network (weights are stored as float32 initializers).

    Returns
    -------
    onnx.ModelProto
        Input ``obs`` float32 ``[batch, 18]``, output ``action`` float32 ``[batch, 2]``
        (``batch`` dynamic); the format tag, version, residual_scale, name and meta (JSON) are
        metadata properties. Checked with ``onnx.checker.check_model``.

    Raises
    ------
    ConfigError
        The ``onnx`` package is not installed.
    """
    try:
        import onnx
        from onnx import TensorProto, helper, numpy_helper
    except ImportError:
        raise ConfigError("--format onnx: needs the onnx package, which is not installed: pip install 'formctl[export]'") from None
    import json

    from formctl import __version__

    f32 = np.float32
    inits = [numpy_helper.from_array(policy.obs_scale.astype(f32), "obs_scale")]
    nodes = [helper.make_node("Mul", [ONNX_INPUT, "obs_scale"], ["scaled"], name="scale_obs")]
    x, last = "scaled", len(policy.weights) - 1
    for k, (w, b) in enumerate(zip(policy.weights, policy.biases)):
        inits += [numpy_helper.from_array(w.astype(f32), f"weight_{k}"), numpy_helper.from_array(b.astype(f32), f"bias_{k}")]
        nodes.append(helper.make_node("Gemm", [x, f"weight_{k}", f"bias_{k}"], [f"affine_{k}"], name=f"layer_{k}", transB=1))
        act, out = ("Tanh", ONNX_OUTPUT) if k == last else ("Relu", f"hidden_{k}")
        nodes.append(helper.make_node(act, [f"affine_{k}"], [out], name=f"{act.lower()}_{k}"))
        x = out
    graph = helper.make_graph(
        nodes, "formctl_residual_actor",
        [helper.make_tensor_value_info(ONNX_INPUT, TensorProto.FLOAT, ["batch", OBS_DIM])],
        [helper.make_tensor_value_info(ONNX_OUTPUT, TensorProto.FLOAT, ["batch", ACT_DIM])],
        initializer=inits,
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", ONNX_OPSET)],
                              producer_name="formctl", producer_version=__version__)
    model.ir_version = _ONNX_IR_VERSION
    model.doc_string = f"formctl residual policy {policy.name!r}: obs [batch, {OBS_DIM}] -> action [batch, {ACT_DIM}] in [-1, 1]"
    helper.set_model_props(model, {
        "format": EXPORT_FORMAT, "version": str(EXPORT_VERSION), "residual_scale": repr(float(policy.residual_scale)),
        "name": policy.name, "meta": json.dumps(policy.meta, sort_keys=True),
    })
    onnx.checker.check_model(model, full_check=True)
    return model


def export_policy(policy_or_path: Any, out: str | Path, format: str | None = None, *, name: str | None = None) -> Path:
    """Write a residual policy as ``.npz`` or ``.onnx``, atomically.

    Parameters
    ----------
    policy_or_path : ResidualPolicy, NumpyPolicy, str or Path
        A policy object, or a policy file (``.pt`` policy or training ``checkpoint.pt``, which
        needs torch; or an ``.npz`` export, e.g. to convert it to ``.onnx``).
    out : str or Path
        Destination; its suffix must be ``.npz`` or ``.onnx`` and agree with ``format``
        (`formctl.rl.exported.load_policy_file` dispatches on it).
    format : str or None
        ``npz`` or ``onnx``; None: from the suffix of ``out``.
    name : str or None
        Corrector name stored in the file (default: the policy's own).

    Returns
    -------
    Path
        ``out``.

    Raises
    ------
    ConfigError
        Unknown format, a suffix that does not match it, a source that is not a residual
        policy, a missing optional package (the message names the flag or extra).
    CheckpointError
        The source file is missing or not a formctl policy.
    """
    out = Path(out)
    fmt = format if format is not None else out.suffix.lower().lstrip(".")
    if fmt not in FORMATS:
        raise ConfigError(f"--format: unknown export format {fmt!r}; choose from {', '.join(FORMATS)}")
    if out.suffix.lower() != f".{fmt}":
        raise ConfigError(f"--out: {out} must end in .{fmt} for --format {fmt} (loaders dispatch on the suffix)")
    source = load_policy_file(policy_or_path) if isinstance(policy_or_path, str | Path) else policy_or_path
    if isinstance(source, OnnxPolicy):
        raise ConfigError("policy: an .onnx policy cannot be re-exported; export from its .pt or .npz")
    policy = to_numpy_policy(source)
    if name is not None:
        policy = NumpyPolicy(policy.weights, policy.biases, policy.obs_scale, policy.residual_scale, name, policy.meta)
    if fmt == "npz":
        return policy.save(out)
    data = onnx_model(policy).SerializeToString()
    with atomic_write(out) as fh:
        fh.write(data)
    return out


def max_residual_difference(reference: Any, other: Any, seeds: Sequence[int] = range(4), spread: float = 1.0) -> float:
    """Largest ``|residual|`` difference of two correctors on random poses of random scenarios.

    Parameters
    ----------
    reference, other : Corrector
        E.g. a torch `ResidualPolicy` and its export.
    seeds : sequence of int
        Scenarios ``formctl.scenario.random_scenario(seed)``, batched; the poses are each
        scenario's start poses plus Gaussian noise (generator seeded with 0).
    spread : float
        Standard deviation of that noise, m and rad.

    Returns
    -------
    float
        ``max |r_reference - r_other|`` over every robot and both inputs (m/s, rad/s).
    """
    from formctl.generators import random_scenario
    from formctl.world import build_world

    world = build_world([random_scenario(int(s)) for s in seeds])
    poses = world.start + np.random.default_rng(0).normal(0.0, spread, world.start.shape)
    zero = np.zeros((*poses.shape[:2], 2))
    return float(np.abs(reference.residual(poses, world, zero) - other.residual(poses, world, zero)).max())
