"""Scenario files: schema, defaults and validation.

A scenario is a YAML mapping whose sections map onto the frozen dataclasses below. Loading
checks every key against the schema: an unknown key, a key given twice, a wrong type, an
out-of-range value or a missing file raises `ScenarioError` whose message names the file, the key
path and what was expected. `env.config` goes to highway-env as it is, except that the keys coperc
relies on (`ENV_CONFIG_KEYS`) are checked too, and so is `cavs.count` against the vehicles the
environment puts on the road where that number is known. Defaults are chosen to run on a 2-core
laptop; every size scales up by config.
"""

from __future__ import annotations

import dataclasses
import math
import re
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from coperc.errors import CopercError
from coperc.validate import bounds_text, expected, key_path, out_of_bounds, read_yaml, unknown_keys


class ScenarioError(CopercError, ValueError):
    """A scenario file is malformed; the message names the file and the key path."""


def _spec(default: Any = dataclasses.MISSING, *, lo: float | None = None, hi: float | None = None,
          lo_open: bool = False, doc: str = "", factory: Any = None, hint: str = "") -> Any:
    """A dataclass field with validation bounds (inclusive unless `lo_open`) and a doc string;
    `hint` is added to the out-of-range message after the bounds."""
    meta = {"lo": lo, "hi": hi, "lo_open": lo_open, "doc": doc, "hint": hint}
    if factory is not None:
        return field(default_factory=factory, metadata=meta)
    return field(default=default, metadata=meta)


LineupKind = Literal["controlled", "nearest"]
Lighting = Literal["day", "dusk", "night"]
FusionName = Literal["ego", "mean", "max", "baf", "attention",
                     "fcooper", "attfuse", "v2vnet", "disconet"]
FEATURE_LEVEL = ("fcooper", "attfuse", "v2vnet", "disconet")   # strategies that fuse BEV features


@dataclass(frozen=True)
class EnvSection:
    """Which highway-env environment runs the traffic, and its own config overrides."""

    id: Literal["intersection-v1", "highway-v0", "roundabout-v0", "merge-v0"] = _spec(
        "intersection-v1", doc="highway-env environment id")
    config: dict[str, Any] = _spec(factory=dict, doc="passed to highway-env's configure()")


@dataclass(frozen=True)
class CavSection:
    """How many connected vehicles (CAVs) there are and how they are chosen."""

    count: int = _spec(4, lo=1, hi=16, doc="number of connected vehicles")
    choose: LineupKind = _spec(
        "controlled", doc="'controlled': highway-env's controlled vehicles first, then the nearest "
        "others; 'nearest': the first controlled vehicle and the vehicles nearest to it")
    ego: int = _spec(0, lo=0, hi=15, doc="index of the ego among the CAVs")


@dataclass(frozen=True)
class CameraMount:
    """One camera: its name and pose on the vehicle (vehicle frame, metres and degrees)."""

    name: str = _spec("front")
    x: float = _spec(0.0, lo=-10, hi=10)
    y: float = _spec(0.0, lo=-10, hi=10)
    z: float = _spec(1.7, lo=0.1, hi=10)
    yaw_deg: float = _spec(0.0, lo=-360, hi=360, doc="counter-clockwise from forward")
    pitch_deg: float = _spec(0.0, lo=-89, hi=89, doc="positive looks down")


def _opv2v_like_rig() -> tuple[CameraMount, ...]:
    # OPV2V's order: front, right-rear, left-rear, back; 100 degrees each covers 360.
    return (
        CameraMount("front", 1.0, 0.0, 1.7, 0.0, 3.0),
        CameraMount("right", 0.0, -0.9, 1.7, -100.0, 3.0),
        CameraMount("left", 0.0, 0.9, 1.7, 100.0, 3.0),
        CameraMount("back", -1.0, 0.0, 1.7, 180.0, 3.0),
    )


@dataclass(frozen=True)
class CameraSection:
    """The camera rig every CAV carries."""

    width: int = _spec(128, lo=16, hi=4096, doc="image width in pixels")
    height: int = _spec(96, lo=16, hi=4096, doc="image height in pixels")
    fov_deg: float = _spec(100.0, lo=10, hi=170, doc="horizontal field of view")
    max_distance: float = _spec(80.0, lo=5, hi=1000, doc="metres; farther ground fades to haze")
    mounts: tuple[CameraMount, ...] = _spec(factory=_opv2v_like_rig)


@dataclass(frozen=True)
class BevSection:
    """The BEV grid, centred on each vehicle, forward up."""

    cells: int = _spec(128, lo=8, hi=2048, doc="cells per side (OPV2V: 256)")
    resolution: float = _spec(0.5, lo=0, hi=10, lo_open=True, doc="metres per cell (OPV2V: 0.390625)")


