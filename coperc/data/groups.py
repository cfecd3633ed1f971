"""Cooperative groups of a dataset split held in memory, for training and scoring CooperativeTVB.

One item per (scenario, timestamp, ego): the ego and up to `max_agents - 1` CAVs within
`comm_range_m`, as `Opv2vDataset.group` assembles them. Each CAV sample is stored once (uint8
images, as SplitInMemory), however many groups it is in and however much padding a group has;
a group is a row of indices into that pool. Targets are the ego's (bool).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch

from coperc.data.errors import DatasetError
from coperc.data.opv2v import Opv2vDataset, Opv2vGroupDataset
from coperc.progress import progress


@dataclass
class GroupsInMemory:
    """Every group of one split.

    Pool of CAV samples: images uint8 (P, Ncam, 3, H, W), intrinsics (P, Ncam, 3, 3), cam_to_ego
    (P, Ncam, 4, 4). Groups: slots (G, A) int64 pool index (-1: no agent), present (G, A) bool
    (agent 0 the ego; present agents come first), agent_to_ego (G, A, 4, 4) float32, age (G, A)
    int64 how many simulated frames each agent's sample is older than the ego's; the ego's
    targets bev bool (G, 3, Hb, Wb), visibility and visibility_corp bool (G, Hb, Wb).
    `names` are "scenario/ego_cav/timestamp"; `skipped` lists bad files left out (path -> reason).
    Groups read from a feature cache (coperc.data.feature_cache) hold `features` and no images
    (images has length 0).
    """

    images: torch.Tensor
    intrinsics: torch.Tensor
    cam_to_ego: torch.Tensor
    slots: torch.Tensor
    present: torch.Tensor
    agent_to_ego: torch.Tensor
    age: torch.Tensor
    bev: torch.Tensor
    visibility: torch.Tensor
    visibility_corp: torch.Tensor
    names: list[str]
    skipped: dict[str, str]
    features: torch.Tensor | None = None  # (P, C, h, w): the pool's BEV features, see cache_features

    @classmethod
    def load(cls, root: str | Path, split: str, *, limit: int | None = None, max_agents: int = 5,
             comm_range_m: float = 70.0, egos: Literal["first", "all"] = "first",
             peer_delay: int = 0) -> GroupsInMemory:
        """Read the groups of `split` of the OPV2V-layout folder `root` (the first `limit` of them).

        egos: "first" (the first CAV at each timestamp, as OpenCOOD evaluates) or "all" (every CAV
        takes a turn). peer_delay: peers as they were that many simulated frames earlier
        (`Opv2vDataset.group`). A group whose ego is bad is left out; a bad peer is left out of
        its group.
        """
        # Every CAV of a timestamp takes its turn as ego with the same peers, so the groups of a
        # timestamp share their samples: the last few are kept rather than read again.
        data = Opv2vDataset(root, split, on_error="skip", max_agents=max_agents, comm_range_m=comm_range_m,
                            recent_samples=4 * max_agents)
        ego_keys = Opv2vGroupDataset(data, egos=egos).egos
        ego_keys = ego_keys[:limit] if limit else ego_keys
        pool: dict[str, int] = {}
        pooled: dict[str, list[torch.Tensor]] = {"images": [], "intrinsics": [], "cam_to_ego": []}
        rows: dict[str, list[torch.Tensor]] = {k: [] for k in
                                               ("slots", "present", "agent_to_ego", "age", "bev",
                                                "visibility", "visibility_corp")}
        names = []
        for i in progress(range(len(ego_keys)), len(ego_keys), f"loading {split} groups", unit="groups"):
            key = ego_keys[i]
            try:
                group = data.group(key, peer_delay)
            except DatasetError as exc:
                data._record(exc)
                continue
            slots = torch.full((max_agents,), -1, dtype=torch.int64)
            for a in range(max_agents):
                if not group["present"][a]:
                    continue
                name = f"{key.scenario}/{int(group['cav_id'][a])}/{int(group['timestamps'][a])}"
                if name not in pool:
                    pool[name] = len(pool)
                    pooled["images"].append((group["images"][a] * 255.0).round().to(torch.uint8))
                    pooled["intrinsics"].append(group["intrinsics"][a])
                    pooled["cam_to_ego"].append(group["cam_to_ego"][a])
                slots[a] = pool[name]
            rows["slots"].append(slots)
            rows["present"].append(group["present"])
            rows["agent_to_ego"].append(group["agent_to_ego"])
            rows["age"].append(torch.where(group["present"], int(key.timestamp) - group["timestamps"], 0))
            rows["bev"].append(group["bev"][0] > 0.5)
            rows["visibility"].append(group["visibility"][0] > 0.5)
            rows["visibility_corp"].append(group["visibility_corp"][0] > 0.5)
            names.append(f"{key.scenario}/{key.cav_id}/{int(key.timestamp):06d}")
        if not names:
            raise DatasetError(f"{Path(root) / split}: every group was skipped as bad", Path(root) / split)
        stacked = {k: torch.stack(v) for k, v in (pooled | rows).items()}
        return cls(names=names, skipped=dict(data.skipped), **stacked)

    def __len__(self) -> int:
        return len(self.names)

    def drop_peers(self, probability: float, generator: torch.Generator) -> GroupsInMemory:
        """A copy where each peer of each group is lost with `probability` (independent draws;
        the ego is never lost); present agents stay first. The pool is shared, not copied."""
        lost = torch.rand(self.present.shape, generator=generator) < probability
        lost[:, 0] = False
        present = self.present & ~lost
        order = torch.argsort((~present).to(torch.int8), dim=1, stable=True)   # present first

        def take(t: torch.Tensor) -> torch.Tensor:
            return torch.gather(t, 1, order.reshape(order.shape + (1,) * (t.dim() - 2)).expand_as(t))

        return dataclasses.replace(self, present=take(present), slots=take(torch.where(present, self.slots, -1)),
                                   agent_to_ego=take(self.agent_to_ego), age=take(self.age))

    @property
    def max_agents(self) -> int:
        """A, the padded number of agents per group."""
        return self.slots.shape[1]

    @torch.inference_mode()
    def cache_features(self, encoder: torch.nn.Module, batch_size: int = 16, device: str = "cpu") -> None:
        """Run a (frozen) encoder once over every pooled CAV sample and keep its BEV features;
        from then on `batch` hands out "features" instead of images (much cheaper to train on)."""
        if len(self.images) != len(self.intrinsics):
            raise ValueError("these groups hold no images (read from a feature cache): nothing to encode")
        was_training = encoder.training
        encoder.eval()
        chunks = []
        starts = range(0, len(self.images), batch_size)
        for start in progress(starts, len(starts), "caching encoder features", unit="batches"):
            part = slice(start, start + batch_size)
            chunks.append(encoder(self.images[part].to(device).float().div_(255.0),
                                  self.intrinsics[part].to(device), self.cam_to_ego[part].to(device)).cpu())
        encoder.train(was_training)
        self.features = torch.cat(chunks).clone()  # out of inference mode: usable in autograd graphs

    def batch(self, index: torch.Tensor, device: torch.device | str = "cpu",
              trim: bool = True) -> dict[str, torch.Tensor]:
        """CooperativeTVB's batch dict for group indices `index`.

        images (B, A, Ncam, 3, H, W) float in [0, 1], intrinsics, cam_to_ego, present (B, A),
        agent_to_ego (B, A, 4, 4), and the ego's bev (B, 3, Hb, Wb), visibility, visibility_corp
        (B, Hb, Wb) float. Absent slots hold zeros (identity intrinsics and transforms); with
        `trim`, A is cut to the largest group in the batch (present agents come first). After
        `cache_features`, "features" (B, A, C, h, w) replaces images, intrinsics and cam_to_ego.
        """
        index = torch.as_tensor(index, dtype=torch.int64)
        present = self.present[index]
        slots = self.slots[index]
        if trim:
            a = max(int(present.sum(dim=1).max()), 1)
            present, slots = present[:, :a], slots[:, :a]
        safe = slots.clamp_min(0)
        keep = present.to(device)

        def gather(pool: torch.Tensor, fill: torch.Tensor) -> torch.Tensor:
            values = pool[safe].to(device)
            shape = keep.shape + (1,) * (values.dim() - 2)
            return torch.where(keep.reshape(shape), values, fill.to(device=device, dtype=values.dtype))

        eye3, eye4 = torch.eye(3), torch.eye(4)
        if self.features is not None:
            inputs = {"features": gather(self.features, torch.zeros(()))}
        else:
            inputs = {"images": gather(self.images, torch.zeros(())).float().div_(255.0),
                      "intrinsics": gather(self.intrinsics, eye3),
                      "cam_to_ego": gather(self.cam_to_ego, eye4)}
        return {
            **inputs,
            "present": keep,
            "agent_to_ego": self.agent_to_ego[index][:, :slots.shape[1]].to(device),
            "bev": self.bev[index].to(device).float(),
            "visibility": self.visibility[index].to(device).float(),
            "visibility_corp": self.visibility_corp[index].to(device).float(),
        }
