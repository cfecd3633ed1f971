"""Loading the OPV2V camera-track layout (coperc.data.layout): coperc's files and real OPV2V alike.

The loader returns torch tensors in coperc's conventions (docs/conventions.md): single-CAV samples from
`Opv2vDataset`, ego-first groups of CAVs from `Opv2vGroupDataset`. A missing or corrupt file
raises `DatasetError` naming it; with `on_error="skip"` the sample is skipped, counted in
`skipped` and reported by a `DatasetWarning`.
"""

from __future__ import annotations

import bisect
import math
import os
import re
import warnings
from collections import OrderedDict
from pathlib import Path
from typing import Any, Callable, Literal

import cv2
import numpy as np
import torch
from torch.utils.data import Dataset

from coperc.data.annotation import Opv2vAnnotation, read_annotation
from coperc.data.errors import DatasetError, DatasetWarning, file_error
from coperc.data.layout import BEV_FILES, VISIBILITY_FILES, SampleKey
from coperc.geometry import BevGrid, invert

_YAML_NAME = re.compile(r"\d+\.yaml")

OnError = Literal["fail", "skip"]


# --- images ------------------------------------------------------------------------------------

def _read_png(path: Path, flags: int) -> np.ndarray:
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        raise file_error(path, "missing file") from None
    except OSError as exc:
        raise file_error(path, f"cannot read: {exc.strerror}") from None
    image = cv2.imdecode(np.frombuffer(data, np.uint8), flags) if data else None
    if image is None:
        raise file_error(path, "not a readable PNG image (corrupt or truncated)")
    return image


def _read_mask(path: Path, grid: BevGrid) -> np.ndarray:
    image = _read_png(path, cv2.IMREAD_UNCHANGED)
    if image.ndim == 3:  # OPV2V's labels may be saved as colour images; any channel lit counts
        image = image.max(axis=2)
    if image.shape != (grid.height, grid.width):
        raise file_error(path, f"is {image.shape[0]}x{image.shape[1]} pixels, expected the "
                               f"{grid.height}x{grid.width} BEV grid")
    return image > 0


# --- datasets ----------------------------------------------------------------------------------

def _is_int(name: str) -> bool:
    return re.fullmatch(r"-?\d+", name) is not None


def _scan(split_dir: Path) -> list[SampleKey]:
    keys = []
    for scenario in sorted(e.name for e in os.scandir(split_dir) if e.is_dir()):
        scenario_dir = split_dir / scenario
        cavs = [(int(e.name), e.name) for e in os.scandir(scenario_dir) if e.is_dir() and _is_int(e.name)]
        # Roadside units have negative ids in the OPV2V family; they must never come first (ego).
        for cav, name in sorted(cavs, key=lambda c: (c[0] < 0, c[0])):
            folder = scenario_dir / name
            stems = sorted(name[:-5] for name in os.listdir(folder) if _YAML_NAME.fullmatch(name))
            keys.extend(SampleKey(scenario, cav, stem, folder) for stem in stems)
    return keys


