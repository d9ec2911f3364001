"""Residual policies exported from torch, run without torch: `.npz` (pure numpy) and `.onnx`.

An exported policy is the trained actor ``a = tanh(MLP(obs * obs_scale))`` (ReLU hidden
layers, ``a`` in [-1, 1]) plus the residual bound it was trained with. Both forms satisfy
`formctl.pipeline.Corrector`, so they work wherever a `formctl.rl.residual.ResidualPolicy`
does (``--controller FILE.npz``, ``PipelineSpec(controller="FILE.onnx")``). Files are written
by `formctl.rl.export` (``formctl export``).

The ``.npz`` file (`NPZ_KEYS`; loaded with ``allow_pickle=False``, every key checked):

===================  ===============  ==================================================
key                  shape, dtype     meaning
===================  ===============  ==================================================
``format``           (), str          `EXPORT_FORMAT`
``version``          (), int          `EXPORT_VERSION`
``n_layers``         (), int          number K of affine layers
``weight_<k>``       (out, in), float layer k's weight, torch ``nn.Linear`` layout
                                      (``y = x @ weight.T + bias``); in of layer 0 is 18,
                                      out of layer K-1 is 2
``bias_<k>``         (out,), float    layer k's bias
``obs_scale``        (18,), float     input scaling applied before layer 0
``residual_scale``   (), float        residual bound as a fraction of (v_max, omega_max)
``name``             (), str          corrector name
``meta``             (), str          training provenance as a JSON object
===================  ===============  ==================================================

The ``.onnx`` file holds the same network as a graph with input ``obs`` float32
``[batch, 18]`` and output ``action`` float32 ``[batch, 2]``; the other fields are the model's
metadata properties (`ONNX_METADATA_KEYS`). It runs through onnxruntime (the ``export``
extra), imported only when an ``.onnx`` file is loaded.

This module imports neither torch nor onnxruntime; `load_policy_file` imports torch only for
a ``.pt`` file.
"""

from __future__ import annotations

import json
import zipfile
import zlib
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from formctl.errors import CheckpointError, ConfigError
from formctl.io import atomic_write
from formctl.rl.actions import scale_action
from formctl.rl.observations import OBS_DIM, local_observations
from formctl.world import World

__all__ = [
    "EXPORT_FORMAT",
    "EXPORT_VERSION",
    "ACT_DIM",
    "NPZ_KEYS",
    "ONNX_METADATA_KEYS",
    "ONNX_INPUT",
    "ONNX_OUTPUT",
    "NumpyPolicy",
    "OnnxPolicy",
    "load_policy_file",
]

EXPORT_FORMAT = "formctl-exported-policy"
EXPORT_VERSION = 1
#: Action size per robot: ``(v, omega)``.
ACT_DIM = 2
#: Keys of an ``.npz`` policy besides the per-layer ``weight_<k>`` and ``bias_<k>``.
NPZ_KEYS = ("format", "version", "n_layers", "obs_scale", "residual_scale", "name", "meta")
#: Metadata properties of an ``.onnx`` policy.
ONNX_METADATA_KEYS = ("format", "version", "residual_scale", "name", "meta")
ONNX_INPUT = "obs"
ONNX_OUTPUT = "action"
_DTYPES = ("float32", "float64")


def _layer_problem(weights: Sequence[np.ndarray], biases: Sequence[np.ndarray], obs_scale: np.ndarray) -> tuple[str, str] | None:
    """``(key, what is wrong)`` for the first malformed array of a network, or None."""
    if len(weights) < 1 or len(weights) != len(biases):
        return "n_layers", f"needs as many weights as biases (>= 1), got {len(weights)} and {len(biases)}"
    arrays = [("obs_scale", obs_scale)]
    for k, (w, b) in enumerate(zip(weights, biases)):
        arrays += [(f"weight_{k}", w), (f"bias_{k}", b)]
    for key, a in arrays:
        if not np.issubdtype(a.dtype, np.floating):
            return key, f"must hold floats, got dtype {a.dtype}"
        if not np.isfinite(a).all():
            return key, "holds non-finite values"
    if obs_scale.shape != (OBS_DIM,):
        return "obs_scale", f"shape {obs_scale.shape}, expected ({OBS_DIM},)"
    width = OBS_DIM
    for k, (w, b) in enumerate(zip(weights, biases)):
        last = k == len(weights) - 1
        if w.ndim != 2 or w.shape[1] != width or (last and w.shape[0] != ACT_DIM) or w.shape[0] < 1:
            return f"weight_{k}", f"shape {w.shape}, expected ({ACT_DIM if last else 'width'}, {width})"
        if b.shape != (w.shape[0],):
            return f"bias_{k}", f"shape {b.shape}, expected ({w.shape[0]},)"
        width = w.shape[0]
    return None


