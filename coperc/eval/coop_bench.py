"""`coperc bench coop`: the cooperative benchmark on a dataset split, the analogue of the paper's Table II.

Every group of the split (the first CAV at each timestamp is the ego, as OpenCOOD evaluates;
its peers are the other CAVs within `comm_range_m`) is scored with:

- no fusion: the CVT baseline and TVB on the ego's own cameras;
- map fusion of the peers' TVB confidence maps, warped into the ego frame: mean, max, BAF
  (the ego TVB's BAF across vehicles) and parameter-free attention (`coperc.fusion.strategies`);
- feature fusion of the peers' BEV features by trained cooperative TVBs: F-Cooper, AttFuse,
  V2VNet, DiscoNet (`coperc.fusion.feature_level`), one or more checkpoints each (training seeds).

Under link conditions: "perfect" (peers as captured at the ego's timestamp) and a degraded link
(`latency_ms` late: each peer as it was at its newest stored sample at least that old, placed
with its pose then; `loss`: each peer's message lost independently with that probability,
seeded). And, under the perfect link, for each per-message byte budget (bytes per frame, the
96-byte header included), every peer's payload (the confidence map for map fusion, the BEV
features for feature fusion) goes through `comm.budget.choose_representation` and the codecs,
as in `coperc run`: accuracy against bytes. The budget sweep uses the first checkpoint of each
feature fusion; the two link conditions use all of them.

Peers' loss is drawn independently per message, not with the Gilbert-Elliott bursts of the run's
channel model, and latency is a whole number of stored frames: a split written with stride 1 at
10 Hz gives exactly 100 ms; the mean age actually used is in the results ("peer_age_ms").
"""

from __future__ import annotations

import math
import time
from collections import defaultdict
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from coperc.comm.budget import choose_representation
from coperc.comm.codecs import decode
from coperc.comm.wire import PayloadKind
from coperc.data.groups import GroupsInMemory
from coperc.eval.evaluate import finite_or_none
from coperc.eval.metrics import IoUAccumulator
from coperc.fusion import (KNOWN_STRATEGIES, AgentFeatures, AgentMaps, FeatureLevelFusion, FusionInput,
                           FusionStrategy, build_strategies)
from coperc.models.config import NUM_CLASSES
from coperc.models.coop import CooperativeTVB
from coperc.models.cvt import CVT
from coperc.models.tvb import TVB
from coperc.progress import progress
from coperc.sim.bev import CLASS_NAMES
from coperc.warp import warp

DEFAULT_BUDGETS: tuple[int | None, ...] = (None, 100_000, 30_000, 10_000, 3_000, 1_000)


@dataclass(frozen=True)
class LinkCondition:
    """How peers' messages reach the ego: `latency_ms` late, each lost with probability `loss`."""

    name: str
    latency_ms: float = 0.0
    loss: float = 0.0


DEFAULT_CONDITIONS = (LinkCondition("perfect"), LinkCondition("100 ms, 20 % loss", 100.0, 0.2))


@dataclass
class BenchModels:
    """What is scored: the single-agent TVB (its encoder gives every agent's features, its maps
    feed map fusion), the CVT baseline (None: its row is left out) and the cooperative TVBs,
    row -> one or more (label, model). A row is the fusion's name, or "name:tag" for a variant
    (e.g. "attfuse:augmented", trained another way)."""

    tvb: TVB
    cvt: CVT | None
    coop: dict[str, list[tuple[str, CooperativeTVB]]]


def _budget_label(budget: int | None) -> str:
    return "unlimited" if budget is None else f"{budget}"


class _Sent:
    """Encode one array through the link budget and back, counting the bytes."""

    def __init__(self) -> None:
        self.bytes: dict[tuple[str, int | None], list[int]] = defaultdict(list)

    def __call__(self, array: np.ndarray, kind: PayloadKind, budget: int | None) -> np.ndarray | None:
        decision = choose_representation(array, kind, budget)
        self.bytes[(kind.name.lower(), budget)].append(decision.wire_bytes)
        if not decision.sent:
            return None
        return decode(decision.body, decision.codec, decision.shape)


def _latent_seed(seed: int, pool_index: int) -> int:
    """The seed of one CAV sample's latent draws: its own map and, as the ego, every feature fusion's."""
    return seed * 1_000_003 + pool_index


