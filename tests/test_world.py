"""`World.from_arrays` and `load_world`: the same worlds as `build_world`, validated like TOML."""

from dataclasses import fields

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from formctl import World, load_world
from formctl.builder import PipelineSpec, build_pipeline
from formctl.errors import ConfigError, StateError
from formctl.generators import paper_scenario, random_scenario
from formctl.scenario import FormationSpec, scenario_to_toml
from formctl.simulator import simulate
from formctl.world import build_world


def assert_same_world(a: World, b: World) -> None:
    for f in fields(World):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if f.name == "formations":
            for g in ("offsets", "group", "onehot", "counts", "starts"):
                np.testing.assert_array_equal(getattr(x, g), getattr(y, g), err_msg=g)
                assert getattr(x, g).dtype == getattr(y, g).dtype, g
            assert x.names == y.names
        elif isinstance(x, np.ndarray):
            assert x.shape == y.shape and x.dtype == y.dtype, f.name
            np.testing.assert_array_equal(x, y, err_msg=f.name)
        else:
            assert x == y and type(x) is type(y), f.name


def arrays_of(world: World, env: int | None = 0) -> dict:
    """The keyword arguments of `World.from_arrays` that describe ``world`` (one environment or all)."""
    fs = world.formations
    pick = (lambda a: a[env]) if env is not None else (lambda a: a)
    return dict(
        offsets=[fs.offsets[fs.group == m] for m in range(fs.n_formations)],
        goals=pick(world.goals),
        obstacles=pick(world.obstacles),
        start=pick(world.start),
        workspace=tuple(world.workspace),
        dt=world.dt,
        v_max=world.v_max,
        omega_max=world.omega_max,
        robot_radius=world.robot_radius,
        d_min=world.d_min,
        d_safe=world.d_safe,
        d_group=world.d_group,
        goal_radius=world.goal_radius,
        horizon=world.horizon,
        names=world.names if env is None else world.names[env : env + 1],
        formation_names=fs.names,
    )


@given(st.integers(0, 10_000))
def test_from_arrays_equals_build_world(seed):
    ref = build_world(random_scenario(seed))
    assert_same_world(World.from_arrays(**arrays_of(ref)), ref)


@given(st.lists(st.integers(0, 10_000), min_size=2, max_size=4))
def test_from_arrays_batched_equals_build_world(seeds):
    ref = build_world([random_scenario(s) for s in seeds])
    assert_same_world(World.from_arrays(**arrays_of(ref, env=None)), ref)


def test_shared_geometry_is_broadcast_over_the_batch():
    ref = build_world([paper_scenario()] * 3)
    kw = arrays_of(ref, env=None)
    kw["obstacles"] = ref.obstacles[0]  # (L, 3), shared by the three environments
    assert_same_world(World.from_arrays(**kw), ref)


def test_load_world_matches_build_world(tmp_path):
    assert_same_world(load_world("paper"), build_world(paper_scenario()))
    assert_same_world(load_world("random:5"), build_world(random_scenario(5)))
    path = tmp_path / "s.toml"
    path.write_text(scenario_to_toml(random_scenario(3)))
    assert_same_world(load_world(path), build_world(random_scenario(3)))
    with pytest.raises(ConfigError, match="no such file, and not a preset"):
        load_world(tmp_path / "missing.toml")


def test_offsets_are_centred_like_toml_offsets():
    slots = [[0.0, 0.0], [1.0, 0.0], [0.0, 1.0]]
    w = World.from_arrays(offsets=[slots], goals=[[5.0, 5.0]], workspace=(-10, 10, -10, 10), dt=0.2, v_max=1.4,
                          omega_max=2.2)
    np.testing.assert_array_equal(w.formations.offsets, FormationSpec(start=(0, 0), goal=(1, 1), offsets=slots).template())
    assert w.formations.names == ("formation0",) and w.names == ()


def test_without_start_simulate_needs_the_poses():
    ref = build_world(paper_scenario())
    kw = arrays_of(ref)
    del kw["start"]
    w = World.from_arrays(**kw)
    assert w.start.shape == ref.start.shape and np.isnan(w.start).all()
    pipeline = build_pipeline(PipelineSpec())
    with pytest.raises(StateError, match="start pose"):
        simulate(w, pipeline, horizon=3)
    got = simulate(w, pipeline, horizon=3, start=ref.start, record=True)
    want = simulate(ref, pipeline, horizon=3, record=True)
    np.testing.assert_array_equal(got.poses, want.poses)