class Opv2vDataset(Dataset):
    """Single-CAV samples of an OPV2V-layout split (coperc-written or real OPV2V).

    Each item is a dict of tensors in the conventions of docs/conventions.md:
      images (Ncam, 3, H, W) float32 in [0, 1], RGB;  intrinsics (Ncam, 3, 3) float32 (rescaled
      with image_size);  cam_to_ego (Ncam, 4, 4) float32, OpenCV camera axes -> this CAV's
      vehicle frame;  bev (3, Hb, Wb) float32 (vehicle, drivable, lane);  visibility,
      visibility_corp (Hb, Wb) float32;  pose (4, 4) float64 vehicle-to-world (coperc world);
      scenario (str), cav_id (int, whether its folder is zero-padded or not), timestamp (int).
    Label pixels > 0 are 1. Indexing lists folders only; files are read when an item is asked for.

    The maps are a `BevGrid` centred on the origin of the sample's "vehicle frame" (cam_to_ego,
    pose, agent_to_ego all use it). For coperc's files that is the vehicle frame itself. Real
    OPV2V maps centre their cells half a cell forward and left of coperc's, so for them that
    frame is the vehicle frame moved by that half cell (`Opv2vAnnotation.bev_to_vehicle`, 0.195 m
    each way on OPV2V's grid): the pixels stay as OPV2V drew them, and every cell lies where
    coperc's grid geometry says it does.

    on_error: "fail" raises DatasetError on a bad sample; "skip" warns (DatasetWarning), records
    the file in `skipped` and returns the next good sample instead. With DataLoader workers
    each worker keeps its own `skipped`.
    max_agents, comm_range_m: used by `group` (ego included in max_agents).
    image_size: (height, width) to resize camera images to, or None to keep them.
    recent_samples: keep the last that many samples read in memory and hand them out again (the
    same dict: callers must not change it). A reader of every CAV's group at a timestamp meets
    each sample once per ego; this reads it once.
    """

    def __init__(self, root: str | Path, split: str, *, on_error: OnError = "fail", max_agents: int = 5,
                 comm_range_m: float = 70.0, image_size: tuple[int, int] | None = None, recent_samples: int = 0):
        if on_error not in ("fail", "skip"):
            raise ValueError(f"on_error: expected 'fail' or 'skip', got {on_error!r}")
        if max_agents < 1:
            raise ValueError(f"max_agents: expected at least 1, got {max_agents}")
        if image_size is not None and (len(image_size) != 2 or min(image_size) < 1):
            raise ValueError(f"image_size: expected (height, width) of positive ints, got {image_size!r}")
        self.root = Path(root)
        self.split = split
        self.on_error = on_error
        self.max_agents = int(max_agents)
        self.comm_range_m = float(comm_range_m)
        self.image_size = None if image_size is None else (int(image_size[0]), int(image_size[1]))
        split_dir = self.root / split
        if not split_dir.is_dir():
            raise file_error(split_dir, "no such dataset folder")
        self.keys: list[SampleKey] = _scan(split_dir)
        if not self.keys:
            raise file_error(split_dir, "no samples (<scenario>/<cav_id>/<timestamp>.yaml) found")
        self.frames: dict[tuple[str, str], list[SampleKey]] = {}
        self.tracks: dict[tuple[str, int], list[SampleKey]] = {}  # each CAV's samples, in time order
        for key in self.keys:
            self.frames.setdefault((key.scenario, key.timestamp), []).append(key)
            self.tracks.setdefault((key.scenario, key.cav_id), []).append(key)
        for track in self.tracks.values():
            track.sort(key=lambda k: int(k.timestamp))
        self.skipped: dict[str, str] = {}
        self._bad: set[int] = set()
        self._recent: OrderedDict[SampleKey, dict[str, Any]] = OrderedDict()
        self._recent_size = int(recent_samples)

    def __len__(self) -> int:
        return len(self.keys)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return _get_with_policy(self, len(self.keys), index, lambda i: self.load(self.keys[i]), self._bad)

    def annotation(self, index: int) -> Opv2vAnnotation:
        """The parsed yaml of sample `index` (DatasetError if it is bad, whatever on_error says)."""
        return read_annotation(self.keys[index].yaml_path)

    def load(self, key: SampleKey, annotation: Opv2vAnnotation | None = None) -> dict[str, Any]:
        """Read one sample (raises DatasetError naming the bad file; no skipping here)."""
        if key in self._recent:
            self._recent.move_to_end(key)
            return self._recent[key]
        sample = self._read(key, annotation)
        if self._recent_size:
            self._recent[key] = sample
            if len(self._recent) > self._recent_size:
                self._recent.popitem(last=False)
        return sample

    def _read(self, key: SampleKey, annotation: Opv2vAnnotation | None) -> dict[str, Any]:
        ann = annotation if annotation is not None else read_annotation(key.yaml_path)
        images, intrinsics, size = [], [], None
        for i in range(len(ann.intrinsics)):
            path = key.png(f"camera{i}")
            image = _read_png(path, cv2.IMREAD_COLOR)[..., ::-1]  # BGR on disk
            size = size or image.shape[:2]
            if image.shape[:2] != size:
                raise file_error(path, f"is {image.shape[1]}x{image.shape[0]} pixels, camera0 is "
                                       f"{size[1]}x{size[0]}")
            k = ann.intrinsics[i].copy()
            if self.image_size is not None and image.shape[:2] != self.image_size:
                h, w = self.image_size
                shrink = h * w < image.shape[0] * image.shape[1]
                # Pixel coordinates are continuous with the image corner at 0 (cx = W/2 is the
                # centre), so resizing scales the first two rows of K by the size ratios.
                k[0] *= w / image.shape[1]
                k[1] *= h / image.shape[0]
                image = cv2.resize(image, (w, h), interpolation=cv2.INTER_AREA if shrink else cv2.INTER_LINEAR)
            images.append(np.ascontiguousarray(image))
            intrinsics.append(k)
        # The maps are a BevGrid centred on the BEV frame (the vehicle frame except for real OPV2V).
        cam_to_ego = invert(ann.bev_to_vehicle) @ ann.cam_to_vehicle
        bev = np.stack([_read_mask(key.png(name), ann.grid) for name in BEV_FILES])
        vis, corp = (_read_mask(key.png(name), ann.grid) for name in VISIBILITY_FILES)
        aux = self._aux_labels(key, len(images), size)
        return {**aux,
            "images": torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float().div_(255.0),
            "intrinsics": torch.from_numpy(np.stack(intrinsics)).float(),
            "cam_to_ego": torch.from_numpy(cam_to_ego).float(),
            "bev": torch.from_numpy(bev).float(),
            "visibility": torch.from_numpy(vis).float(),
            "visibility_corp": torch.from_numpy(corp).float(),
            "pose": torch.from_numpy(ann.bev_pose),
            "scenario": key.scenario,
            "cav_id": key.cav_id,
            "timestamp": int(key.timestamp),
            "weather": ann.weather,
        }

    def _aux_labels(self, key: SampleKey, cameras: int, size: tuple[int, int] | None) -> dict[str, torch.Tensor]:
        """"depth" (Ncam, H, W) metres and "pixel_labels" (Ncam, H, W) long from `coperc dataset
        --aux-labels` files, resized (nearest) like the images; {} for a sample without them."""
        if not key.png("depth0").is_file():
            return {}
        depths, labels = [], []
        for i in range(cameras):
            for name, out, scale in ((f"depth{i}", depths, 1e-3), (f"labels{i}", labels, 1)):
                path = key.png(name)
                plane = _read_png(path, cv2.IMREAD_UNCHANGED)
                if plane.ndim != 2 or plane.shape != size:
                    raise file_error(path, f"is {plane.shape[::-1]} pixels, expected one {size[1]}x{size[0]} plane")
                if self.image_size is not None and plane.shape != self.image_size:
                    plane = cv2.resize(plane, self.image_size[::-1], interpolation=cv2.INTER_NEAREST)
                out.append(plane.astype(np.float32) * scale if scale != 1 else plane.astype(np.int64))
        return {"depth": torch.from_numpy(np.stack(depths)), "pixel_labels": torch.from_numpy(np.stack(labels))}

    def peer_sample(self, peer: SampleKey, delay: int) -> SampleKey | None:
        """`peer`'s newest sample at least `delay` timestamps (simulated frames) older than `peer`
        itself: what its message shows when the link takes that long (None: none so old)."""
        if delay <= 0:
            return peer
        track = self.tracks[(peer.scenario, peer.cav_id)]
        at = bisect.bisect_right(track, int(peer.timestamp) - delay, key=lambda k: int(k.timestamp))
        return track[at - 1] if at else None

    def group(self, ego: SampleKey, peer_delay: int = 0) -> dict[str, Any]:
        """The ego and the other CAVs of its scenario at its timestamp, padded to `max_agents`.

        peer_delay: the peers are seen as they were `peer_delay` simulated frames earlier (their
        newest sample at least that old, see `peer_sample`), placed with their pose then: what a
        link with that latency delivers. A CAV with no sample that old is left out.
        Peers within `comm_range_m` (2-D distance between vehicle positions) are taken nearest
        first. Per-agent keys gain a leading A axis (cam_to_ego stays each camera in its own
        agent's vehicle frame); `present` (A,) bool marks real agents, `agent_to_ego` (A, 4, 4)
        float32 maps each agent's vehicle frame into the ego's, `cav_id` (A,) int64 is -1 for
        padding, `timestamps` (A,) int64 the time of each agent's sample (-1 for padding). Padding
        is zeros, with identity for transforms and intrinsics. A bad ego file
        raises DatasetError; a bad peer raises too with on_error="fail", else it is left out.
        """
        agents = [self.load(ego)]
        ego_pose = agents[0]["pose"].numpy()
        candidates = []
        for now in self.frames[(ego.scenario, ego.timestamp)]:
            key = self.peer_sample(now, peer_delay) if now != ego else None
            if key is None:
                continue
            try:
                ann = read_annotation(key.yaml_path)
            except DatasetError as exc:
                self._record(exc)
                continue
            distance = math.hypot(*(ann.bev_pose[:2, 3] - ego_pose[:2, 3]))
            if distance <= self.comm_range_m:
                candidates.append((distance, key.cav_id, key, ann))
        for _, _, key, ann in sorted(candidates, key=lambda c: c[:2]):
            if len(agents) == self.max_agents:
                break
            try:
                sample = self.load(key, ann)
                for name in ("images", "intrinsics", "bev"):
                    if sample[name].shape != agents[0][name].shape:
                        raise file_error(key.yaml_path, f"'{name}' is {tuple(sample[name].shape)}, "
                                                        f"the ego's is {tuple(agents[0][name].shape)}")
            except DatasetError as exc:
                self._record(exc)
                continue
            agents.append(sample)
        return _stack_agents(agents, self.max_agents, ego_pose)

    def _record(self, exc: DatasetError) -> None:
        """Raise `exc` under on_error="fail"; otherwise count it and warn once per file."""
        if self.on_error == "fail":
            raise exc
        where = str(exc.path) if exc.path is not None else str(exc)
        if where not in self.skipped:
            self.skipped[where] = str(exc)
            warnings.warn(f"skipping bad sample: {exc}", DatasetWarning, stacklevel=3)