def _check_scale(value: float) -> float:
    scale = float(value)
    if not 0.0 < scale <= 1.0:
        raise ValueError(f"must be in (0, 1], got {value!r}")
    return scale


def _scale_and_meta(scale: Any, meta: str, where: str) -> tuple[float, dict[str, Any]]:
    """``residual_scale`` and ``meta`` as stored in a file; errors start with ``where`` (``"FILE: key"``)."""
    try:
        value = _check_scale(float(scale))
    except ValueError as exc:
        raise CheckpointError(f"{where} 'residual_scale' {exc}") from None
    try:
        doc = json.loads(meta)
    except json.JSONDecodeError as exc:
        raise CheckpointError(f"{where} 'meta' is not JSON ({exc})") from None
    if not isinstance(doc, dict):
        raise CheckpointError(f"{where} 'meta' must be a JSON object, got {type(doc).__name__}")
    return value, doc


class _Exported:
    """What both exported forms share: the `Corrector` residual on top of ``action``."""

    name: str
    residual_scale: float
    meta: dict[str, Any]

    def action(self, obs: np.ndarray) -> np.ndarray:
        """Actions of the actor.

        Parameters
        ----------
        obs : ndarray, shape (..., 18)
            Local observations (`formctl.rl.observations.local_observations`).

        Returns
        -------
        ndarray, shape (..., 2), float64
            Actions in [-1, 1].
        """
        obs = np.asarray(obs)
        if obs.shape[-1:] != (OBS_DIM,):
            raise ConfigError(f"{self.name}: observations must have last axis {OBS_DIM}, got shape {obs.shape}")
        return self._forward(obs)

    def _forward(self, obs: np.ndarray) -> np.ndarray:  # pragma: no cover - overridden
        """Actions ``(..., 2)`` float64 of checked observations ``(..., 18)``."""
        raise NotImplementedError

    def residual(self, poses: np.ndarray, world: World, u_guide: np.ndarray | None) -> np.ndarray:
        """The residual of every robot, from its own local observation.

        Parameters
        ----------
        poses : ndarray, shape (B, N, 3)
            ``[x, y, theta]`` (m, rad).
        world : World
            The batch of scenarios (formations, goals, obstacles, input bounds).
        u_guide : ndarray, shape (B, N, 2), or None
            The guidance controls (unused; part of the `Corrector` protocol).

        Returns
        -------
        ndarray, shape (B, N, 2), float64
            ``(v, omega)`` residual in m/s and rad/s, bounded by ``residual_scale * (v_max, omega_max)``.
        """
        return scale_action(self.action(local_observations(poses, world)), world, self.residual_scale)


