"""Training of TVB and the CVT baseline: every knob is in TrainConfig, read from a small YAML file.

    coperc train --config configs/tvb.yaml --data data/v1 --out runs/tvb

The loop is plain: AdamW, linear warm-up then cosine decay, gradient clipping, bf16 autocast on a
GPU. Every `val_every` steps the model is scored on the validate split; the out folder gets
log.jsonl (one JSON object per logged step), curves.png (loss and IoU), last.pt (weights,
optimiser and step: what --resume reads) and best.pt (weights only, best validation mean IoU:
the file to ship).

Cooperative training: with `fusion` set (fcooper, attfuse, v2vnet, disconet) the model is a
CooperativeTVB (kind "coop_tvb") trained on groups of CAVs (GroupsInMemory: each CAV of a
timestamp takes a turn as ego in training, the first one is the ego in validation; up to
`max_agents` within `comm_range_m`), scored on the ego's targets. `init_from` starts from the
weights of a trained (single-agent) TVB checkpoint. Channel augmentation (cooperative runs):
`augment_delayed` of the batches show every peer `augment_delay` simulated frames old (placed
with its pose then, as a late message is), and each peer is dropped with `augment_loss`; by
default peers are seen at capture time, all of them, with exact poses.

`freeze` keeps TVB parts at their `init_from` weights: they get no gradient, stay in eval mode
(BatchNorm statistics included). A cooperative run does not write them to its checkpoints, which
point at the `init_from` file instead (checkpoint.py, extra["base"]); a single-agent run writes
its whole model, so that its weights stand alone. A cooperative run with the encoder
frozen runs it once over every CAV sample before training and trains on the cached BEV
features: one step then costs about what the decoder costs, and every cooperative model shares
the encoder of the single-agent TVB, as the vehicles of a run do. Those groups and features are
the same for every fusion trained over one TVB: the first run writes them to a disk cache
(`feature_cache`, coperc/data/feature_cache.py) and the others read them in seconds.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from coperc.data.feature_cache import groups_with_features
from coperc.data.groups import GroupsInMemory
from coperc.data.memory import SplitInMemory
from coperc.errors import CopercError
from coperc.eval.evaluate import evaluate
from coperc.models.feature_fusion import KNOWN_FEATURE_FUSIONS, build_feature_fusion
from coperc.models import checkpoint
from coperc.models.config import PRESETS, ModelConfig
from coperc.models.coop import CooperativeTVB
from coperc.models.head import CoarseLatentHead, LatentHead
from coperc.models.tvb import TVB
from coperc.progress import progress
from coperc.validate import expected, fits_type, read_yaml, unknown_keys


class TrainConfigError(CopercError, ValueError):
    """A training config file is missing, malformed, or holds a bad value."""


@dataclass(frozen=True)
class TrainConfig:
    """What to train and how. `model` overrides fields of the ModelConfig preset `preset`."""

    kind: str = "tvb"              # "tvb" or "cvt" ("coop_tvb" is kind "tvb" with `fusion` set)
    preset: str = "tvb"            # a name in coperc.models.config.PRESETS
    model: dict[str, Any] = field(default_factory=dict)
    steps: int = 2000
    batch_size: int = 8
    lr: float = 2e-3
    weight_decay: float = 1e-4
    warmup_steps: int = 100
    grad_clip: float = 5.0
    val_every: int = 250
    val_samples: int = 8           # TVB candidates per frame during validation (cheaper than N)
    val_limit: int = 0             # validate on the first this many samples (0: all)
    seed: int = 0
    threads: int = 0               # torch CPU threads (0: leave torch's default)
    vehicle_target: str = "all"    # "visible": train the vehicle channel on the vehicles this CAV's
                                   # cameras see (a single car cannot know about hidden ones); "all":
                                   # every vehicle in range. Validation always scores "all". With
                                   # `fusion`: the vehicles any CAV sees (the ego's visibility_corp).
    fusion: str = ""               # feature fusion of a cooperative TVB ("" = single agent), one of
                                   # coperc.models.feature_fusion.KNOWN_FEATURE_FUSIONS
    fusion_options: dict[str, Any] = field(default_factory=dict)  # kwargs of build_feature_fusion
    max_agents: int = 5            # agents per cooperative group, ego included
    comm_range_m: float = 70.0     # peers farther from the ego than this are not in its group
    init_from: str = ""            # checkpoint whose TVB weights the model starts from ("" = scratch)
    encoder_from: str = ""         # checkpoint (TVB or CVT) whose cross-view encoder the model starts
                                   # from, its BEV query resampled to this model's query grid; the
                                   # paper's TVB is built on a trained CVT. Applied after init_from.
    freeze: list[str] = field(default_factory=list)  # TVB parts kept at init_from's weights
                                   # (encoder, prior, posterior, flow, decoder, head, fusion)
    fresh: list[str] = field(default_factory=list)  # TVB parts that start at their own initialisation,
                                   # not init_from's weights (a part whose config changed its shape)
    augment_delayed: float = 0.0   # share of cooperative batches whose peers are late ...
    augment_delay: int = 1         # ... by this many simulated frames (their newest stored sample that old)
    augment_loss: float = 0.0      # probability that each peer of a cooperative batch is dropped

    @property
    def model_kind(self) -> str:
        """The checkpoint kind this run trains: "coop_tvb" when `fusion` is set, else `kind`."""
        return CooperativeTVB.kind if self.fusion else self.kind

    def fusion_spec(self) -> dict[str, Any] | None:
        """The cooperative model's fusion as checkpoints store it, or None for a single-agent run."""
        return {"name": self.fusion, "kwargs": dict(self.fusion_options)} if self.fusion else None

    def model_config(self) -> ModelConfig:
        """The ModelConfig this run trains."""
        return dataclasses.replace(PRESETS[self.preset], **{
            k: tuple(v) if isinstance(v, list) else v for k, v in self.model.items()})


