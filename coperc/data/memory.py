"""A whole dataset split held in memory as compact tensors, for training and evaluation.

Decoding nine PNGs per sample costs far more than a training step of the CPU-sized models,
so a split is read once (uint8 images, bool targets: about 150 kB per sample at the default
size) and batches are sliced from memory.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import torch

from coperc.data.errors import DatasetError
from coperc.data.opv2v import Opv2vDataset
from coperc.progress import progress


@dataclass
class SplitInMemory:
    """Every sample of one split: images uint8 (S, Ncam, 3, H, W), bev bool (S, 3, Hb, Wb), ...

    `skipped` lists the files that were bad and left out (path -> reason).
    """

    images: torch.Tensor
    intrinsics: torch.Tensor
    cam_to_ego: torch.Tensor
    bev: torch.Tensor
    visibility: torch.Tensor
    names: list[str]
    skipped: dict[str, str]
    depth: torch.Tensor | None = None          # (S, Ncam, H, W) uint16 millimetres (--aux-labels data)
    pixel_labels: torch.Tensor | None = None   # (S, Ncam, H, W) uint8
    weather: list[str | None] | None = None     # per sample, where the files say (annotation.weather_label)

    @classmethod
    def load(cls, root: str | Path, split: str, limit: int | None = None) -> SplitInMemory:
        """Read `split` of the OPV2V-layout folder `root` (bad samples are skipped and listed)."""
        data = Opv2vDataset(root, split, on_error="skip")
        keys = data.keys[:limit] if limit else data.keys
        # Filled in place, sample by sample: a list of per-sample tensors stacked at the end needs
        # twice the memory, and with the allocator keeping freed blocks (coperc.allocator) the
        # decoded float images of every sample fragment the heap to about 1 MB a sample more.
        columns: dict[str, torch.Tensor] = {}
        names, weather = [], []
        for index in progress(range(len(keys)), len(keys), f"loading {split}", unit="samples"):
            sample = data[index]
            row = {"images": (sample["images"] * 255.0).round_().to(torch.uint8),
                   "intrinsics": sample["intrinsics"], "cam_to_ego": sample["cam_to_ego"],
                   "bev": sample["bev"] > 0.5, "visibility": sample["visibility"] > 0.5}
            if "depth" in sample:
                row["depth"] = (sample["depth"] * 1000.0).round_().clamp_(0, 65535).to(torch.int32).to(torch.uint16)
                row["pixel_labels"] = sample["pixel_labels"].to(torch.uint8)
            if columns and set(row) != set(columns):
                raise DatasetError(f"{root}/{split}: sample {sample['scenario']}/{sample['cav_id']}/"
                                   f"{sample['timestamp']} {'lacks' if len(row) < len(columns) else 'has'} the "
                                   f"--aux-labels files that the first sample {'has' if len(row) < len(columns) else 'lacks'}")
            if not columns:
                columns = {k: torch.empty((len(keys), *v.shape), dtype=v.dtype) for k, v in row.items()}
            slot = len(names)   # skipped samples leave no gap
            for key, value in row.items():
                columns[key][slot] = value
            names.append(f"{sample['scenario']}/{sample['cav_id']}/{sample['timestamp']:06d}")
            weather.append(sample["weather"])
        stacked = {k: v[:len(names)] for k, v in columns.items()}
        return cls(names=names, skipped=dict(data.skipped), weather=weather, **stacked)

    def __len__(self) -> int:
        return len(self.names)

    def batch(self, index: torch.Tensor, device: torch.device | str = "cpu") -> dict[str, torch.Tensor]:
        """The model's batch dict (the tensors of docs/conventions.md, float) for sample indices `index`;
        with aux labels also "depth" (metres) and "pixel_labels" (long)."""
        out = {
            "images": self.images[index].to(device).float().div_(255.0),
            "intrinsics": self.intrinsics[index].to(device),
            "cam_to_ego": self.cam_to_ego[index].to(device),
            "bev": self.bev[index].to(device).float(),
            "visibility": self.visibility[index].to(device).float(),
        }
        if self.depth is not None:
            out["depth"] = self.depth[index].to(torch.int32).to(device).float().mul_(1e-3)
            out["pixel_labels"] = self.pixel_labels[index].to(device).long()
        return out