class NumpyPolicy(_Exported):
    """The actor as numpy arrays: ``a = tanh(L_K(relu(... relu(L_1(obs * obs_scale)))))``.

    Parameters
    ----------
    weights : sequence of ndarray, each shape (out, in)
        Affine layer weights in torch ``nn.Linear`` layout; the first takes 18 inputs, the last
        gives 2 outputs.
    biases : sequence of ndarray, each shape (out,)
        Affine layer biases.
    obs_scale : ndarray, shape (18,)
        Input scaling (`formctl.rl.observations.OBS_SCALE` for formctl-trained actors).
    residual_scale : float
        Residual bound as a fraction of ``(v_max, omega_max)``, in (0, 1].
    name : str
        Corrector name.
    meta : dict or None
        Provenance (JSON-serialisable).
    dtype : str
        Arithmetic of the forward pass: ``float32`` (the precision the actor was trained in,
        the default) or ``float64``.

    Raises
    ------
    ConfigError
        Malformed arrays (the message names the key), a bound outside (0, 1], an unknown dtype.
    """

    def __init__(
        self,
        weights: Sequence[np.ndarray],
        biases: Sequence[np.ndarray],
        obs_scale: np.ndarray,
        residual_scale: float = 1.0,
        name: str = "residual",
        meta: dict[str, Any] | None = None,
        dtype: str = "float32",
    ) -> None:
        weights = [np.asarray(w) for w in weights]
        biases = [np.asarray(b) for b in biases]
        obs_scale = np.asarray(obs_scale)
        problem = _layer_problem(weights, biases, obs_scale)
        if problem is not None:
            raise ConfigError(f"NumpyPolicy: {problem[0]}: {problem[1]}")
        if dtype not in _DTYPES:
            raise ConfigError(f"NumpyPolicy: dtype must be one of {', '.join(_DTYPES)}, got {dtype!r}")
        try:
            self.residual_scale = _check_scale(residual_scale)
        except ValueError as exc:
            raise ConfigError(f"NumpyPolicy: residual_scale {exc}") from None
        self.weights, self.biases, self.obs_scale = weights, biases, obs_scale
        self.name, self.meta, self.dtype = str(name), dict(meta or {}), dtype
        # Forward-pass copies: transposed, contiguous, in the arithmetic dtype.
        self._wt = [np.ascontiguousarray(w.T, dtype=dtype) for w in weights]
        self._b = [b.astype(dtype) for b in biases]
        self._scale = obs_scale.astype(dtype)

    @property
    def hidden(self) -> tuple[int, ...]:
        """Hidden layer widths."""
        return tuple(w.shape[0] for w in self.weights[:-1])

    def _forward(self, obs: np.ndarray) -> np.ndarray:
        x = obs.astype(self.dtype) * self._scale
        last = len(self._wt) - 1
        for k, (wt, b) in enumerate(zip(self._wt, self._b)):
            x = x @ wt + b
            if k < last:
                np.maximum(x, 0, out=x)
        return np.tanh(x).astype(np.float64)

    def to_arrays(self) -> dict[str, np.ndarray]:
        """The ``.npz`` payload (see the module docstring for the keys)."""
        arrays: dict[str, np.ndarray] = {
            "format": np.array(EXPORT_FORMAT), "version": np.array(EXPORT_VERSION),
            "n_layers": np.array(len(self.weights)), "obs_scale": self.obs_scale,
            "residual_scale": np.array(self.residual_scale, np.float64), "name": np.array(self.name),
            "meta": np.array(json.dumps(self.meta, sort_keys=True)),
        }
        for k, (w, b) in enumerate(zip(self.weights, self.biases)):
            arrays[f"weight_{k}"], arrays[f"bias_{k}"] = w, b
        return arrays

    def save(self, path: str | Path) -> Path:
        """Write the policy as an uncompressed ``.npz`` file, atomically.

        Parameters
        ----------
        path : str or Path
            Destination (conventionally ending in ``.npz``).

        Returns
        -------
        Path
            ``path``.
        """
        path = Path(path)
        with atomic_write(path) as fh:
            np.savez(fh, **self.to_arrays())
        return path

    @classmethod
    def load(cls, path: str | Path, name: str | None = None, dtype: str = "float32") -> NumpyPolicy:
        """Read an ``.npz`` policy, checking every key.

        Parameters
        ----------
        path : str or Path
            The ``.npz`` file.
        name : str or None
            Corrector name (default: the one stored in the file).
        dtype : str
            ``float32`` or ``float64`` forward pass.

        Returns
        -------
        NumpyPolicy

        Raises
        ------
        CheckpointError
            Missing, truncated or corrupt file; pickled content; wrong format tag or version; a
            missing, unexpected, malformed or non-finite key. The message names the file and key.
        """
        path = Path(path)
        data = _read_npz(path)

        def scalar(key: str, kind: type) -> Any:
            a = data.get(key)
            if a is None:
                raise CheckpointError(f"{path}: missing key {key!r}")
            if a.shape != () or not isinstance(a.item(), kind) or isinstance(a.item(), bool):
                raise CheckpointError(f"{path}: key {key!r} must be a scalar {kind.__name__}, got {a.dtype} {a.shape}")
            return a.item()

        tag = scalar("format", str)
        if tag != EXPORT_FORMAT:
            raise CheckpointError(f"{path}: key 'format' is {tag!r}, not a formctl exported policy ({EXPORT_FORMAT!r})")
        version = scalar("version", int)
        if version != EXPORT_VERSION:
            raise CheckpointError(f"{path}: key 'version' is {version}, this formctl reads {EXPORT_VERSION}")
        n = scalar("n_layers", int)
        if not 1 <= n <= 64:
            raise CheckpointError(f"{path}: key 'n_layers' must be in [1, 64], got {n}")
        expected = {*NPZ_KEYS, *(f"{kind}_{k}" for k in range(n) for kind in ("weight", "bias"))}
        missing, extra = sorted(expected - set(data)), sorted(set(data) - expected)
        if missing:
            raise CheckpointError(f"{path}: missing key {missing[0]!r}")
        if extra:
            raise CheckpointError(f"{path}: unexpected key {extra[0]!r}")
        weights = [data[f"weight_{k}"] for k in range(n)]
        biases = [data[f"bias_{k}"] for k in range(n)]
        problem = _layer_problem(weights, biases, data["obs_scale"])
        if problem is not None:
            raise CheckpointError(f"{path}: key {problem[0]!r} {problem[1]}")
        scale, meta = _scale_and_meta(scalar("residual_scale", float), scalar("meta", str), f"{path}: key")
        stored_name = scalar("name", str)
        return cls(weights, biases, data["obs_scale"], scale, name or stored_name, meta, dtype)