def _get_with_policy(dataset: Opv2vDataset, count: int, index: int,
                     load: Callable[[int], dict[str, Any]], bad: set[int]) -> dict[str, Any]:
    """load(index); under on_error="skip" a bad item is remembered and the next good one returned."""
    if not -count <= index < count:
        raise IndexError(f"index {index} out of range for {count} items")
    index %= count
    for step in range(count):
        i = (index + step) % count
        if i in bad:
            continue
        try:
            return load(i)
        except DatasetError as exc:
            dataset._record(exc)
            bad.add(i)
    raise file_error(dataset.root / dataset.split, "every sample was skipped as bad")


def _stack_agents(agents: list[dict[str, Any]], max_agents: int, ego_pose: np.ndarray) -> dict[str, Any]:
    first = agents[0]
    out: dict[str, Any] = {}
    for name in ("images", "bev", "visibility", "visibility_corp"):
        out[name] = torch.zeros((max_agents, *first[name].shape), dtype=first[name].dtype)
    for name in ("intrinsics", "cam_to_ego", "pose"):
        eye = torch.eye(first[name].shape[-1], dtype=first[name].dtype)
        out[name] = eye.expand(max_agents, *first[name].shape).clone()
    out["agent_to_ego"] = torch.eye(4).expand(max_agents, 4, 4).clone()
    out["present"] = torch.zeros(max_agents, dtype=torch.bool)
    out["cav_id"] = torch.full((max_agents,), -1, dtype=torch.int64)
    out["timestamps"] = torch.full((max_agents,), -1, dtype=torch.int64)
    world_to_ego = invert(ego_pose)
    for a, sample in enumerate(agents):
        for name in ("images", "bev", "visibility", "visibility_corp", "intrinsics", "cam_to_ego", "pose"):
            out[name][a] = sample[name]
        out["agent_to_ego"][a] = torch.from_numpy(world_to_ego @ sample["pose"].numpy()).float()
        out["present"][a] = True
        out["cav_id"][a] = sample["cav_id"]
        out["timestamps"][a] = sample["timestamp"]
    out["scenario"] = first["scenario"]
    out["timestamp"] = first["timestamp"]
    return out


class Opv2vGroupDataset(Dataset):
    """Cooperative samples: one `Opv2vDataset.group` per (scenario, timestamp, ego).

    egos="first": the first CAV folder present at each timestamp is the ego, as OpenCOOD/CoBEVT
    evaluate; egos="all": every CAV takes a turn. A group whose ego is bad is skipped under the
    dataset's on_error="skip" (the next good group is returned), like single samples.
    """

    def __init__(self, dataset: Opv2vDataset, egos: Literal["first", "all"] = "first"):
        if egos not in ("first", "all"):
            raise ValueError(f"egos: expected 'first' or 'all', got {egos!r}")
        self.dataset = dataset
        frames = sorted(dataset.frames.items(), key=lambda item: (item[0][0], int(item[0][1])))
        self.egos: list[SampleKey] = [
            key for _, keys in frames for key in (keys[:1] if egos == "first" else keys)]
        self._bad: set[int] = set()

    def __len__(self) -> int:
        return len(self.egos)

    def __getitem__(self, index: int) -> dict[str, Any]:
        return _get_with_policy(self.dataset, len(self.egos), index,
                                lambda i: self.dataset.group(self.egos[i]), self._bad)