def load_train_config(path: str | Path, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """Read a training YAML; every problem is a TrainConfigError naming the file and the key.

    overrides: settings that replace the file's (the command line's --fusion, --init-from); a bad
    one is named as "--<key>".
    """
    path = Path(path)
    doc = read_yaml(path, TrainConfigError, missing="no such training config") or {}
    if not isinstance(doc, dict):
        raise TrainConfigError(f"{path}: expected a mapping of settings, got {type(doc).__name__}")
    fields = {f.name: f for f in dataclasses.fields(TrainConfig)}
    unknown = sorted(set(doc) - set(fields))
    if unknown:
        raise TrainConfigError(f"{path}: {unknown_keys(unknown, fields)}")
    overrides = {k: v for k, v in (overrides or {}).items() if v is not None}
    doc = {**doc, **overrides}

    def where(key: str) -> str:
        return f"--{key.replace('_', '-')}" if key in overrides else f"{path}: {key}"

    defaults = TrainConfig()
    for key, value in doc.items():
        if key not in fields:
            raise TrainConfigError(unknown_keys([where(key)], fields))
        if not fits_type(value, getattr(defaults, key)):
            raise TrainConfigError(expected(where(key), type(getattr(defaults, key)).__name__, value))
    config = TrainConfig(**doc)
    if config.kind not in ("tvb", "cvt", CooperativeTVB.kind):
        raise TrainConfigError(expected(f"{path}: kind", "one of ['coop_tvb', 'cvt', 'tvb']", config.kind))
    if config.fusion and config.fusion not in KNOWN_FEATURE_FUSIONS:
        raise TrainConfigError(f"{where('fusion')}: unknown feature fusion {config.fusion!r}; expected one of "
                               f"{', '.join(KNOWN_FEATURE_FUSIONS)}")
    if config.kind == CooperativeTVB.kind and not config.fusion:
        raise TrainConfigError(f"{path}: kind: coop_tvb needs `fusion` (one of {', '.join(KNOWN_FEATURE_FUSIONS)})")
    if config.fusion and config.kind == "cvt":
        raise TrainConfigError(f"{where('fusion')}: cooperative training is for TVB; kind is 'cvt'")
    for knob in ("freeze", "fresh"):
        bad_parts = sorted(set(getattr(config, knob)) - set(checkpoint.TVB_PARTS))
        if bad_parts:
            raise TrainConfigError(f"{path}: {knob}: unknown part(s) {bad_parts}; expected TVB parts among "
                                   f"{', '.join(checkpoint.TVB_PARTS)}")
    for knob, what in (("fresh", "names TVB parts that do not take init_from's weights"),
                       ("freeze", "frozen parts keep init_from's weights")):
        if getattr(config, knob) and (config.kind == "cvt" or not config.init_from):
            raise TrainConfigError(f"{path}: {knob}: {what}, so a TVB run with init_from is needed")
    if set(config.fresh) & set(config.freeze):
        raise TrainConfigError(f"{path}: fresh and freeze both name {sorted(set(config.fresh) & set(config.freeze))}: "
                               f"a frozen part keeps init_from's weights")
    if not (0.0 <= config.augment_delayed <= 1.0 and 0.0 <= config.augment_loss < 1.0 and config.augment_delay >= 1):
        raise TrainConfigError(f"{path}: augment_*: expected augment_delayed in [0, 1], augment_loss in [0, 1) and "
                               f"augment_delay >= 1, got {config.augment_delayed!r}, {config.augment_loss!r} and "
                               f"{config.augment_delay!r}")
    if (config.augment_delayed or config.augment_loss) and not config.fusion:
        raise TrainConfigError(f"{path}: augment_*: channel augmentation is for cooperative runs (set fusion)")
    if config.max_agents < 1:
        raise TrainConfigError(expected(f"{path}: max_agents", "at least 1", config.max_agents))
    if config.comm_range_m < 0:
        raise TrainConfigError(expected(f"{path}: comm_range_m", "at least 0", config.comm_range_m))
    if config.preset not in PRESETS:
        raise TrainConfigError(expected(f"{path}: preset", f"one of {sorted(PRESETS)}", config.preset))
    if config.vehicle_target not in ("all", "visible"):
        raise TrainConfigError(expected(f"{path}: vehicle_target", "'all' or 'visible'", config.vehicle_target))
    for key in ("steps", "batch_size", "val_every", "val_samples"):
        if getattr(config, key) < 1:
            raise TrainConfigError(expected(f"{path}: {key}", "at least 1", getattr(config, key)))
    try:
        model_config = config.model_config()
    except (TypeError, ValueError) as err:
        raise TrainConfigError(f"{path}: model: {err}") from None
    if config.fusion:
        try:
            build_feature_fusion(config.fusion, model_config.embed_dim, **config.fusion_options)
        except (TypeError, ValueError) as err:
            raise TrainConfigError(f"{path}: fusion_options: {err}") from None
    return config


def learning_rate(config: TrainConfig, step: int) -> float:
    """Linear warm-up to `lr`, then cosine decay to a tenth of it at the last step."""
    if step < config.warmup_steps:
        return config.lr * (step + 1) / config.warmup_steps
    progress_ = (step - config.warmup_steps) / max(config.steps - config.warmup_steps, 1)
    return config.lr * (0.1 + 0.9 * 0.5 * (1.0 + math.cos(math.pi * min(progress_, 1.0))))


def check_grid(model_config: ModelConfig, split: SplitInMemory | GroupsInMemory, where: str) -> None:
    """The dataset's BEV targets must have the model's grid size."""
    shape = tuple(split.bev.shape[-2:])
    if shape != (model_config.bev_height, model_config.bev_width):
        raise TrainConfigError(f"{where}: BEV targets are {shape[0]}x{shape[1]} but the model predicts "
                               f"{model_config.bev_height}x{model_config.bev_width}; set model.bev_height/"
                               f"bev_width/bev_resolution to the dataset's grid")


def plot_curves(log_path: Path, out_png: Path) -> None:
    """Training loss and validation IoU against step, from log.jsonl."""
    from matplotlib.figure import Figure  # no pyplot: no global state, no display needed

    rows = [json.loads(line) for line in log_path.read_text().splitlines() if line.strip()]
    train = [r for r in rows if r["split"] == "train"]
    val = [r for r in rows if r["split"] == "validate"]
    fig = Figure(figsize=(10, 3.8))
    ax_loss, ax_iou = fig.subplots(1, 2)
    if train:
        ax_loss.plot([r["step"] for r in train], [r["total"] for r in train], label="total")
        for key in ("recon", "fused_seg", "iou", "kl_estimate"):
            if key in train[0]:
                ax_loss.plot([r["step"] for r in train], [r[key] for r in train], label=key, lw=0.8)
        ax_loss.legend(fontsize=7)
    ax_loss.set_xlabel("step"), ax_loss.set_title("training loss")
    for name in ("vehicle", "drivable", "lane"):
        ax_iou.plot([r["step"] for r in val], [r["iou_cvt"][name] or 0.0 for r in val], marker=".", label=name)
    ax_iou.set_xlabel("step"), ax_iou.set_title("validation IoU (accumulated)"), ax_iou.set_ylim(0, 1)
    ax_iou.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out_png, dpi=110)