def _read_npz(path: Path) -> dict[str, np.ndarray]:
    """Every array of ``path``, read eagerly without pickle; `CheckpointError` on anything else."""
    if not path.is_file():
        raise CheckpointError(f"{path}: no such policy file")
    with open(path, "rb") as fh:
        head = fh.read(6)
    if head.startswith(b"\x80"):  # the pickle PROTO opcode (protocols 2-5)
        raise CheckpointError(f"{path}: refused, it needs pickle to load (exported policies never do)")
    if not head.startswith((b"PK\x03\x04", b"PK\x05\x06")):
        kind = "a single .npy array" if head == b"\x93NUMPY" else "not a zip archive"
        raise CheckpointError(f"{path}: not a readable .npz file ({kind})")
    try:
        with np.load(path, allow_pickle=False) as z:
            return {key: z[key] for key in z.files}
    except ValueError as exc:
        if "pickle" in str(exc):  # an object array inside the archive
            raise CheckpointError(f"{path}: refused, it needs pickle to load (exported policies never do)") from None
        raise CheckpointError(f"{path}: not a readable .npz file ({exc})") from None
    except (OSError, EOFError, zipfile.BadZipFile, zlib.error, KeyError, RuntimeError) as exc:
        first = (str(exc).splitlines() or [type(exc).__name__])[0]
        raise CheckpointError(f"{path}: not a readable .npz file ({type(exc).__name__}: {first})") from None


def _onnxruntime() -> Any:
    try:
        import onnxruntime
    except ImportError:
        raise ConfigError(
            "onnx policies need onnxruntime, which is not installed: pip install 'formctl[export]' "
            "(or use the .npz export, which needs numpy only)"
        ) from None
    return onnxruntime


