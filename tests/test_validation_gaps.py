"""Scenario files that used to pass `coperc validate` and then failed (or misbehaved) inside an agent.

Each is now a `FILE: key.path: what was expected` error with exit code 2, before any process starts.
"""

from __future__ import annotations

import pytest

from coperc.cli import main
from coperc.config import load_scenario


def validate(tmp_path, text: str, capsys) -> tuple[int, str, str]:
    """Run `coperc validate` on `text`; returns (exit code, the file's path, stderr)."""
    path = tmp_path / "scenario.yaml"
    path.write_text(text)
    code = main(["validate", str(path)])
    return code, str(path), capsys.readouterr().err


def assert_rejected(tmp_path, capsys, text: str, key: str, expected: str) -> None:
    code, path, err = validate(tmp_path, text, capsys)
    assert code == 2
    assert err.startswith(f"coperc: error: {path}: {key}: "), err
    assert expected in err
    assert "Traceback" not in err


# --- comm lists: every item is bounded ------------------------------------------------------

def test_loss_above_one_is_rejected(tmp_path, capsys):
    assert_rejected(tmp_path, capsys, "comm: {loss: [1.5]}\n",
                    "comm.loss[0]", "expected a value in [0, 1], got 1.5")


def test_negative_latency_is_rejected(tmp_path, capsys):
    assert_rejected(tmp_path, capsys, "comm: {latency_ms: [0, -100]}\n",
                    "comm.latency_ms[1]", "expected a value in [0, 60000], got -100.0")


@pytest.mark.parametrize("values, index, bad", [("[-5, 0]", 0, "-5.0"), ("[5, 0, null]", 1, "0.0")])
def test_bandwidth_not_above_zero_is_rejected(tmp_path, capsys, values, index, bad):
    assert_rejected(tmp_path, capsys, f"comm: {{bandwidth_mbps: {values}}}\n", f"comm.bandwidth_mbps[{index}]",
                    f"expected a value in (0, 100000] or null (unlimited), got {bad}")


def test_good_comm_lists_still_load(tmp_path):
    path = tmp_path / "ok.yaml"
    path.write_text("comm: {loss: [0, 1], latency_ms: [0, 250], bandwidth_mbps: [0.01, null]}\n")
    comm = load_scenario(path).comm
    assert comm.loss == (0.0, 1.0) and comm.bandwidth_mbps == (0.01, None)


# --- env.config keys coperc relies on ----------------------------------------------------------

def test_controlled_vehicles_must_be_an_integer(tmp_path, capsys):
    assert_rejected(tmp_path, capsys, "env: {config: {controlled_vehicles: lots}}\n",
                    "env.config.controlled_vehicles", "expected an integer, got 'lots'")


@pytest.mark.parametrize("value, expected", [("1e9", "expected an integer, got '1e9'"),  # YAML 1.1: a string
                                             ("1000000000", "expected a value in [0, 1000], got 1000000000")])
def test_initial_vehicle_count_has_a_sane_bound(tmp_path, capsys, value, expected):
    assert_rejected(tmp_path, capsys, f"env: {{config: {{initial_vehicle_count: {value}}}}}\n",
                    "env.config.initial_vehicle_count", expected)


@pytest.mark.parametrize("key, value, expected", [
    ("vehicles_count", "-1", "expected a value in [0, 1000], got -1"),
    ("lanes_count", "0", "expected a value in [1, 16], got 0"),
    ("vehicles_density", "0", "expected a value in (0, 100], got 0.0"),
    ("spawn_probability", "1.5", "expected a value in [0, 1], got 1.5"),
    ("controlled_vehicles", "true", "expected an integer, got True"),
    ("other_vehicles_type", "IDM", "expected a dotted class path"),
])
def test_other_env_config_keys_are_typed_and_bounded(tmp_path, capsys, key, value, expected):
    assert_rejected(tmp_path, capsys, f"env: {{id: highway-v0, config: {{{key}: {value}}}}}\n",
                    f"env.config.{key}", expected)


# --- duplicate keys -------------------------------------------------------------------------

def test_duplicate_top_level_key_is_rejected(tmp_path, capsys):
    assert_rejected(tmp_path, capsys, "seed: 1\nname: a\nseed: 2\n",
                    "seed", "duplicate key at line 3 (first at line 1)")


def test_duplicate_nested_key_is_rejected(tmp_path, capsys):
    assert_rejected(tmp_path, capsys, "comm:\n  loss: [0]\n  range_m: 50\n  loss: [0.5]\n",
                    "comm.loss", "duplicate key at line 4 (first at line 2)")


def test_yaml_merge_keys_may_still_be_overridden(tmp_path):
    path = tmp_path / "merge.yaml"
    path.write_text("occluders:\n  - &box {x: 1, y: 2}\n  - {<<: *box, x: 3}\n")
    assert [(o.x, o.y) for o in load_scenario(path).occluders] == [(1.0, 2.0), (3.0, 2.0)]


# --- more CAVs than vehicles -------------------------------------------------------------------

def test_more_cavs_than_highway_vehicles_is_rejected(tmp_path, capsys):
    assert_rejected(tmp_path, capsys,
                    "env: {id: highway-v0, config: {controlled_vehicles: 1, vehicles_count: 1}}\n"
                    "cavs: {count: 6, choose: nearest}\n",
                    "cavs.count", "expected at most 2, the vehicles highway-v0 puts on the road")


@pytest.mark.parametrize("env", ["merge-v0", "roundabout-v0"])
def test_more_cavs_than_a_fixed_traffic_is_rejected(tmp_path, capsys, env):
    assert_rejected(tmp_path, capsys, f"env: {{id: {env}}}\ncavs: {{count: 6}}\n",
                    "cavs.count", f"expected at most 5, the vehicles {env} puts on the road")


def test_intersection_without_spawning_is_bounded_with_spawning_not(tmp_path, capsys):
    config = "controlled_vehicles: 2, initial_vehicle_count: 1"
    assert_rejected(tmp_path, capsys, f"env: {{config: {{{config}, spawn_probability: 0}}}}\ncavs: {{count: 4}}\n",
                    "cavs.count", "expected at most 3, the vehicles intersection-v1 puts on the road")
    path = tmp_path / "spawning.yaml"
    path.write_text(f"env: {{config: {{{config}}}}}\ncavs: {{count: 4}}\n")  # vehicles keep arriving
    assert load_scenario(path).cavs.count == 4
