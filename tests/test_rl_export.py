"""Exported residual policies (.npz, .onnx): agreement with torch, runs without torch, strict loading, CLI."""

import json
import os
import pickle
import subprocess
import sys

import numpy as np
import pytest
import torch

from formctl.builder import PipelineSpec, build_pipeline
from formctl.cli import main
from formctl.errors import CheckpointError, ConfigError
from formctl.generators import random_scenario
from formctl.registry import CHECKPOINT_LOADER
from formctl.rl.export import export_policy, max_residual_difference, to_numpy_policy
from formctl.rl.exported import EXPORT_FORMAT, NumpyPolicy, OnnxPolicy, load_policy_file
from formctl.rl.observations import local_observations
from formctl.rl.residual import (
    ResidualPolicy,
    load_shipped_ddpg,
    load_shipped_td3,
    load_shipped_td3_virtual,
    shipped_path,
)
from formctl.simulator import simulate
from formctl.world import build_world

TOL = 1e-5
#: A closed loop amplifies float32 rounding: over 50 steps the v2 TD3 policy's poses drift apart by
#: up to 1e-4 m (docs/rl.md); a wrong layer, scale or bound moves them by centimetres.
LOOP_TOL = 1e-3
SHIPPED = {"residual-td3": load_shipped_td3, "residual-ddpg": load_shipped_ddpg,
           "residual-td3-virtual": load_shipped_td3_virtual}
#: Training-like, held-out and paper-sized scenarios; poses are the starts plus 1.5 m/rad noise.
SEEDS = (0, 1, 2, 10000, 10001, 10002)
POSE_SEED, POSE_SPREAD = 7, 1.5


def _have_onnx() -> bool:
    try:
        import onnx  # noqa: F401
        import onnxruntime  # noqa: F401
    except ImportError:
        return False
    return True


FORMATS = ("npz", "onnx")


def _poses_and_world():
    world = build_world([random_scenario(s) for s in SEEDS])
    poses = world.start + np.random.default_rng(POSE_SEED).normal(0.0, POSE_SPREAD, world.start.shape)
    return poses, world


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    """Every shipped policy exported in every available format, with its torch residuals."""
    folder = tmp_path_factory.mktemp("exported")
    poses, world = _poses_and_world()
    files, torch_res = {}, {}
    for name, loader in SHIPPED.items():
        pol = loader()
        torch_res[name] = pol.residual(poses, world, None)
        for fmt in FORMATS if _have_onnx() else ("npz",):
            files[name, fmt] = export_policy(pol, folder / f"{name}.{fmt}")
    return {"folder": folder, "files": files, "torch": torch_res, "poses": poses, "world": world}


def _onnx(fmt):
    if fmt == "onnx":
        pytest.importorskip("onnx")
        pytest.importorskip("onnxruntime")


@pytest.mark.parametrize("fmt", ["npz", "npz-float64", "onnx"])
@pytest.mark.parametrize("name", list(SHIPPED))
def test_exported_residual_matches_torch(exported, name, fmt):
    _onnx(fmt)
    path = exported["files"][name, fmt.split("-")[0]]
    pol = NumpyPolicy.load(path, dtype="float64") if fmt == "npz-float64" else load_policy_file(path)
    poses, world = exported["poses"], exported["world"]
    ref = exported["torch"][name]
    got = pol.residual(poses, world, np.zeros_like(ref))
    assert got.shape == ref.shape == (len(SEEDS), world.n_robots, 2) and got.dtype == np.float64
    assert np.abs(ref).max() > 0.05  # the comparison is not between two near-zero residuals
    np.testing.assert_allclose(got, ref, rtol=0, atol=TOL)
    assert pol.name == name and pol.residual_scale == 1.0 and pol.meta["algo"] in ("td3", "ddpg")
    torch_action = SHIPPED[name]().action(poses, world)
    np.testing.assert_allclose(pol.action(local_observations(poses, world)), torch_action, rtol=0, atol=TOL)


def test_numpy_policy_is_the_torch_actor_on_any_batch_shape():
    pol = load_shipped_td3()
    npol = to_numpy_policy(pol)
    assert npol.hidden == (128, 128)
    obs = np.random.default_rng(0).normal(0, 5, (3, 4, 5, 18)).astype(np.float32)
    with torch.no_grad():
        ref = pol.actor(torch.from_numpy(obs)).double().numpy()
    # TOL, not less: float32 sums of 128 terms in another order (torch's CPU kernels depend on the
    # vector units; without AVX-512 two of these 120 entries differ by 1.2e-6)
    np.testing.assert_allclose(npol.action(obs), ref, rtol=0, atol=TOL)
    assert npol.action(obs[0, 0, 0]).shape == (2,)
    with pytest.raises(ConfigError, match="last axis 18"):
        npol.action(obs[..., :17])