def train(config: TrainConfig, data: str | Path, out: str | Path, *, resume: bool = False,
          device: str = "cpu", feature_cache: Path | None = None) -> dict[str, Any]:
    """Train one model; returns the best validation figures. See the module docstring for files.

    feature_cache: where a cooperative run with the encoder frozen keeps its groups and their
    encoder features between runs (coperc.data.feature_cache); None reads and encodes them anew.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    if config.threads:
        torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    model_config = config.model_config()
    kind, coop = config.model_kind, bool(config.fusion)
    model = checkpoint.build_model(kind, model_config, config.fusion_spec()).to(device)
    frozen = [checkpoint.tvb_part(model, part) for part in config.freeze]
    for part in frozen:
        part.requires_grad_(False)
    trainable = [p for p in model.parameters() if p.requires_grad]
    optimiser = torch.optim.AdamW(trainable, lr=config.lr, weight_decay=config.weight_decay)
    # a cooperative checkpoint points at its frozen parts (a few hundred kB over the TVB every vehicle
    # runs); a single-agent TVB is written whole, so that its best.pt can replace its init_from file
    frozen_save = {"frozen_from": config.init_from or None, "frozen": list(config.freeze)} if coop else {}
    log_path, last_path, best_path = out / "log.jsonl", out / "last.pt", out / "best.pt"
    step, best = 0, {"mean_iou_cvt": -1.0}
    if resume:
        if not last_path.is_file():
            raise TrainConfigError(f"--resume: {last_path} does not exist; start without --resume")
        saved = checkpoint.load(last_path, map_location=device)
        if saved.config != model_config or saved.kind != kind or saved.extra.get("fusion") != config.fusion_spec():
            raise TrainConfigError(f"--resume: {last_path} holds a different model than {kind} "
                                   f"with this config; use a new --out")
        model.load_state_dict(saved.model.state_dict())
        optimiser.load_state_dict(saved.extra["optimizer"])
        step, best = int(saved.extra["step"]), dict(saved.extra["best"])
    else:
        if config.init_from:
            init_weights(model, config.init_from, device, fresh=config.fresh)
        if config.encoder_from:
            init_encoder(model, config.encoder_from, device)

    train_split: SplitInMemory | GroupsInMemory
    val_split: SplitInMemory | GroupsInMemory
    delayed_split: GroupsInMemory | None = None
    if coop:
        def load_groups(split: str, **options: Any) -> GroupsInMemory:
            options |= {"max_agents": config.max_agents, "comm_range_m": config.comm_range_m}
            if "encoder" not in config.freeze:
                return GroupsInMemory.load(data, split, **options)
            return groups_with_features(data, split, model.base.encoder, repr(model_config),
                                        cache_dir=feature_cache, device=device, **options)

        train_split = load_groups("train", egos="all")
        val_split = load_groups("validate", limit=config.val_limit or None, egos="first")
        if config.augment_delayed:
            delayed_split = load_groups("train", egos="all", peer_delay=config.augment_delay)
            if delayed_split.names != train_split.names:
                raise TrainConfigError(f"{data}/train: the groups with late peers do not line up with the others")
    else:
        train_split = SplitInMemory.load(data, "train")
        val_split = SplitInMemory.load(data, "validate", limit=config.val_limit or None)
    check_grid(model_config, train_split, f"{data}/train")
    check_grid(model_config, val_split, f"{data}/validate")
    if not resume and log_path.exists():
        log_path.unlink()     # only once the data has loaded: a bad --data keeps the old run's log

    generator = torch.Generator().manual_seed(config.seed + step)
    order = torch.randperm(len(train_split), generator=generator)
    cursor, last_loss = 0, float("nan")
    autocast = torch.autocast("cuda", dtype=torch.bfloat16, enabled=device.startswith("cuda"))
    started = time.perf_counter()
    remaining = range(step, config.steps)
    for step in progress(remaining, len(remaining), f"train {kind}", unit="steps",
                         status=lambda: f"loss {last_loss:.3f}"):
        model.train()
        for part in frozen:
            part.eval()
        if cursor + config.batch_size > len(order):
            order, cursor = torch.randperm(len(train_split), generator=generator), 0
        late = delayed_split is not None and float(torch.rand((), generator=generator)) < config.augment_delayed
        batch = (delayed_split if late else train_split).batch(order[cursor:cursor + config.batch_size], device)
        if config.augment_loss:
            dropped = torch.rand(batch["present"].shape, generator=generator) < config.augment_loss
            dropped[:, 0] = False    # never the ego
            batch["present"] = batch["present"] & ~dropped.to(device)
        if config.vehicle_target == "visible":
            batch["bev"][:, 0] *= batch["visibility_corp" if coop else "visibility"]
        cursor += config.batch_size
        for group in optimiser.param_groups:
            group["lr"] = learning_rate(config, step)
        with autocast:
            out_ = model(batch) if config.kind == "cvt" else model(batch, step=step, generator=generator)
        losses = out_["losses"]
        optimiser.zero_grad(set_to_none=True)
        losses["total"].backward()
        torch.nn.utils.clip_grad_norm_(trainable, config.grad_clip)
        optimiser.step()
        last_loss = losses["total"].item()
        done = step + 1
        if done % 25 == 0 or done == config.steps:
            row = {"split": "train", "step": done, "lr": learning_rate(config, step),
                   "elapsed_s": time.perf_counter() - started, **{k: v.item() for k, v in losses.items()}}
            _append(log_path, row)
        if done % config.val_every == 0 or done == config.steps:
            figures = evaluate(model, val_split, samples=config.val_samples, device=device, diversity=False,
                               label_text="validate")
            _append(log_path, {"split": "validate", "step": done, **figures})
            if (figures["mean_iou_cvt"] or 0.0) > best["mean_iou_cvt"]:
                best = {"step": done, **figures}
                checkpoint.save(best_path, model, model_config,
                                {"step": done, "validate": figures, "train_config": dataclasses.asdict(config)},
                                **frozen_save)
            checkpoint.save(last_path, model, model_config,
                            {"step": done, "best": best, "optimizer": optimiser.state_dict(),
                             "train_config": dataclasses.asdict(config)}, **frozen_save)
            plot_curves(log_path, out / "curves.png")
    (out / "best.json").write_text(json.dumps(best, indent=2) + "\n")
    return best


def init_weights(model: torch.nn.Module, path: str | Path, device: str = "cpu", fresh: Sequence[str] = ()) -> None:
    """Start `model` from the checkpoint `path`: a TVB's weights go into a TVB or a CooperativeTVB's
    base; a coop_tvb checkpoint with the same fusion fills a CooperativeTVB whole. The TVB parts
    named in `fresh` keep `model`'s own weights."""
    saved = checkpoint.load(path, map_location=device)
    source, target = saved.model, model
    whole = (isinstance(source, CooperativeTVB) and isinstance(target, CooperativeTVB)
             and source.fusion_spec() == target.fusion_spec())
    if not whole:  # the TVB parts only
        source = source.base if isinstance(source, CooperativeTVB) else source
        target = target.base if isinstance(target, CooperativeTVB) else target
    if type(source) is not type(target):
        raise TrainConfigError(f"init_from: {path} holds a {saved.kind} model, which cannot start a "
                               f"{getattr(model, 'kind', type(model).__name__)} model")
    state = source.state_dict()
    if isinstance(target, TVB) and isinstance(target.head, CoarseLatentHead) and isinstance(source.head, LatentHead):
        state = coarse_head_state(state, target)
    state = with_new_parts(state, target)
    if fresh:
        prefixes = tuple(checkpoint.part_prefix(target, part) for part in fresh)
        state = {k: v for k, v in state.items() if not k.startswith(prefixes)}
        state |= {k: v for k, v in target.state_dict().items() if k.startswith(prefixes)}
    try:
        target.load_state_dict(state)
    except RuntimeError as err:
        raise TrainConfigError(f"init_from: {path}: its weights do not fit this run's model config "
                               f"({' '.join(str(err).split())[:400]})") from None