@dataclass(frozen=True)
class Occluder:
    """A static box (a building) standing on the ground, world frame (x, y up-left), metres."""

    x: float = _spec(0.0, lo=-1e5, hi=1e5)
    y: float = _spec(0.0, lo=-1e5, hi=1e5)
    length: float = _spec(10.0, lo=0.1, hi=1000)
    width: float = _spec(10.0, lo=0.1, hi=1000)
    height: float = _spec(10.0, lo=0.1, hi=500)
    yaw_deg: float = _spec(0.0, lo=-360, hi=360)


@dataclass(frozen=True)
class AppearanceSection:
    """Lighting and weather; each episode draws one lighting and whether it rains."""

    lighting: tuple[Lighting, ...] = _spec(factory=lambda: ("day",))
    rain_probability: float = _spec(0.0, lo=0, hi=1)


@dataclass(frozen=True)
class PoseNoise:
    """Gaussian noise on the pose a sender attaches to its message."""

    enabled: bool = _spec(False)
    sigma_xy_m: float = _spec(0.2, lo=0, hi=10)
    sigma_yaw_deg: float = _spec(0.2, lo=0, hi=45)


@dataclass(frozen=True)
class CommSection:
    """Links between CAVs; every list is swept in one simulation pass."""

    range_m: float = _spec(70.0, lo=0, hi=10000, lo_open=True)
    bandwidth_mbps: tuple[float | None, ...] = _spec(
        factory=lambda: (0.1, 0.5, 1.0, 3.0, 6.0, 27.0, None), lo=0, hi=100000, lo_open=True,
        hint=" or null (unlimited)", doc="each > 0; null means unlimited")
    latency_ms: tuple[float, ...] = _spec(factory=lambda: (0.0, 100.0), lo=0, hi=60000,
                                          doc="each one-way latency, milliseconds")
    jitter_ms: float = _spec(10.0, lo=0, hi=10000)
    loss: tuple[float, ...] = _spec(factory=lambda: (0.0, 0.2), lo=0, hi=1,
                                    doc="each a message loss probability")
    burst_length: float = _spec(1.0, lo=1, hi=1000, doc="mean loss burst length in messages (1: independent)")
    pose_noise: PoseNoise = _spec(factory=PoseNoise)


@dataclass(frozen=True)
class FusionSection:
    """Fusion strategies evaluated at the ego."""

    strategies: tuple[FusionName, ...] = _spec(
        factory=lambda: ("ego", "mean", "max", "baf", "attention"))
    payload: Literal["confidence", "candidates"] = _spec(
        "confidence", doc="what vehicles send for map-level strategies: their fused map, or their BEV "
                          "candidates (feature-level ones, fcooper attfuse v2vnet disconet, get BEV features)")

    feature_samples: int = _spec(
        10, lo=1, hi=1000, doc="candidates a feature-level strategy decodes at the ego, once per link setting "
                               "of the sweep (fewer than model.samples: the sweep multiplies the cost)")

    @property
    def feature_level(self) -> tuple[str, ...]:
        """The strategies that fuse BEV features (each needs a cooperative TVB checkpoint)."""
        return tuple(s for s in self.strategies if s in FEATURE_LEVEL)


@dataclass(frozen=True)
class CoopCheckpoints:
    """The cooperative TVB (coop_tvb checkpoint) each feature-level strategy runs at the ego."""

    fcooper: Path | None = _spec(None, doc="null: coperc/weights/coop-fcooper.pt")
    attfuse: Path | None = _spec(None, doc="null: coperc/weights/coop-attfuse.pt")
    v2vnet: Path | None = _spec(None, doc="null: coperc/weights/coop-v2vnet.pt")
    disconet: Path | None = _spec(None, doc="null: coperc/weights/coop-disconet.pt")


@dataclass(frozen=True)
class ModelSection:
    """Which trained TVB checkpoint the vehicles run; relative paths are from the scenario file."""

    checkpoint: Path | None = _spec(None, doc="a file that must exist (null: the TVB weights shipped in coperc/weights)")
    samples: int = _spec(30, lo=1, hi=1000, doc="BEV candidates per frame")
    coop: CoopCheckpoints = _spec(factory=CoopCheckpoints,
                                  doc="checkpoints of the feature-level strategies (their encoder must be the vehicles')")


