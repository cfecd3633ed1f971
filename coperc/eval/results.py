"""results.json of one `coperc run`, as types: the ego builds a `RunResults` and writes it, the
report reads one.

`RunResults.to_json()` is the document results.json holds (`write_json` writes it with sorted
keys, NaN and inf as null). `RunResults.from_json(doc, source)` and `RunResults.load(path)` check
a document once, field by field, against these types: a missing key, an unknown key or a value
of the wrong type raises `ResultsError`, whose message names the file and the field.
"""

from __future__ import annotations

import dataclasses
import json
import math
import types
import typing
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from coperc.errors import CopercError
from coperc.files import write_text_atomic
from coperc.validate import key_path, unknown_keys

Sweep = Literal["bandwidth", "latency", "loss"]


class ResultsError(CopercError):
    """A results.json that is not what a run writes; the message names the file and the field."""


@dataclass(frozen=True)
class SettingRow:
    """One link setting of the sweep: a bandwidth, a latency and a loss rate."""

    id: str
    sweep: Sweep
    bandwidth_mbps: float | None      # None: unlimited
    latency_ms: float
    loss: float


@dataclass(frozen=True)
class ResultRow:
    """The figures of one strategy under one link setting, over the frames scored."""

    setting: str                      # a SettingRow.id
    strategy: str
    payload: str | None               # the payload kind it fuses; None for "ego", which receives nothing
    iou_opv2v: dict[str, float | None]   # class -> IoU averaged over the frames where it is defined
    iou_cvt: dict[str, float | None]     # class -> IoU of the counts summed over all frames
    mean_iou: float | None
    bytes_per_frame: float | None     # wire bytes per message sent; None for "ego"
    codec: str | None                 # the codec used most
    codecs: dict[str, int]            # codec -> messages sent with it
    delivered: int
    late: int
    lost: int
    out_of_range: int
    not_sent: int


@dataclass(frozen=True)
class LatencyStats:
    """Measured bus latency of the payload messages, milliseconds (None: nothing measured)."""

    mean: float | None
    p50: float | None
    p95: float | None

    @classmethod
    def of(cls, values_ms: list[float]) -> LatencyStats:
        """The mean, median and 95th percentile of `values_ms`."""
        if not values_ms:
            return cls(None, None, None)
        v = np.asarray(values_ms)
        return cls(float(v.mean()), float(np.percentile(v, 50)), float(np.percentile(v, 95)))


@dataclass(frozen=True)
class BusStats:
    """What crossed the bus to the ego, and what was dropped."""

    messages: int
    bytes: int
    malformed: int                       # every message of the run dropped
    malformed_by_reason: dict[str, int]  # the ego's reasons, then "vehicle:..." and "world:..."
    authenticated: bool
    latency_ms: LatencyStats


@dataclass(frozen=True)
class Fault:
    """A vehicle agent that went away during the run."""

    slot: int
    vehicle: int | None               # the vehicle it drove last; None if it never drove one
    frame: int
    event: str


@dataclass(frozen=True)
class FusionCost:
    """What one strategy's fusion cost the ego, per scored frame, every link setting together."""

    ms: float                         # milliseconds of its `fuse` calls
    calls: float                      # `fuse` calls: settings that delivered it the same inputs share one


@dataclass(frozen=True)
class WallClock:
    """How long the run took."""

    seconds: float
    frames_per_s: float               # after the first frame