def coarse_head_state(state: dict[str, torch.Tensor], target: TVB) -> dict[str, torch.Tensor]:
    """A per-cell-head TVB's state for `target`, whose head is a CoarseLatentHead: the per-cell
    head's feature, hidden and output layers become the mean part (its latent layer is dropped)
    and the residual keeps `target`'s own start, zero at the output, so `target` begins with the
    source's candidate at z = 0 for every sample."""
    out = {k: v for k, v in state.items() if not k.startswith("head.")}
    for key, value in state.items():
        if key.startswith("head.") and not key.startswith("head.latent."):
            out["head.mean." + key[len("head."):]] = value
    out.update({"head." + k: v for k, v in target.head.state_dict().items() if k.startswith("residual.")})
    return out


# Inference never runs the image head, so a target without one drops a source's.
TRAINING_ONLY_PREFIX = "encoder.image_head."
# Parts a model may have that an earlier checkpoint lacks. Each starts at the target's own
# weights: the decoder's context blocks and the encoder's global layers begin as the identity
# (decoder.py, ContextBlock; attention.py, CrossViewAttention starts_at_zero), so blocks appended
# after a checkpoint's own change nothing either, and the image head only adds training losses
# (image_head.py), so the target begins as the source.
NEW_PART_PREFIXES = ("decoder.context.", "encoder.global_layers.", TRAINING_ONLY_PREFIX)