@dataclass(frozen=True)
class Scenario:
    """A whole scenario file."""

    name: str = _spec("scenario")
    seed: int = _spec(0, lo=0, hi=2**31 - 1)
    frame_rate: int = _spec(10, lo=1, hi=100, doc="simulated frames per second")
    episode_seconds: float = _spec(40.0, lo=1, hi=3600, doc="traffic resets after this long")
    env: EnvSection = _spec(factory=EnvSection)
    cavs: CavSection = _spec(factory=CavSection)
    cameras: CameraSection = _spec(factory=CameraSection)
    bev: BevSection = _spec(factory=BevSection)
    occluders: tuple[Occluder, ...] = _spec(factory=tuple)
    appearance: AppearanceSection = _spec(factory=AppearanceSection)
    comm: CommSection = _spec(factory=CommSection)
    fusion: FusionSection = _spec(factory=FusionSection)
    model: ModelSection = _spec(factory=ModelSection)
    source: Path | None = _spec(None, doc="the file this scenario was read from (set by the loader)")


# --- validation ------------------------------------------------------------------------------

def _type_name(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if tp is type(None):
        return "null"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(tp))
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_type_name(a) for a in typing.get_args(tp))
    if origin is tuple:
        return f"a list of {_type_name(typing.get_args(tp)[0])}"
    if origin is dict:
        return "a mapping"
    if dataclasses.is_dataclass(tp):
        return f"a mapping ({tp.__name__})"
    return {int: "an integer", float: "a number", str: "a string", bool: "true or false",
            Path: "a file path"}.get(tp, str(tp))


def _convert(value: Any, tp: Any, where: str, base: Path | None) -> Any:
    """Convert a YAML value to the annotated type, or raise ScenarioError naming `where`."""
    origin = typing.get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = typing.get_args(tp)
        if value is None and type(None) in args:
            return None
        errors = []
        for arg in args:
            if arg is type(None):
                continue
            try:
                return _convert(value, arg, where, base)
            except ScenarioError as exc:
                errors.append(exc)
        raise errors[0] if len(errors) == 1 else ScenarioError(expected(where, _type_name(tp), value))
    if origin is Literal:
        if value not in typing.get_args(tp):
            raise ScenarioError(expected(where, _type_name(tp), value))
        return value
    if origin is tuple:
        if not isinstance(value, list):
            raise ScenarioError(expected(where, _type_name(tp), value))
        item = typing.get_args(tp)[0]
        return tuple(_convert(v, item, f"{where}[{i}]", base) for i, v in enumerate(value))
    if origin is dict:
        if not isinstance(value, dict):
            raise ScenarioError(expected(where, "a mapping", value))
        return dict(value)
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, where, base)
    if tp is bool:
        if not isinstance(value, bool):
            raise ScenarioError(expected(where, "true or false", value))
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ScenarioError(expected(where, "an integer", value))
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
            raise ScenarioError(expected(where, "a number", value))
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            raise ScenarioError(expected(where, "a string", value))
        return value
    if tp is Path:
        if not isinstance(value, str):
            raise ScenarioError(expected(where, "a file path", value))
        path = Path(value)
        if not path.is_absolute() and base is not None:
            path = base / path
        if not path.is_file():
            raise ScenarioError(f"{where}: file not found: {path}")
        return path
    raise TypeError(f"unsupported schema type {tp!r}")  # a bug in the schema, not user input


def _check_range(value: Any, meta: dict, where: str) -> None:
    """Check a number, or each number of a list (named `where[i]`), against the field's bounds."""
    items = enumerate(value) if isinstance(value, tuple) else ((None, value),)
    lo, hi, lo_open = meta.get("lo"), meta.get("hi"), meta.get("lo_open", False)
    for i, v in items:
        if not isinstance(v, (int, float)) or isinstance(v, bool):
            continue
        if out_of_bounds(v, lo, hi, lo_open):
            at = where if i is None else f"{where}[{i}]"
            raise ScenarioError(expected(at, f"a value in {bounds_text(lo, hi, lo_open)}{meta.get('hint', '')}", v))


def _build(cls: type, data: Any, where: str, base: Path | None) -> Any:
    """Build dataclass `cls` from a YAML mapping, checking keys, types and ranges."""
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ScenarioError(expected(where or "top level", f"a mapping ({cls.__name__})", data))
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls) if f.name != "source"}
    unknown = [k for k in data if k not in fields]
    if unknown:
        raise ScenarioError(unknown_keys([key_path(where, k) for k in unknown], fields))
    kwargs = {}
    for name, value in data.items():
        key = key_path(where, name)
        converted = _convert(value, hints[name], key, base)
        _check_range(converted, fields[name].metadata, key)
        kwargs[name] = converted
    return cls(**kwargs)


