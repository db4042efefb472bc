"""Scenario files: the seed's values, and errors that name the bad key."""

from __future__ import annotations

import math
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from stmpc.model.scenario import ScenarioError, load_scenario, parse_scenario


def _seed_dict() -> dict:
    text = resources.files("stmpc.model.scenarios").joinpath("seed.toml").read_text()
    return tomllib.loads(text)


def test_seed_scenario_has_the_papers_values(seed_scenario) -> None:
    s = seed_scenario
    assert s.run.samples == 45
    np.testing.assert_allclose(s.run.initial_state, [-45, 15, -math.pi / 6])
    assert s.run.target_state == (0.0, 0.0, 0.0)
    assert s.disturbance.bound == 0.5
    assert s.limits.input_norm_max == 2.0


def test_terminal_set_inside_local_set(seed_scenario) -> None:
    s = seed_scenario
    assert 0 < s.rho_f < s.rho_local
    assert s.in_terminal_set(np.zeros(3))
    assert not s.in_terminal_set(np.array(s.run.initial_state))


@pytest.mark.parametrize(
    ("table", "key", "value", "named"),
    [
        ("ocp", "horizon_sample", 30, "ocp.horizon_sample"),  # typo: unknown key
        ("run", "samples", "45", "run.samples"),  # wrong type
        ("run", "samples", 4.5, "run.samples"),
        ("limits", "input_norm_max", -1.0, "limits.input_norm_max"),
        ("disturbance", "model", "gaussian", "disturbance.model"),
        ("trigger", "psi", 1.5, "trigger.psi"),
        ("run", "initial_state", [1.0, 2.0], "run.initial_state"),
        ("ocp", "state_weights", [1.0, "a", 1.0], "ocp.state_weights[1]"),
        ("ocp", "solver", "snopt", "ocp.solver"),
    ],
)
def test_bad_key_is_named(table: str, key: str, value: object, named: str) -> None:
    data = _seed_dict()
    data[table][key] = value
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data)
    assert err.value.key == named
    assert named in str(err.value)


def test_missing_key_is_named() -> None:
    data = _seed_dict()
    del data["ocp"]["horizon_samples"]
    with pytest.raises(ScenarioError, match="ocp.horizon_samples"):
        parse_scenario(data)


def test_unknown_table_is_named() -> None:
    data = _seed_dict()
    data["ocpp"] = {}
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data)
    assert err.value.key == "ocpp"


def test_bad_file_names_the_key(tmp_path: Path) -> None:
    text = resources.files("stmpc.model.scenarios").joinpath("seed.toml").read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(text.replace("bound = 0.5", "bound = 0.5\nbund = 1"))
    with pytest.raises(ScenarioError, match="disturbance.bund"):
        load_scenario(bad)


def test_not_toml(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text("name = ")
    with pytest.raises(ScenarioError, match="not valid TOML"):
        load_scenario(bad)


def test_link_table_is_checked() -> None:
    data = _seed_dict()
    data["link"] = {"preset": "acoustic-9000"}
    with pytest.raises(ScenarioError, match="link.preset"):
        parse_scenario(data)
    data["link"] = {"preset": "acoustic-400", "los": 0.1}
    with pytest.raises(ScenarioError, match="link.los"):
        parse_scenario(data)


def test_limits_the_8_bit_wire_cannot_carry_are_refused() -> None:
    """Limits of 1000 m/s make one code step 7.9 m/s, every plan near the
    target rounds to zero and the vehicle never arrives; such a scenario is refused, named.
    100 m/s (a step of 0.79 m/s, under the local law's 1.25 m/s at the edge of xi_f) loads."""
    data = _seed_dict()
    for key in ("surge_max_mps", "sway_max_mps", "input_norm_max"):
        data["limits"][key] = 1000.0
    with pytest.raises(ScenarioError) as err:
        parse_scenario(data)
    assert err.value.key == "limits.surge_max_mps" and "8-bit" in str(err.value)
    for key in ("surge_max_mps", "sway_max_mps", "input_norm_max"):
        data["limits"][key] = 100.0
    parse_scenario(data)
    data = _seed_dict()
    data["ocp"]["terminal_set_radius"] = 1e-6  # no wire code is that fine: unreachable
    with pytest.raises(ScenarioError, match="8-bit"):
        parse_scenario(data)