def _paper_kwargs(**edit):
    kw = arrays_of(build_world(paper_scenario()))
    kw.update(edit)
    return kw


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        ({"goals": np.zeros((2, 2))}, r"^goals: expected shape \(3, 2\) or \(B, 3, 2\), got \(2, 2\)"),
        ({"start": np.zeros((12, 2))}, r"^start: expected shape \(12, 3\)"),
        ({"obstacles": np.zeros((3, 2))}, r"^obstacles: expected shape \(L, 3\)"),
        ({"offsets": [[[0.0, 0.0, 0.0]], [[0.0, 0.0]], [[0.0, 0.0]]]}, r"^offsets\[0\]: offsets must be a list of \[x, y\]"),
        ({"offsets": []}, r"^offsets: expected a non-empty list"),
        ({"workspace": (-10, 10, -10)}, r"^workspace: expected a list of 4 numbers"),
        ({"goals": [[6.5, 6.0], [6.5, np.nan], [-7.0, -1.0]]}, r"^goals\[1\]\[1\]: expected a finite number, got nan"),
        ({"start": np.full((12, 3), np.inf)}, r"^start\[0\]\[0\]: expected a finite number"),
        ({"v_max": float("nan")}, r"^v_max: expected a finite number"),
        ({"goals": [[6.5, 6.0], [6.5, -16.0], [-7.0, -1.0]]}, r"^goals\[1\]: \[6\.5, -16\.0\] is outside the workspace"),
        ({"workspace": (10, -10, -10, 10)}, r"^workspace: need xmin < xmax"),
        ({"offsets": ["triangle", [[0.0, 0.0], [0.1, 0.0]], "x"], "start": None}, r"^offsets\[1\]: slots 0 and 1 .* closer than d_min"),
        ({"dt": 0.0}, r"^dt: must be > 0, got 0\.0"),
        ({"dt": -0.2}, r"^dt: must be > 0"),
        ({"horizon": 10.5}, r"^horizon: expected a positive integer"),
        ({"d_min": -1.0}, r"^d_min: must be >= 0"),
        ({"obstacles": [[0.0, 0.0, -1.0]]}, r"^obstacles\[0\]\[2\]: must be > 0"),
        ({"obstacles": [[-7.5, -6.5, 0.5]]}, r"^start\[0:3\]: robot .* obstacles\[0\], inside its margin"),
        ({"goals": [[6.5, 6.0], [6.5, 5.0], [-7.0, -1.0]]}, r"^goals\[1\]: .* from goals\[0\], closer than d_group"),
        ({"goals": np.zeros((2, 3, 2)), "start": np.zeros((3, 12, 3))}, r"^batch sizes differ: goals has 2, start has 3"),
        ({"names": ("a", "b")}, r"^names: expected 1 strings"),
        ({"formation_names": ("a",)}, r"^formation_names: expected 3 strings"),
    ],
)
def test_bad_arrays_name_the_field(edit, message):
    with pytest.raises(ConfigError, match=message):
        World.from_arrays(**_paper_kwargs(**edit))


def test_batched_errors_name_the_environment():
    ref = build_world([paper_scenario()] * 2)
    kw = arrays_of(ref, env=None)
    kw["goals"] = ref.goals.copy()
    kw["goals"][1, 2] = (30.0, 0.0)
    with pytest.raises(ConfigError, match=r"^goals\[1\]\[2\]: \[30\.0, 0\.0\] is outside the workspace"):
        World.from_arrays(**kw)
    start = ref.start.copy()
    start[1, 3:7, 1] -= 11.5  # formation 1's centroid moved to 1.5 m from formation 0's
    with pytest.raises(ConfigError, match=r"^start\[1\]\[3:7\]: centroid .* from start\[1\]\[0:3\]"):
        World.from_arrays(**{**kw, "goals": ref.goals, "start": start})


def test_numpy_scalars_are_accepted():
    ref = build_world(paper_scenario())
    kw = arrays_of(ref)
    kw.update(dt=np.float32(0.2), horizon=np.int64(640), workspace=ref.workspace)
    w = World.from_arrays(**kw)
    assert w.horizon == 640 and type(w.horizon) is int and w.dt == float(np.float32(0.2))
