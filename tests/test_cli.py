"""The command line's error handling: every user-facing error is a CopercError that `main` turns
into one line `coperc: error: ...` and exit status 2, never a traceback."""

from pathlib import Path

import pytest

from coperc.cli import main
from coperc.cli.common import UserError
from coperc.comm.bus_errors import BusError
from coperc.comm.codecs import CodecError
from coperc.comm.wire import WireError
from coperc.config import ScenarioError
from coperc.data.errors import DatasetError
from coperc.errors import CopercError
from coperc.models.checkpoint import CheckpointError
from coperc.runtime.protocol import ProtocolError
from coperc.runtime.run import RunError
from coperc.sim.state import StateError
from coperc.train import TrainConfigError


@pytest.mark.parametrize("error, base", [
    (UserError, Exception), (ScenarioError, ValueError), (TrainConfigError, ValueError),
    (CheckpointError, RuntimeError), (DatasetError, ValueError), (RunError, RuntimeError),
    (StateError, ValueError), (WireError, ValueError), (CodecError, ValueError),
    (BusError, RuntimeError), (ProtocolError, ValueError),
], ids=lambda e: e.__name__)
def test_user_facing_errors_share_one_base_and_keep_their_own(error, base):
    assert issubclass(error, CopercError) and issubclass(error, base)


def _write(path: Path, text: str) -> Path:
    path.write_text(text)
    return path


def _bad_inputs(tmp_path: Path) -> dict[str, tuple[list[str], Path, str]]:
    """Each case: the command line, the file its message must name, and what the message says."""
    absent = tmp_path / "absent.yaml"
    broken = _write(tmp_path / "broken.yaml", "cameras: [width: 3\n")
    checkpoint = tmp_path / "missing.pt"
    train_config = _write(tmp_path / "train.yaml", "steps: many\n")
    train_yaml = _write(tmp_path / "train-broken.yaml", "steps: [1\n")
    return {
        "missing scenario": (["validate", str(absent)], absent, "scenario file not found"),
        "broken scenario YAML": (["dataset", str(broken), "--out", str(tmp_path / "data")], broken,
                                 "malformed YAML at line"),
        "missing checkpoint": (["eval", str(checkpoint), "--data", str(tmp_path)], checkpoint,
                               "checkpoint not found"),
        "bad train config": (["train", "--config", str(train_config), "--data", str(tmp_path), "--out",
                              str(tmp_path / "run")], train_config, "steps: expected int, got 'many'"),
        "broken train YAML": (["train", "--config", str(train_yaml), "--data", str(tmp_path), "--out",
                               str(tmp_path / "run")], train_yaml, "malformed YAML at line"),
    }


@pytest.mark.parametrize("case", ["missing scenario", "broken scenario YAML", "missing checkpoint",
                                  "bad train config", "broken train YAML"])
def test_bad_input_is_one_line_naming_the_file_and_exit_2(tmp_path, capsys, case):
    argv, path, message = _bad_inputs(tmp_path)[case]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("coperc: error: ") and err.endswith("\n") and err.count("\n") == 1, err
    assert str(path) in err and message in err
    assert "Traceback" not in err