@dataclass(frozen=True)
class RunResults:
    """Everything results.json holds; field order is the order of the document."""

    scenario: str
    scenario_file: str
    seed: int
    frames: int
    frames_done: int
    complete: bool
    stopped: str | None               # why an incomplete run stopped
    frame_rate: int
    ego: int | None                   # the ego's vehicle at the first frame
    ego_slot: int
    cavs: list[int]                   # the CAVs' vehicles at the first frame
    every_ego: bool
    checkpoint: str
    samples: int
    payload: str
    settings: list[SettingRow]
    results: list[ResultRow]
    bus: BusStats
    faults: list[Fault]
    pictures: list[str]               # relative to the run folder
    timing: dict[str, float]          # stage -> ms per frame
    fusion_cost: dict[str, FusionCost]  # strategy -> its part of the fuse stage
    wall_clock: WallClock

    def to_json(self) -> dict[str, Any]:
        """The results.json document: plain dicts, lists and scalars, in field order."""
        return dataclasses.asdict(self)

    def write(self, path: Path | str) -> Path:
        """Write results.json atomically (a reader never sees half of it)."""
        return write_json(self.to_json(), path)

    @classmethod
    def from_json(cls, doc: Any, source: Path | str = "results.json") -> RunResults:
        """Check a parsed results.json against the types; ResultsError names `source` and the field."""
        try:
            results = _convert(doc, cls, "")
            ids = {s.id for s in results.settings}
            for i, row in enumerate(results.results):
                if row.setting not in ids:
                    raise ResultsError(f"results[{i}].setting: {row.setting!r} is not the id of one of the settings")
        except ResultsError as exc:
            raise ResultsError(f"{source}: {exc}") from None
        return results

    @classmethod
    def load(cls, path: Path | str) -> RunResults:
        """Read and check a results.json file (ResultsError naming the file if it is not one)."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text(encoding="utf-8"))
        except FileNotFoundError:
            raise ResultsError(f"{path}: no such file") from None
        except (OSError, ValueError) as exc:   # ValueError: not JSON, not UTF-8
            raise ResultsError(f"{path}: not a results file ({exc})") from None
        return cls.from_json(doc, path)


# --- checking a document against the types ----------------------------------------------------

def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is type(None):
        return "null"
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin is list:
        return "a list"
    if origin is dict:
        return "an object"
    if dataclasses.is_dataclass(tp):
        return f"an object ({tp.__name__})"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false"}[tp]


def _convert(value: Any, tp: Any, where: str) -> Any:
    """`value` as type `tp`, or ResultsError naming `where` (the field's path in the document)."""
    origin = typing.get_origin(tp)
    at = where or "top level"
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        (inner,) = [a for a in args if a is not type(None)]   # the schema has only `X | None` unions
        if value is None:
            raise ResultsError(f"{at}: expected {_type_name(tp)}, got null")
        return _convert(value, inner, where)
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ResultsError(f"{at}: expected {_type_name(tp)}, got {value!r}")
        return value
    if origin is list:
        if not isinstance(value, list):
            raise ResultsError(f"{at}: expected a list, got {_shown(value)}")
        (item,) = typing.get_args(tp)
        return [_convert(v, item, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is dict:
        if not isinstance(value, Mapping):
            raise ResultsError(f"{at}: expected an object, got {_shown(value)}")
        _, item = typing.get_args(tp)
        return {k: _convert(v, item, key_path(where, k)) for k, v in value.items()}
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where)
    if tp is bool:
        if not isinstance(value, bool):
            raise ResultsError(f"{at}: expected true or false, got {_shown(value)}")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ResultsError(f"{at}: expected an integer, got {_shown(value)}")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ResultsError(f"{at}: expected a number, got {_shown(value)}")
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ResultsError(f"{at}: expected a string, got {_shown(value)}")
        return value
    raise TypeError(f"unsupported schema type {tp!r}")   # a bug in the schema, not in the file


def _build(cls: type, value: Any, where: str) -> Any:
    """Dataclass `cls` from a JSON object holding exactly its fields."""
    if not isinstance(value, Mapping):
        raise ResultsError(f"{where or 'top level'}: expected {_type_name(cls)}, got {_shown(value)}")
    hints = typing.get_type_hints(cls)
    names = [f.name for f in dataclasses.fields(cls)]
    missing = [n for n in names if n not in value]
    if missing:
        raise ResultsError(f"{key_path(where, missing[0])}: missing")
    unknown = [key_path(where, k) for k in value if k not in hints]
    if unknown:
        raise ResultsError(unknown_keys(unknown, names))
    return cls(**{n: _convert(value[n], hints[n], key_path(where, n)) for n in names})


def _shown(value: Any) -> str:
    """A value as an error message shows it: JSON's name for its kind, or a short repr."""
    if value is None:
        return "null"
    if isinstance(value, Mapping):
        return "an object"
    if isinstance(value, list):
        return "a list"
    return repr(value)[:60]


# --- writing JSON -----------------------------------------------------------------------------

def _clean(obj: Any) -> Any:
    """Plain JSON types: NaN/inf -> None, tuples -> lists, numpy scalars -> Python, Path -> str."""
    if isinstance(obj, Mapping):
        return {str(k): _clean(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_clean(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _clean(obj.tolist())
    if isinstance(obj, np.generic):
        return _clean(obj.item())
    if isinstance(obj, float):
        return obj if math.isfinite(obj) else None
    if isinstance(obj, Path):
        return str(obj)
    return obj


def write_json(doc: Mapping[str, Any], path: Path | str) -> Path:
    """Write `doc` as JSON atomically: sorted keys, 2-space indent, NaN/inf -> null, trailing newline.

    The same document always gives the same bytes.
    """
    text = json.dumps(_clean(doc), sort_keys=True, indent=2, allow_nan=False, ensure_ascii=False)
    return write_text_atomic(path, text + "\n")