NO_TORCH = """
import sys
sys.modules["torch"] = None  # any `import torch` now raises ModuleNotFoundError
import json, numpy as np
from formctl.registry import CHECKPOINT_LOADER, load_target
from formctl.generators import random_scenario
from formctl.world import build_world
args = json.loads(sys.argv[1])
world = build_world([random_scenario(s) for s in args["seeds"]])
poses = world.start + np.random.default_rng(args["pose_seed"]).normal(0.0, args["spread"], world.start.shape)
out = {}
for key, path in args["files"].items():
    pol = load_target(CHECKPOINT_LOADER, "--controller", path=path)
    out[key] = pol.residual(poses, world, np.zeros((*poses.shape[:2], 2)))
try:
    load_target(CHECKPOINT_LOADER, "--controller", path=args["pt"])
except Exception as exc:
    print("pt:", type(exc).__name__, exc)
np.savez(args["out"], **out)
loaded = sorted(m for m, mod in sys.modules.items() if mod is not None and m.split(".")[0] == "torch")
print("torch modules:", loaded)
"""


def test_exported_files_run_in_a_process_without_torch(exported, tmp_path):
    files = {f"{name}|{fmt}": str(path) for (name, fmt), path in exported["files"].items()}
    args = {"seeds": list(SEEDS), "pose_seed": POSE_SEED, "spread": POSE_SPREAD, "files": files,
            "pt": str(shipped_path("td3")), "out": str(tmp_path / "res.npz")}
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([os.getcwd(), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.run([sys.executable, "-c", NO_TORCH, json.dumps(args)], capture_output=True, text=True,
                          env=env, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "torch modules: []" in proc.stdout
    assert "pt: ConfigError" in proc.stdout and "needs torch" in proc.stdout  # a .pt file says what it needs
    with np.load(tmp_path / "res.npz") as res:
        assert sorted(res.files) == sorted(files)
        for key in res.files:
            np.testing.assert_allclose(res[key], exported["torch"][key.split("|")[0]], rtol=0, atol=TOL, err_msg=key)


@pytest.mark.parametrize("fmt", FORMATS)
def test_closed_loop_rollout_matches_the_pt_policy(exported, fmt):
    _onnx(fmt)
    world = build_world([random_scenario(s) for s in (3, 10000)])
    ref = simulate(world, build_pipeline(PipelineSpec(controller=str(shipped_path("td3")))), horizon=50)
    spec = PipelineSpec(controller=str(exported["files"]["residual-td3", fmt]))
    pipe = build_pipeline(spec)
    assert isinstance(pipe.corrector, NumpyPolicy if fmt == "npz" else OnnxPolicy)
    got = simulate(world, pipe, horizon=50)
    assert got.poses.shape == ref.poses.shape and got.poses.shape[1] == 51
    assert np.abs(ref.poses[:, -1] - ref.poses[:, 0]).max() > 1.0  # the robots moved
    np.testing.assert_allclose(got.poses[:, 1], ref.poses[:, 1], rtol=0, atol=TOL)  # one step: the call's error
    np.testing.assert_allclose(got.poses, ref.poses, rtol=0, atol=LOOP_TOL)


def test_checkpoint_loader_is_the_torch_free_dispatcher_and_still_reads_pt():
    assert CHECKPOINT_LOADER == "formctl.rl.exported:load_policy_file"
    assert isinstance(load_policy_file(shipped_path("ddpg")), ResidualPolicy)


# ---- strict loading ------------------------------------------------------------------------


def _arrays(exported):
    with np.load(exported["files"]["residual-td3", "npz"]) as z:
        return {k: z[k] for k in z.files}


def _without(d, key):
    return {k: v for k, v in d.items() if k != key}


def _nan_weight(d):
    w = d["weight_1"].copy()
    w[3, 4] = np.nan
    return {**d, "weight_1": w}


MUTATIONS = {
    "wrong tag": (lambda d: {**d, "format": np.array("formctl-residual-policy")}, "'format'"),
    "wrong version": (lambda d: {**d, "version": np.array(2)}, "'version'"),
    "missing obs_scale": (lambda d: _without(d, "obs_scale"), "missing key 'obs_scale'"),
    "missing bias": (lambda d: _without(d, "bias_2"), "missing key 'bias_2'"),
    "missing tag": (lambda d: _without(d, "format"), "missing key 'format'"),
    "extra key": (lambda d: {**d, "weight_9": d["weight_0"]}, "unexpected key 'weight_9'"),
    "transposed weight": (lambda d: {**d, "weight_1": d["weight_1"][:, :64]}, "'weight_1'"),
    "wrong output": (lambda d: {**d, "weight_2": d["weight_2"][:1], "bias_2": d["bias_2"][:1]}, "'weight_2'"),
    "short obs_scale": (lambda d: {**d, "obs_scale": d["obs_scale"][:17]}, "'obs_scale'"),
    "nan weight": (_nan_weight, "'weight_1' holds non-finite"),
    "inf scale": (lambda d: {**d, "obs_scale": np.full(18, np.inf, np.float32)}, "'obs_scale' holds non-finite"),
    "int weights": (lambda d: {**d, "bias_0": d["bias_0"].astype(int)}, "'bias_0' must hold floats"),
    "bad residual_scale": (lambda d: {**d, "residual_scale": np.array(3.0)}, "'residual_scale'"),
    "n_layers mismatch": (lambda d: {**d, "n_layers": np.array(2)}, "unexpected key 'bias_2'"),
    "meta not json": (lambda d: {**d, "meta": np.array("{oops")}, "'meta' is not JSON"),
    "name not a string": (lambda d: {**d, "name": np.array(5)}, "'name' must be a scalar str"),
}


@pytest.mark.parametrize("case", list(MUTATIONS))
def test_malformed_npz_is_refused_naming_file_and_key(exported, tmp_path, case):
    mutate, message = MUTATIONS[case]
    path = tmp_path / "bad.npz"
    np.savez(path, **mutate(_arrays(exported)))
    with pytest.raises(CheckpointError, match="bad.npz") as info:
        load_policy_file(path)
    assert message in str(info.value)


def test_corrupt_truncated_and_pickled_npz_are_refused(exported, tmp_path):
    good = exported["files"]["residual-td3", "npz"].read_bytes()
    (tmp_path / "trunc.npz").write_bytes(good[: len(good) // 2])
    (tmp_path / "junk.npz").write_bytes(b"\x00not a zip at all")
    (tmp_path / "empty.npz").write_bytes(b"")
    for f in ("trunc.npz", "junk.npz", "empty.npz"):
        with pytest.raises(CheckpointError, match=f):
            load_policy_file(tmp_path / f)
    np.savez(tmp_path / "objects.npz", **{**_arrays(exported), "meta": np.array([{"evil": 1}], dtype=object)})
    with pytest.raises(CheckpointError, match="objects.npz: refused, it needs pickle"):
        load_policy_file(tmp_path / "objects.npz")
    (tmp_path / "pickle.npz").write_bytes(pickle.dumps({"format": EXPORT_FORMAT}))
    with pytest.raises(CheckpointError, match="pickle.npz: refused, it needs pickle"):
        load_policy_file(tmp_path / "pickle.npz")
    np.save(tmp_path / "single.npy", np.zeros(3))
    (tmp_path / "single.npy").rename(tmp_path / "single.npz")
    with pytest.raises(CheckpointError, match="single.npz"):
        load_policy_file(tmp_path / "single.npz")
    with pytest.raises(CheckpointError, match="no such policy file"):
        load_policy_file(tmp_path / "missing.npz")


def test_numpy_policy_constructor_validates():
    good = to_numpy_policy(load_shipped_td3())
    with pytest.raises(ConfigError, match="weight_0"):
        NumpyPolicy([good.weights[0][:, :5], *good.weights[1:]], good.biases, good.obs_scale)
    with pytest.raises(ConfigError, match="residual_scale"):
        NumpyPolicy(good.weights, good.biases, good.obs_scale, residual_scale=0.0)
    with pytest.raises(ConfigError, match="dtype"):
        NumpyPolicy(good.weights, good.biases, good.obs_scale, dtype="float16")


def test_onnx_graph_is_plain_ops_with_a_dynamic_batch(exported):
    onnx = pytest.importorskip("onnx")
    model = onnx.load(str(exported["files"]["residual-td3", "onnx"]))
    assert [n.op_type for n in model.graph.node] == ["Mul", "Gemm", "Relu", "Gemm", "Relu", "Gemm", "Tanh"]
    (inp,), (out,) = model.graph.input, model.graph.output
    dims = [d.dim_param or d.dim_value for d in inp.type.tensor_type.shape.dim]
    assert inp.name == "obs" and dims == ["batch", 18] and inp.type.tensor_type.elem_type == onnx.TensorProto.FLOAT
    assert out.name == "action" and [d.dim_param or d.dim_value for d in out.type.tensor_type.shape.dim] == ["batch", 2]
    props = {p.key: p.value for p in model.metadata_props}
    assert props["format"] == EXPORT_FORMAT and props["name"] == "residual-td3" and json.loads(props["meta"])["algo"] == "td3"


def test_bad_onnx_files_are_refused(exported, tmp_path):
    onnx = pytest.importorskip("onnx")
    pytest.importorskip("onnxruntime")
    (tmp_path / "junk.onnx").write_bytes(b"\x08\x07junk")
    with pytest.raises(CheckpointError, match="junk.onnx: not a readable ONNX model"):
        load_policy_file(tmp_path / "junk.onnx")
    model = onnx.load(str(exported["files"]["residual-td3", "onnx"]))
    for key, value, message in (("format", "something-else", "'format'"), ("residual_scale", "7", "'residual_scale'")):
        m = onnx.ModelProto()
        m.CopyFrom(model)
        for p in m.metadata_props:
            if p.key == key:
                p.value = value
        onnx.save(m, str(tmp_path / f"{key}.onnx"))
        with pytest.raises(CheckpointError, match=message):
            load_policy_file(tmp_path / f"{key}.onnx")
    del model.metadata_props[:]
    onnx.save(model, str(tmp_path / "bare.onnx"))
    with pytest.raises(CheckpointError, match="bare.onnx: missing metadata key 'format'"):
        load_policy_file(tmp_path / "bare.onnx")


def test_export_refuses_bad_targets(exported, tmp_path):
    pol = load_shipped_ddpg()
    with pytest.raises(ConfigError, match="--format: unknown"):
        export_policy(pol, tmp_path / "p.txt")
    with pytest.raises(ConfigError, match="--out: .* must end in .onnx"):
        export_policy(pol, tmp_path / "p.npz", "onnx")
    with pytest.raises(ConfigError, match="not an exportable"):
        export_policy(object(), tmp_path / "p.npz")
    renamed = export_policy(exported["files"]["residual-td3", "npz"], tmp_path / "q.npz", name="mine")
    assert NumpyPolicy.load(renamed).name == "mine"
    assert max_residual_difference(load_shipped_td3(), NumpyPolicy.load(renamed)) < TOL


# ---- command line -----------------------------------------------------------------------------


@pytest.mark.parametrize("fmt", FORMATS)
def test_cli_export_writes_a_loadable_file(tmp_path, capsys, fmt):
    _onnx(fmt)
    out = tmp_path / f"td3v.{fmt}"
    assert main(["export", "residual-td3-virtual", "--format", fmt, "--out", str(out)]) == 0
    assert out.is_file() and load_policy_file(out).name == "residual-td3-virtual"
    assert "max |residual difference|" in capsys.readouterr().out
    assert main(["export", str(shipped_path("ddpg")), "--out", str(tmp_path / "ddpg.npz")]) == 0
    assert NumpyPolicy.load(tmp_path / "ddpg.npz").meta["algo"] == "ddpg"


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["export", "residual-nope", "--out", "{d}/a.npz"], "policy: 'residual-nope' is neither"),
        (["export", "random", "--out", "{d}/a.npz"], "policy: 'random' is not a trained residual policy"),
        (["export", "residual-td3", "--out", "{d}/a.npz", "--format", "onnx"], "--out:"),
        (["export", "residual-td3", "--out", "{d}/a.pdf"], "--format: unknown export format 'pdf'"),
        (["export", "residual-td3", "--out", "{d}/exists.npz"], "--out: {d}/exists.npz already exists"),
        (["export", "{d}/exists.npz", "--out", "{d}/b.npz"], "exists.npz: not a readable .npz"),
    ],
)
def test_cli_export_bad_input_exit_2_one_line(tmp_path, capsys, argv, message):
    (tmp_path / "exists.npz").write_bytes(b"junk")
    argv = [a.replace("{d}", str(tmp_path)) for a in argv]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert message.replace("{d}", str(tmp_path)) in err and err.count("\n") == 1, err


def test_cli_export_bad_format_choice_exit_2(tmp_path, capsys):
    with pytest.raises(SystemExit) as info:
        main(["export", "residual-td3", "--format", "pdf", "--out", str(tmp_path / "a.pdf")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "--format" in err and err.count("\n") == 1