def with_new_parts(state: dict[str, torch.Tensor], target: torch.nn.Module) -> dict[str, torch.Tensor]:
    """`state` of a checkpoint, fitted to `target`: every weight of NEW_PART_PREFIXES' parts that
    `target` has and `state` lacks (a whole part, or context blocks past the checkpoint's last)
    starts at `target`'s own value, and a training-only part that `target` lacks is left out."""
    own = target.state_dict()
    for prefix in NEW_PART_PREFIXES:
        state = {**state, **{k: v for k, v in own.items() if k.startswith(prefix) and k not in state}}
    if not any(k.startswith(TRAINING_ONLY_PREFIX) for k in own):
        state = {k: v for k, v in state.items() if not k.startswith(TRAINING_ONLY_PREFIX)}
    return state


def init_encoder(model: torch.nn.Module, path: str | Path, device: str = "cpu") -> None:
    """Start `model`'s cross-view encoder from the encoder of the checkpoint `path` (a TVB, CVT or
    cooperative TVB). The learned BEV query is resampled bilinearly when the query grids differ
    (a CVT's 1/8 query into TVB's 1/4); every other encoder weight must have the same shape."""
    source = checkpoint.load(path, map_location=device).model
    source = source.base if isinstance(source, CooperativeTVB) else source
    target = model.base if isinstance(model, CooperativeTVB) else model
    state = source.encoder.state_dict()
    query_hw = target.encoder.query_hw
    if source.encoder.query_hw != query_hw:
        h, w = source.encoder.query_hw
        grid = state["query"].T.reshape(1, -1, h, w)
        resampled = torch.nn.functional.interpolate(grid, size=query_hw, mode="bilinear", align_corners=False)
        state["query"] = resampled.reshape(grid.shape[1], -1).T.contiguous()
    try:
        target.encoder.load_state_dict(state)
    except RuntimeError as err:
        raise TrainConfigError(f"encoder_from: {path}: its encoder does not fit this run's model config "
                               f"({' '.join(str(err).split())[:400]})") from None


def _append(path: Path, row: dict[str, Any]) -> None:
    with path.open("a") as f:
        f.write(json.dumps(row) + "\n")
