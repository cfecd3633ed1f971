"""A disk cache of cooperative groups together with their frozen encoder's BEV features.

Training a cooperative TVB with the encoder frozen first reads every group of the split (PNG
decoding: minutes for thousands of groups) and then runs the encoder once over every CAV sample
(minutes more). Both give the same tensors for every fusion trained over the same TVB, so the
first run writes them to one file and the others read it in seconds. The file holds no images:
after the encoder has run, training needs only the features.

A file is named by a fingerprint of everything its tensors depend on: the dataset's files (path,
size and modification time of each, links followed), how the groups were assembled, the
encoder's weights and model config, and the device type. Change any of them and the fingerprint
changes, so a stale file is never read; old files are left for the user to delete (the cache
folder holds nothing else). A file that cannot be read is reported and rebuilt.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import sys
from pathlib import Path
from typing import Any

import torch

from coperc.data.groups import GroupsInMemory

FORMAT = 1  # bump when the file's content changes meaning


def default_cache_dir() -> Path:
    """$XDG_CACHE_HOME/coperc/features, or ~/.cache/coperc/features."""
    base = os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache"
    return Path(base) / "coperc" / "features"


def fingerprint(root: str | Path, split: str, encoder: torch.nn.Module, model_description: str,
                device: str, load_options: dict[str, Any]) -> str:
    """The hex digest that names the cache file of `split` of `root` under this encoder."""
    digest = hashlib.sha256()
    digest.update(json.dumps({"format": FORMAT, "root": str(Path(root).resolve()), "split": split,
                              "load": load_options, "model": model_description,
                              "device": torch.device(device).type}, sort_keys=True).encode())
    split_dir = Path(root) / split
    for folder, dirs, files in os.walk(split_dir, followlinks=True):
        dirs.sort()
        for name in sorted(files):
            path = Path(folder) / name
            stat = path.stat()
            digest.update(f"{path.relative_to(split_dir)}\0{stat.st_size}\0{stat.st_mtime_ns}\n".encode())
    for name, tensor in encoder.state_dict().items():
        digest.update(f"{name}\0{tensor.dtype}\0{tuple(tensor.shape)}\n".encode())
        digest.update(tensor.detach().cpu().contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def groups_with_features(root: str | Path, split: str, encoder: torch.nn.Module, model_description: str, *,
                         cache_dir: Path | None, device: str = "cpu", **load_options: Any) -> GroupsInMemory:
    """`GroupsInMemory.load(root, split, **load_options)` with `cache_features(encoder)` done, read
    from `cache_dir` when an earlier call wrote it there (cache_dir None: no cache).

    model_description names the encoder's config (its weights are hashed here; its config, such as
    the pillar heights, is not in its state). The groups read from the cache hold no images.
    """
    if cache_dir is None:
        return _build(root, split, encoder, device, load_options)
    path = Path(cache_dir) / f"{split}-{fingerprint(root, split, encoder, model_description, device, load_options)[:24]}.pt"
    if path.is_file():
        try:
            groups = _from_state(torch.load(path, weights_only=True))
        except Exception as exc:  # noqa: BLE001 - any unreadable file is rebuilt, whatever broke it
            print(f"feature cache {path} cannot be read ({type(exc).__name__}: {exc}); building it again",
                  file=sys.stderr)
        else:
            print(f"{root}/{split}: {len(groups)} groups and their encoder features read from {path}",
                  file=sys.stderr)
            return groups
    groups = _build(root, split, encoder, device, load_options)
    partial = path.with_name(f"{path.name}.{os.getpid()}.partial")
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        torch.save(_state(groups), partial)
        os.replace(partial, path)       # readers see the whole file or none
    except OSError as exc:              # a full disk costs the next run time, not this run its work
        partial.unlink(missing_ok=True)
        print(f"feature cache {path} not written ({exc}); going on without it", file=sys.stderr)
    else:
        print(f"{root}/{split}: groups and encoder features cached in {path} "
              f"({path.stat().st_size / 1e9:.2f} GB)", file=sys.stderr)
    return groups


def _build(root: str | Path, split: str, encoder: torch.nn.Module, device: str,
           load_options: dict[str, Any]) -> GroupsInMemory:
    groups = GroupsInMemory.load(root, split, **load_options)
    groups.cache_features(encoder, device=device)
    return groups


def _state(groups: GroupsInMemory) -> dict[str, Any]:
    state = {field.name: getattr(groups, field.name) for field in dataclasses.fields(groups)}
    # the shape of a sample, no pixels (a slice would be saved with the whole storage under it)
    state["images"] = torch.empty((0,) + groups.images.shape[1:], dtype=groups.images.dtype)
    return {"format": FORMAT, "groups": state}


def _from_state(saved: dict[str, Any]) -> GroupsInMemory:
    if saved.get("format") != FORMAT:
        raise ValueError(f"format {saved.get('format')!r}, this coperc writes {FORMAT}")
    groups = GroupsInMemory(**saved["groups"])
    if groups.features is None or len(groups.features) != len(groups.intrinsics):
        raise ValueError("no encoder features for the pooled samples")
    return groups