# The env.config keys coperc relies on (the world reads `other_vehicles_type` itself; the others
# size the traffic the CAVs are drawn from): type and sane bounds, as the schema's fields. Any
# other key goes to highway-env unchecked.
ENV_CONFIG_KEYS: dict[str, tuple[type, dict[str, Any]]] = {
    "controlled_vehicles": (int, {"lo": 1, "hi": 100}),
    "vehicles_count": (int, {"lo": 0, "hi": 1000}),
    "initial_vehicle_count": (int, {"lo": 0, "hi": 1000}),
    "lanes_count": (int, {"lo": 1, "hi": 16}),
    "vehicles_density": (float, {"lo": 0, "hi": 100, "lo_open": True}),
    "spawn_probability": (float, {"lo": 0, "hi": 1}),
    "other_vehicles_type": (str, {}),
}
_CLASS_PATH = re.compile(r"[A-Za-z_]\w*(\.[A-Za-z_]\w*)+")

# highway-env's defaults of those keys for each environment (as of highway-env 1.12).
_ENV_DEFAULTS: dict[str, dict[str, Any]] = {
    "highway-v0": {"controlled_vehicles": 1, "vehicles_count": 50},
    "intersection-v1": {"controlled_vehicles": 1, "initial_vehicle_count": 10, "spawn_probability": 0.6},
}


def vehicles_available(env_id: str, config: dict[str, Any]) -> tuple[int, str] | None:
    """The most vehicles highway-env puts on the road in one episode of `env_id` configured with
    `config`, and where that number comes from; None when it is not known in advance (vehicles
    keep arriving during the episode)."""
    cfg = {**_ENV_DEFAULTS.get(env_id, {}), **config}
    if env_id == "highway-v0":
        # One platoon of others per controlled vehicle, `vehicles_count` others in all; none leaves.
        return (cfg["controlled_vehicles"] + cfg["vehicles_count"],
                "env.config.controlled_vehicles + env.config.vehicles_count")
    if env_id == "intersection-v1":
        if cfg["spawn_probability"] > 0:
            return None
        # initial_vehicle_count - 1 random vehicles and a challenger, then the controlled ones.
        return (cfg["controlled_vehicles"] + cfg["initial_vehicle_count"],
                "env.config.controlled_vehicles + env.config.initial_vehicle_count, "
                "env.config.spawn_probability 0")
    if env_id in ("merge-v0", "roundabout-v0"):
        return 5, "fixed by highway-env"  # one controlled vehicle and four others
    return None


def _check_env_config(scn: Scenario) -> None:
    config = scn.env.config
    for key in ("duration", "simulation_frequency", "policy_frequency", "action", "observation"):
        if key in config:
            raise ScenarioError(f"env.config.{key}: set by coperc (from frame_rate and "
                                f"episode_seconds); remove it")
    for key, (tp, meta) in ENV_CONFIG_KEYS.items():
        if key in config:
            where = f"env.config.{key}"
            _check_range(_convert(config[key], tp, where, None), meta, where)
    vehicle_type = config.get("other_vehicles_type")
    if vehicle_type is not None and not _CLASS_PATH.fullmatch(vehicle_type):
        raise ScenarioError(expected("env.config.other_vehicles_type", "a dotted class path such as "
                                     "'highway_env.vehicle.behavior.IDMVehicle'", vehicle_type))
    available = vehicles_available(scn.env.id, config)
    if available is not None and scn.cavs.count > available[0]:
        most, why = available
        raise ScenarioError(expected("cavs.count", f"at most {most}, the vehicles {scn.env.id} puts on the "
                                     f"road ({why})", scn.cavs.count))


def _cross_checks(scn: Scenario) -> None:
    if scn.cavs.ego >= scn.cavs.count:
        raise ScenarioError(expected("cavs.ego", f"an index below cavs.count ({scn.cavs.count})", scn.cavs.ego))
    names = [m.name for m in scn.cameras.mounts]
    if not names:
        raise ScenarioError("cameras.mounts: expected at least one camera")
    if len(set(names)) != len(names):
        raise ScenarioError(expected("cameras.mounts", "unique camera names", names))
    if not scn.appearance.lighting:
        raise ScenarioError("appearance.lighting: expected at least one of 'day', 'dusk', 'night'")
    if not scn.fusion.strategies:
        raise ScenarioError("fusion.strategies: expected at least one strategy")
    _check_env_config(scn)


def parse_scenario(data: Any, source: Path | None = None) -> Scenario:
    """Validate an already-parsed YAML document into a Scenario."""
    base = source.parent if source is not None else None
    try:
        scn = _build(Scenario, data, "", base)
        _cross_checks(scn)
    except ScenarioError as exc:
        raise ScenarioError(f"{source}: {exc}" if source is not None else str(exc)) from None
    return dataclasses.replace(scn, source=source)


def load_scenario(path: str | Path) -> Scenario:
    """Read and validate a scenario file; every problem is a ScenarioError naming the file."""
    path = Path(path)
    data = read_yaml(path, ScenarioError, missing="scenario file not found", unique_keys=True)
    if data is None:
        raise ScenarioError(f"{path}: the file is empty")
    return parse_scenario(data, path)