class OnnxPolicy(_Exported):
    """The actor as an ONNX graph run by onnxruntime (CPU).

    Build one with `OnnxPolicy.load`; the graph maps ``obs`` float32 ``[batch, 18]`` to
    ``action`` float32 ``[batch, 2]`` in [-1, 1].

    Parameters
    ----------
    session : onnxruntime.InferenceSession
        The loaded graph.
    residual_scale : float
        Residual bound as a fraction of ``(v_max, omega_max)``, in (0, 1].
    name : str
        Corrector name.
    meta : dict or None
        Provenance.
    """

    def __init__(self, session: Any, residual_scale: float = 1.0, name: str = "residual",
                 meta: dict[str, Any] | None = None) -> None:
        self.session = session
        self.residual_scale = float(residual_scale)
        self.name, self.meta = str(name), dict(meta or {})

    def _forward(self, obs: np.ndarray) -> np.ndarray:
        flat = np.ascontiguousarray(obs.reshape(-1, OBS_DIM), dtype=np.float32)
        (out,) = self.session.run([ONNX_OUTPUT], {ONNX_INPUT: flat})
        return np.asarray(out, np.float64).reshape(*obs.shape[:-1], ACT_DIM)

    @classmethod
    def load(cls, path: str | Path, name: str | None = None, threads: int = 1) -> OnnxPolicy:
        """Read an ``.onnx`` policy written by `formctl.rl.export.export_policy`.

        Parameters
        ----------
        path : str or Path
            The ``.onnx`` file.
        name : str or None
            Corrector name (default: the one stored in the file).
        threads : int
            onnxruntime intra-op threads (1: small networks gain nothing from more).

        Returns
        -------
        OnnxPolicy

        Raises
        ------
        ConfigError
            onnxruntime is not installed.
        CheckpointError
            Missing or unreadable file, wrong or missing metadata (the message names the key),
            an input/output other than ``obs [batch, 18]`` / ``action [batch, 2]``, a graph
            that gives non-finite actions.
        """
        path = Path(path)
        ort = _onnxruntime()
        if not path.is_file():
            raise CheckpointError(f"{path}: no such policy file")
        opts = ort.SessionOptions()
        opts.intra_op_num_threads = opts.inter_op_num_threads = int(threads)
        opts.log_severity_level = 3
        try:
            session = ort.InferenceSession(str(path), sess_options=opts, providers=["CPUExecutionProvider"])
        except Exception as exc:  # noqa: BLE001 - onnxruntime raises its own (untyped) errors on junk
            first = (str(exc).splitlines() or [type(exc).__name__])[0]
            raise CheckpointError(f"{path}: not a readable ONNX model ({type(exc).__name__}: {first})") from None
        props = dict(session.get_modelmeta().custom_metadata_map)
        for key in ONNX_METADATA_KEYS:
            if key not in props:
                raise CheckpointError(f"{path}: missing metadata key {key!r}")
        if props["format"] != EXPORT_FORMAT:
            raise CheckpointError(f"{path}: metadata 'format' is {props['format']!r}, not {EXPORT_FORMAT!r}")
        if props["version"] != str(EXPORT_VERSION):
            raise CheckpointError(f"{path}: metadata 'version' is {props['version']!r}, this formctl reads {EXPORT_VERSION}")
        scale, meta = _scale_and_meta(props["residual_scale"], props["meta"], f"{path}: metadata")
        _check_io(path, session.get_inputs(), ONNX_INPUT, OBS_DIM)
        _check_io(path, session.get_outputs(), ONNX_OUTPUT, ACT_DIM)
        policy = cls(session, scale, name or props["name"], meta)
        probe = policy.action(np.zeros((1, OBS_DIM), np.float32))
        if probe.shape != (1, ACT_DIM) or not np.isfinite(probe).all() or np.abs(probe).max() > 1.0:
            raise CheckpointError(f"{path}: the graph does not give finite actions in [-1, 1] of shape [batch, {ACT_DIM}]")
        return policy


def _check_io(path: Path, args: Sequence[Any], name: str, width: int) -> None:
    """Refuse a graph whose inputs/outputs are not exactly ``name`` float32 ``[batch, width]``."""
    if len(args) != 1 or args[0].name != name:
        raise CheckpointError(f"{path}: the graph must have one {name!r} tensor, got {[a.name for a in args]}")
    shape, kind = list(args[0].shape), args[0].type
    if kind != "tensor(float)" or len(shape) != 2 or shape[1] != width:
        raise CheckpointError(f"{path}: {name!r} must be float32 [batch, {width}], got {kind} {shape}")


def load_policy_file(path: str | Path, name: str | None = None) -> Any:
    """A corrector from a policy file, by suffix: ``.npz``, ``.onnx``, anything else torch.

    ``.npz`` and ``.onnx`` are read here without torch; any other file (a ``.pt`` policy or a
    training ``checkpoint.pt``) goes to `formctl.rl.residual.load_corrector`, which imports
    torch. This is the loader behind ``--controller PATH`` (`formctl.registry.CHECKPOINT_LOADER`).

    Parameters
    ----------
    path : str or Path
        The policy file.
    name : str or None
        Corrector name (default: the file's own).

    Returns
    -------
    NumpyPolicy, OnnxPolicy or ResidualPolicy

    Raises
    ------
    CheckpointError
        The file is missing, corrupt or not a formctl policy.
    ConfigError
        The runtime the file needs (onnxruntime, torch) is not installed.
    """
    path = Path(path)
    suffix = path.suffix.lower()
    if suffix == ".npz":
        return NumpyPolicy.load(path, name)
    if suffix == ".onnx":
        return OnnxPolicy.load(path, name)
    try:
        from formctl.rl.residual import load_corrector
    except ModuleNotFoundError as exc:
        if exc.name != "torch":
            raise
        raise ConfigError(
            f"{path}: a torch policy file needs torch (pip install 'formctl[rl]'); "
            "or export it once with `formctl export POLICY --format npz --out FILE.npz` and use the .npz"
        ) from None
    return load_corrector(path, name)

