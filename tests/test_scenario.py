import dataclasses

import numpy as np
import pytest

from str2_jax.data.scenario import (
    DT,
    MIN_STEPS,
    AgentType,
    MapType,
    Scenario,
    ScenarioError,
    TrafficLight,
    build_map,
)
from str2_jax.data.sources import synthetic


@pytest.fixture(scope="module")
def scenario() -> Scenario:
    return synthetic.generate(7)


def replace_agents(s: Scenario, **kw) -> Scenario:
    return dataclasses.replace(s, agents=dataclasses.replace(s.agents, **kw))


def expect(s: Scenario, field: str, words: str):
    with pytest.raises(ScenarioError) as info:
        s.validate()
    e = info.value
    assert e.field == field
    assert e.record == s.metadata.scenario_id
    assert e.file == s.metadata.source_file
    assert words in str(e)
    assert s.metadata.source_file in str(e) and field in str(e)


def test_valid_scenario_passes(scenario):
    assert scenario.validate() is scenario
    assert scenario.num_steps == 201
    assert scenario.agents.types[scenario.agents.ego] == AgentType.VEHICLE


def test_nan_position_is_named(scenario):
    x = scenario.agents.x.copy()
    x[3, 17] = np.nan
    expect(replace_agents(scenario, x=x), "agents.x", "non-finite value nan at index (3, 17)")


def test_wrong_dtype_is_named(scenario):
    expect(
        replace_agents(scenario, yaw=scenario.agents.yaw.astype(np.float64)),
        "agents.yaw",
        "dtype float64",
    )


def test_wrong_shape_is_named(scenario):
    expect(replace_agents(scenario, vx=scenario.agents.vx[:, :-1]), "agents.vx", "shape")


def test_missing_ego_is_named(scenario):
    expect(replace_agents(scenario, ego=scenario.agents.num), "agents.ego", "no ego")
    valid = scenario.agents.valid.copy()
    valid[scenario.agents.ego, 5] = False
    expect(replace_agents(scenario, valid=valid), "agents.valid", "the ego is missing at 1 steps")


def test_out_of_range_agent_type(scenario):
    types = scenario.agents.types.copy()
    types[1] = 42
    expect(replace_agents(scenario, types=types), "agents.types", "value 42 is not a AgentType")


def test_out_of_range_map_type_and_light(scenario):
    types = scenario.map.types.copy()
    types[0] = 20
    expect(
        dataclasses.replace(scenario, map=dataclasses.replace(scenario.map, types=types)),
        "map.types",
        "not a MapType",
    )
    T = scenario.num_steps
    lights = dataclasses.replace(
        scenario.traffic_lights, lanes=np.zeros(1, np.int32), states=np.full((T, 1), 7, np.int8)
    )
    expect(
        dataclasses.replace(scenario, traffic_lights=lights),
        "traffic_lights.states",
        "not a TrafficLight",
    )


def test_timestamps_off_grid(scenario):
    ts = scenario.timestamps.copy()
    ts[50] += 0.03
    expect(
        dataclasses.replace(scenario, timestamps=ts),
        "timestamps",
        "step 50 is at 5.0300 s, not on the 0.1 s grid",
    )


def test_too_short(scenario):
    n = MIN_STEPS - 1
    short = dataclasses.replace(
        scenario,
        timestamps=scenario.timestamps[:n],
        agents=dataclasses.replace(
            scenario.agents,
            **{
                f: getattr(scenario.agents, f)[:, :n]
                for f in ("x", "y", "yaw", "vx", "vy", "length", "width", "valid")
            },
        ),
        traffic_lights=dataclasses.replace(
            scenario.traffic_lights, states=scenario.traffic_lights.states[:n]
        ),
    )
    expect(short, "timestamps", "shorter than the 101 steps (10.0 s)")


def test_empty_map(scenario):
    expect(dataclasses.replace(scenario, map=build_map([])), "map", "the map is empty")


def test_dangling_reference(scenario):
    succ = scenario.map.successors.copy()
    succ[0] = scenario.map.num + 5
    expect(
        dataclasses.replace(scenario, map=dataclasses.replace(scenario.map, successors=succ)),
        "map.successors",
        "out of range",
    )


def test_round_trip_is_bit_exact(scenario):
    data = scenario.to_bytes()
    back = Scenario.from_bytes(data)
    assert back.to_bytes() == data
    for group in ("agents", "map", "route", "traffic_lights"):
        a, b = getattr(scenario, group), getattr(back, group)
        for f in dataclasses.fields(a):
            x, y = getattr(a, f.name), getattr(b, f.name)
            if isinstance(x, np.ndarray):
                assert x.dtype == y.dtype and x.shape == y.shape
                assert np.array_equal(x, y, equal_nan=x.dtype.kind == "f"), f"{group}.{f.name}"
            else:
                assert x == y
    assert back.metadata == scenario.metadata


def test_from_bytes_never_unpickles():
    import io
    import pickle

    buf = io.BytesIO()
    np.savez(buf, header=np.array([object()], dtype=object))
    with pytest.raises(ScenarioError, match="undecodable record"):
        Scenario.from_bytes(buf.getvalue(), where="shard-3[9]")
    with pytest.raises(ScenarioError, match="shard-3"):
        Scenario.from_bytes(pickle.dumps({"a": 1}), where="shard-3[9]")


def test_build_map_packs_elements():
    m = build_map(
        [(MapType.LANE, "a", np.zeros((3, 2))), (MapType.CROSSWALK, "b", np.ones((4, 2)))],
        successors={0: [1]},
    )
    assert m.offsets.tolist() == [0, 3, 7]
    assert m.element(1).shape == (4, 2)
    assert m.successors_of(0).tolist() == [1]
    assert m.of_type(MapType.CROSSWALK).tolist() == [1]
    assert TrafficLight.RED == 1 and DT == 0.1


def test_a_spurious_ast_error_while_decoding_is_retried(scenario, monkeypatch):
    """CPython gh-106905: numpy's header parse (ast.literal_eval) can raise a spurious SystemError
    while other threads parse too. Decoding retries it; any other SystemError, or one that keeps
    coming, is a named bad record."""
    import numpy as np

    from str2_jax.data import scenario as module

    data = scenario.to_bytes()
    real, calls = np.load, {"n": 0}

    def flaky(*args, **kwargs):
        calls["n"] += 1
        if calls["n"] <= fails:
            raise SystemError(message)
        return real(*args, **kwargs)

    monkeypatch.setattr(np, "load", flaky)
    fails, message = 2, "AST constructor recursion depth mismatch (before=78, after=75)"
    back = Scenario.from_bytes(data, "shard[217]")
    assert calls["n"] == 3 and back.metadata == scenario.metadata
    calls["n"], fails = 0, module.SPURIOUS_RETRIES + 1  # it keeps coming
    with pytest.raises(ScenarioError, match=r"shard\[217\].*recursion depth mismatch"):
        Scenario.from_bytes(data, "shard[217]")
    calls["n"], fails, message = 0, 1, "another interpreter error"
    with pytest.raises(ScenarioError, match="another interpreter error"):
        Scenario.from_bytes(data, "shard[217]")
