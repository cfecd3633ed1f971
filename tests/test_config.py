"""Scenario validation: good files load, each kind of bad file gets one clear message."""

import subprocess
import sys
from pathlib import Path

import pytest

from coperc.cli import main
from coperc.config import ScenarioError, load_scenario

ROOT = Path(__file__).resolve().parents[1]
SCENARIOS = sorted((ROOT / "scenarios").rglob("*.yaml"))   # scaling/ included


@pytest.mark.parametrize("path", SCENARIOS, ids=lambda p: p.stem)
def test_shipped_scenarios_validate(path):
    scn = load_scenario(path)
    assert scn.source == path
    assert scn.cavs.count >= 1 and scn.bev.cells > 0


@pytest.mark.parametrize("cavs", [2, 4, 6, 8])
def test_the_cav_scaling_scenarios_differ_from_the_default_only_in_their_cavs(cavs):
    import dataclasses

    from coperc.sim.world import World

    default = load_scenario(ROOT / "scenarios" / "intersection.yaml")
    scaled = load_scenario(ROOT / "scenarios" / "scaling" / f"intersection-cavs{cavs}.yaml")
    assert scaled.cavs.count == cavs
    assert dataclasses.replace(scaled, name=default.name, source=default.source, env=default.env,
                               cavs=default.cavs) == default
    world = World(scaled)
    try:
        assert all(len(frame.cav_ids) == cavs for frame in world.frames(3))   # traffic has them all
    finally:
        world.close()


def test_defaults_fill_missing_sections(tmp_path):
    f = tmp_path / "tiny.yaml"
    f.write_text("name: tiny\n")
    scn = load_scenario(f)
    assert scn.frame_rate == 10
    assert [m.name for m in scn.cameras.mounts] == ["front", "right", "left", "back"]
    assert scn.comm.bandwidth_mbps[-1] is None  # unlimited


def test_opv2v_grid_is_accepted(tmp_path):
    f = tmp_path / "opv2v.yaml"
    f.write_text("bev: {cells: 256, resolution: 0.390625}\n")
    assert load_scenario(f).bev.resolution == 0.390625


BAD = {
    "unknown key": ("cameras:\n  widht: 100\n", "cameras.widht: unknown key; expected one of"),
    "wrong type": ("bev:\n  cells: lots\n", "bev.cells: expected an integer, got 'lots'"),
    "out of range": ("cameras:\n  fov_deg: 500\n", "cameras.fov_deg: expected a value in [10, 170], got 500.0"),
    "bad literal": ("env:\n  id: parking-v0\n", "env.id: expected one of 'intersection-v1'"),
    "missing file": ("model:\n  checkpoint: nowhere.pt\n", "model.checkpoint: file not found:"),
    "malformed yaml": ("cameras: [width: 3\n", "malformed YAML at line"),
    "list item": ("occluders:\n  - {x: 1, height: -3}\n", "occluders[0].height: expected a value in [0.1, 500]"),
    "not a mapping": ("- just\n- a list\n", "expected a mapping (Scenario)"),
    "ego out of range": ("cavs: {count: 2, ego: 3}\n", "cavs.ego: expected an index below cavs.count (2), got 3"),
    "reserved env key": ("env: {config: {duration: 5}}\n", "env.config.duration: set by coperc"),
    "empty file": ("", "the file is empty"),
    "bool for number": ("seed: true\n", "seed: expected an integer, got True"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenarios_name_file_key_and_expectation(tmp_path, case):
    text, expected = BAD[case]
    f = tmp_path / "bad.yaml"
    f.write_text(text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(f)
    message = str(info.value)
    assert message.startswith(str(f) + ": ")
    assert expected in message


def test_missing_scenario_file(tmp_path):
    with pytest.raises(ScenarioError, match="scenario file not found"):
        load_scenario(tmp_path / "absent.yaml")


def test_validate_command_exit_codes(tmp_path, capsys):
    good = ROOT / "scenarios" / "intersection.yaml"
    assert main(["validate", str(good)]) == 0
    assert "ok" in capsys.readouterr().out
    bad = tmp_path / "bad.yaml"
    bad.write_text("bev: {resolution: 0}\n")
    assert main(["validate", str(bad)]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"coperc: error: {bad}: bev.resolution: expected a value in (0, 10], got 0.0")


def test_console_script_prints_no_traceback(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("frame_rate: fast\n")
    run = subprocess.run([sys.executable, "-m", "coperc.cli", "validate", str(bad)],
                         capture_output=True, text=True, timeout=60)
    assert run.returncode == 2
    assert "frame_rate: expected an integer, got 'fast'" in run.stderr
    assert "Traceback" not in run.stderr


def test_help_lists_every_subcommand(capsys):
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    for name in ("validate", "dataset", "show"):
        assert name in out