def _decode(tvb: TVB, features: torch.Tensor, samples: int, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """One CAV's TVB candidates (N, 3, H, W) and fused map (3, H, W), probabilities."""
    generator = torch.Generator().manual_seed(seed)
    out = tvb.decode(features[None], {}, samples=samples, generator=generator, uncertainty=False)
    return torch.sigmoid(out["candidates"][0]), torch.sigmoid(out["fused"][0])


def _peer_maps(tvb: TVB, groups: GroupsInMemory, samples: int, seed: int) -> dict[int, torch.Tensor]:
    """The TVB fused probabilities (3, H, W) of every pooled CAV sample some group has as a peer,
    from the cached features (egos are decoded where their candidates are needed too)."""
    pool = groups.slots[:, 1:][groups.present[:, 1:]].unique().tolist()
    return {p: _decode(tvb, groups.features[p], samples, _latent_seed(seed, p))[1]
            for p in progress(pool, len(pool), "TVB per peer", unit="samples")}


def _peer_delay(latency_ms: float, frame_rate: float) -> int:
    """Latency as whole simulated frames (at least one for any positive latency)."""
    return 0 if latency_ms <= 0 else max(1, math.ceil(latency_ms / 1e3 * frame_rate - 1e-9))


@torch.inference_mode()
def run_coop_bench(data: str | Path, models: BenchModels, *, split: str = "test", samples: int = 10,
                   budgets: Sequence[int | None] = DEFAULT_BUDGETS,
                   conditions: Sequence[LinkCondition] = DEFAULT_CONDITIONS, limit: int | None = None,
                   seed: int = 0, frame_rate: float = 10.0, comm_range_m: float = 70.0,
                   max_agents: int = 5) -> dict[str, Any]:
    """Score every strategy of `models` on `split` of `data`; returns the results.json-style dict
    (see `format_markdown` for the tables). `frame_rate` is the simulation's, to turn latency
    into frames (coperc datasets record it as frame_rate_hz in data_protocol.yaml)."""
    tvb = models.tvb.eval()
    grid = tvb.config.grid
    map_strategies = build_strategies(KNOWN_STRATEGIES, tvb.fusion)
    scores: dict[tuple[str, str, str], IoUAccumulator] = defaultdict(lambda: IoUAccumulator(NUM_CLASSES))
    sent = _Sent()
    meta: dict[str, Any] = {"data": str(data), "split": split, "samples": samples, "seed": seed,
                            "conditions": [], "budgets": [_budget_label(b) for b in budgets]}
    # (score key, strategy): every checkpoint at unlimited bandwidth, the first of each row in the sweep
    every: list[tuple[str, FusionStrategy]] = [(s.name, s) for s in map_strategies]
    first_only = list(every)
    for row, entries in models.coop.items():
        for i, (label, model) in enumerate(entries):
            every.append((f"{row}@{label}", FeatureLevelFusion(model, samples, row)))
            if i == 0:
                first_only.append(every[-1])
    started = time.perf_counter()
    for c_index, condition in enumerate(conditions):
        delay = _peer_delay(condition.latency_ms, frame_rate)
        groups = GroupsInMemory.load(data, split, egos="first", limit=limit, peer_delay=delay,
                                     comm_range_m=comm_range_m, max_agents=max_agents)
        if condition.loss > 0:
            groups = groups.drop_peers(condition.loss, torch.Generator().manual_seed(seed + 7919 * (c_index + 1)))
        groups.cache_features(tvb.encoder)
        peer_maps = _peer_maps(tvb, groups, samples, seed)
        peers = groups.present[:, 1:]
        ages = groups.age[:, 1:][peers].double() * 1e3 / frame_rate
        meta["conditions"].append({
            "name": condition.name, "latency_ms": condition.latency_ms, "loss": condition.loss,
            "groups": len(groups), "peers_per_group": float(peers.sum(dim=1).double().mean()),
            "peer_age_ms": float(ages.mean()) if ages.numel() else 0.0})
        sweep = budgets if c_index == 0 else (None,)
        for g in progress(range(len(groups)), len(groups), f"bench {condition.name}", unit="groups"):
            slots = groups.slots[g][groups.present[g]].tolist()
            to_ego = groups.agent_to_ego[g][:len(slots)]
            target = groups.bev[g].numpy()
            if models.cvt is not None and c_index == 0:
                ego = slots[0]
                out = models.cvt({"images": groups.images[ego:ego + 1].float() / 255.0,
                                  "intrinsics": groups.intrinsics[ego:ego + 1],
                                  "cam_to_ego": groups.cam_to_ego[ego:ego + 1]})
                scores[(condition.name, "unlimited", "cvt")].add(torch.sigmoid(out["fused"][0]).numpy(), target)
            # the ego's candidates (for BAF across vehicles) and map, drawn as a peer's map would be
            ego_candidates, ego_fused = _decode(tvb, groups.features[slots[0]], samples, _latent_seed(seed, slots[0]))
            for budget in sweep:
                agents, features = [], [AgentFeatures(groups.features[slots[0]], torch.eye(4))]
                for k, p in enumerate(slots[1:], start=1):
                    got = sent(peer_maps[p].numpy(), PayloadKind.CONFIDENCE, budget)
                    if got is not None:
                        warped, valid = warp(torch.from_numpy(np.ascontiguousarray(got)), to_ego[k], grid)
                        agents.append(AgentMaps(warped, valid))
                    got = sent(groups.features[p].numpy(), PayloadKind.FEATURES, budget) if models.coop else None
                    if got is not None:
                        features.append(AgentFeatures(torch.from_numpy(np.ascontiguousarray(got)), to_ego[k]))
                inputs = FusionInput(ego=ego_candidates, ego_fused=ego_fused, agents=agents,
                                     features=features, seed=_latent_seed(seed, slots[0]))
                label = _budget_label(budget)
                for key, strategy in (every if budget is None else first_only):
                    scores[(condition.name, label, key)].add(strategy.fuse(inputs).numpy(), target)
    meta["wall_s"] = time.perf_counter() - started
    return {"meta": meta, "rows": _rows(scores, sent, models)}


def _rows(scores: dict[tuple[str, str, str], IoUAccumulator], sent: _Sent, models: BenchModels) -> list[dict]:
    """One row per (condition, budget, strategy): IoU averaged over the strategy's checkpoints
    (in the order given: the first is the one the byte sweep uses)."""
    grouped: dict[tuple[str, str, str], list[IoUAccumulator]] = defaultdict(list)
    for (condition, budget, key), acc in scores.items():
        grouped[(condition, budget, key.split("@")[0])].append(acc)
    rows = []
    for (condition, budget, name), accs in grouped.items():
        opv2v = np.stack([a.opv2v() for a in accs])
        cvt = np.stack([a.cvt() for a in accs])
        payload = None if name in ("ego", "cvt") else ("features" if name in models.coop else "confidence")
        budget_key = None if budget == "unlimited" else int(budget)
        wire = sent.bytes.get((payload, budget_key), []) if payload else []
        rows.append({
            "condition": condition, "budget_bytes": budget_key, "strategy": name, "payload": payload,
            "checkpoints": len(accs),
            "iou_opv2v": {c: finite_or_none(v) for c, v in zip(CLASS_NAMES, opv2v.mean(axis=0))},
            "iou_opv2v_std": {c: finite_or_none(v) for c, v in zip(CLASS_NAMES, opv2v.std(axis=0))},
            "iou_cvt": {c: finite_or_none(v) for c, v in zip(CLASS_NAMES, cvt.mean(axis=0))},
            # the first checkpoint alone: what the byte sweep (first checkpoints only) compares with
            "iou_opv2v_first": {c: finite_or_none(v) for c, v in zip(CLASS_NAMES, opv2v[0])},
            "bytes_per_message": float(np.mean(wire)) if wire else None,
            "messages_sent": float(np.mean([b > 0 for b in wire])) if wire else None,
        })
    return rows


ROW_ORDER = ("cvt", "ego", "mean", "max", "attention", "fcooper", "attfuse", "v2vnet", "disconet", "baf")
ROW_TITLES = {"cvt": "No fusion (CVT)", "ego": "No fusion (TVB)", "mean": "Map fusion: mean",
              "max": "Map fusion: max", "attention": "Map fusion: attention (no weights)",
              "fcooper": "F-Cooper", "attfuse": "AttFuse", "v2vnet": "V2VNet", "disconet": "DiscoNet",
              "baf": "TVB-BAF across vehicles"}


def _order(row: str) -> tuple[int, str]:
    name = row.partition(":")[0]
    return (ROW_ORDER.index(name) if name in ROW_ORDER else len(ROW_ORDER), row)


def _title(row: str) -> str:
    name, _, tag = row.partition(":")
    title = ROW_TITLES.get(name, name)
    return f"{title} ({tag})" if tag else title


def format_markdown(result: dict[str, Any]) -> str:
    """The tables: per condition at unlimited bandwidth (Table II's layout, gains over no-fusion TVB),
    then accuracy against bytes per message under the perfect link."""
    rows, meta = result["rows"], result["meta"]
    lines = []
    for condition in meta["conditions"]:
        name = condition["name"]
        table = sorted((r for r in rows if r["condition"] == name and r["budget_bytes"] is None),
                       key=lambda r: _order(r["strategy"]))
        base = next((r for r in table if r["strategy"] == "ego"), None)
        lines += [f"#### {name}: {condition['groups']} groups, {condition['peers_per_group']:.2f} peers per group, "
                  f"peer age {condition['peer_age_ms']:.0f} ms", "",
                  "| strategy | checkpoints | vehicle | drivable | lane | mean | gain over no fusion (TVB) |",
                  "|---|---:|---:|---:|---:|---:|---:|"]
        for r in table:
            cells = []
            for c in CLASS_NAMES:
                v, s = r["iou_opv2v"][c], r["iou_opv2v_std"][c]
                cells.append("—" if v is None else f"{v:.3f}" + (f" ± {s:.3f}" if r["checkpoints"] > 1 else ""))
            mean = _mean(r)
            gain = "" if base is None or r is base else f"{mean - _mean(base):+.3f}"
            lines.append(f"| {_title(r['strategy'])} | {r['checkpoints']} | "
                         + " | ".join(cells) + f" | {mean:.3f} | {gain} |")
        lines.append("")
    first = meta["conditions"][0]["name"]
    sweep = [r for r in rows if r["condition"] == first and r["payload"]]
    budgets = sorted({r["budget_bytes"] for r in sweep}, key=lambda b: math.inf if b is None else b, reverse=True)
    names = sorted({r["strategy"] for r in sweep}, key=_order)
    lines += [f"#### Mean IoU against the byte budget per message ({first} link, the first checkpoint of each "
              f"strategy; bytes actually sent in brackets)", "",
              "| strategy | " + " | ".join(_budget_label(b) for b in budgets) + " |",
              "|---|" + "---:|" * len(budgets)]
    for name in names:
        cells = []
        for b in budgets:
            r = next((r for r in sweep if r["strategy"] == name and r["budget_bytes"] == b), None)
            cells.append("" if r is None else f"{_mean(r, 'iou_opv2v_first'):.3f} ({_bytes(r['bytes_per_message'])})")
        lines.append(f"| {_title(name)} | " + " | ".join(cells) + " |")
    lines.append("")
    return "\n".join(lines)


def _mean(row: dict[str, Any], key: str = "iou_opv2v") -> float:
    values = [v for v in row[key].values() if v is not None]
    return float(np.mean(values)) if values else float("nan")


def _bytes(n: float | None) -> str:
    if n is None:
        return "—"
    return f"{n / 1e3:.1f} kB" if n >= 1e3 else f"{n:.0f} B"


def plot_bytes(result: dict[str, Any], out_png: str | Path) -> None:
    """IoU per class against bytes per message (log axis) for every strategy that sends, with
    the no-fusion TVB as a horizontal line."""
    from matplotlib.figure import Figure

    rows = result["rows"]
    first = result["meta"]["conditions"][0]["name"]
    sweep = [r for r in rows if r["condition"] == first]
    fig = Figure(figsize=(14, 3.6))
    axes = fig.subplots(1, len(CLASS_NAMES))
    base = next((r for r in sweep if r["strategy"] == "ego" and r["budget_bytes"] is None), None)
    for ax, cls in zip(axes, CLASS_NAMES):
        for name in sorted({r["strategy"] for r in sweep if r["payload"]}, key=_order):
            pts = sorted((r["bytes_per_message"], r["iou_opv2v_first"][cls] or 0.0) for r in sweep
                         if r["strategy"] == name and r["bytes_per_message"])
            if pts:
                ax.plot(*zip(*pts), marker="o", ms=3, label=_title(name),
                        ls="--" if name in KNOWN_STRATEGIES else "-")
        if base is not None and base["iou_opv2v"][cls] is not None:
            ax.axhline(base["iou_opv2v"][cls], color="k", lw=0.8, ls=":", label="no fusion (TVB)")
        ax.set_xscale("log"), ax.set_xlabel("bytes per message (log)"), ax.set_title(f"{cls} IoU")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.tight_layout(rect=(0, 0, 0.84, 1))
    fig.legend(handles, labels, loc="center right", fontsize=7, frameon=False)
    fig.savefig(out_png, dpi=110)
