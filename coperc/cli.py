"""The `coperc` command line: one subcommand per job, each with its own --help.

User errors (a bad scenario, a missing file) print one line `coperc: error: ...` and exit 2;
only bugs show a traceback.
"""

from __future__ import annotations

import argparse
import signal
import sys
from pathlib import Path

from coperc.allocator import keep_freed_memory

# Dataset splits never share traffic with each other nor with `coperc run` (the scenario's seed).
SPLIT_SEED_OFFSET = {"train": 10000, "validate": 11000, "test": 12000}


class UserError(Exception):
    """A problem with what the user asked for; printed without a traceback."""


def _load(path: str):
    from coperc.config import ScenarioError, load_scenario

    try:
        return load_scenario(path)
    except ScenarioError as exc:
        raise UserError(str(exc)) from None


def cmd_validate(args: argparse.Namespace) -> int:
    """Check scenario files; print a one-line summary of each."""
    for path in args.files:
        scn = _load(path)
        print(f"{path}: ok — {scn.env.id}, {scn.cavs.count} CAVs, {len(scn.cameras.mounts)} cameras "
              f"{scn.cameras.width}x{scn.cameras.height}, BEV {scn.bev.cells}x{scn.bev.cells} "
              f"at {scn.bev.resolution} m, {len(scn.occluders)} occluders, {scn.frame_rate} Hz")
    return 0


def cmd_dataset(args: argparse.Namespace) -> int:
    """Simulate a scenario and write OPV2V camera-track folders, each with one fixed set of CAVs.

    OpenCOOD indexes every CAV of a folder by the first CAV's timestamps, so a new folder
    (`<scenario>_seed<S>_part<k>`, see `scenario_part_name`) starts when the traffic resets or
    the set of CAVs changes.
    """
    import dataclasses

    from coperc.data.opv2v import scenario_part_name, write_frame, write_protocol
    from coperc.progress import progress
    from coperc.sim.sensors import Sensors
    from coperc.sim.world import World

    scn = _load(args.scenario)
    seed = args.seed if args.seed is not None else scn.seed + SPLIT_SEED_OFFSET[args.split]
    scn = dataclasses.replace(scn, seed=seed)
    base = f"{scn.name}_seed{seed}"
    total = args.frames * args.stride
    world, sensors = World(scn), Sensors(scn)
    folders: list[str] = []
    current: tuple[int, frozenset[int]] | None = None  # (episode, CAV ids) of the open folder
    short = False
    try:
        for frame in progress(world.frames(total), total, f"{base} {args.split}"):
            if frame.index % args.stride:
                continue
            if (frame.episode, frozenset(frame.cav_ids)) != current:
                current = (frame.episode, frozenset(frame.cav_ids))
                folders.append(scenario_part_name(base, len(folders)))
                write_protocol(args.out, args.split, folders[-1], scn, cav_ids=tuple(frame.cav_ids))
            if len(frame.cav_ids) < scn.cavs.count and not short:
                short = True
                print(f"coperc: warning: frame {frame.index} has {len(frame.cav_ids)} CAVs, fewer than "
                      f"cavs.count {scn.cavs.count}: the road has no more vehicles", file=sys.stderr)
            write_frame(args.out, args.split, folders[-1], frame, sensors.observe(frame), scn.comm.range_m,
                        aux_labels=args.aux_labels)
    finally:
        world.close()
    print(f"wrote {args.frames} frames to {len(folders)} scenario folder(s) of one fixed set of CAVs "
          f"each: {Path(args.out) / args.split / base}" + ("_part*" if len(folders) > 1 else ""))
    return 0


def cmd_show(args: argparse.Namespace) -> int:
    """Render one frame: every camera of every CAV, its BEV ground truth, the world from above."""
    from coperc.eval.pictures import frame_picture, save_png
    from coperc.sim.sensors import Sensors
    from coperc.sim.world import World

    scn = _load(args.scenario)
    world = World(scn)
    try:
        for frame in world.frames(args.frame + 1):
            pass
    finally:
        world.close()
    observations = Sensors(scn).observe(frame)
    path = save_png(args.out, frame_picture(frame, observations))
    print(f"wrote {path} (frame {frame.index}, {len(frame.cav_ids)} CAVs, {frame.appearance.lighting})")
    return 0


def cmd_train(args: argparse.Namespace) -> int:
    """Train TVB, the CVT baseline or a cooperative TVB (--fusion) on an OPV2V-layout dataset."""
    from coperc.data.opv2v import DatasetError
    from coperc.models.checkpoint import CheckpointError
    from coperc.train import TrainConfigError, load_train_config, train

    device = _device(args.device)
    try:
        config = load_train_config(args.config, {"fusion": args.fusion, "init_from": args.init_from,
                                                 "seed": args.seed})
        best = train(config, args.data, args.out, resume=args.resume, device=device)
    except (TrainConfigError, DatasetError, CheckpointError) as exc:
        raise UserError(str(exc)) from None
    iou = best.get("iou_cvt", {})
    print(f"best validation step {best.get('step')}: IoU " + ", ".join(
        f"{k} {v:.3f}" for k, v in iou.items() if v is not None) + f"; weights in {Path(args.out) / 'best.pt'}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    """Score a checkpoint on a split; optionally write JSON and BEV pictures."""
    import json

    import torch

    from coperc.data.memory import SplitInMemory
    from coperc.data.opv2v import DatasetError
    from coperc.eval.evaluate import bev_panel, evaluate, predict
    from coperc.eval.pictures import save_png
    from coperc.models.checkpoint import CheckpointError, load

    device = _device(args.device)
    try:
        models = [load(args.checkpoint, map_location=device)]
        if args.baseline:
            models.append(load(args.baseline, map_location=device))
        split = SplitInMemory.load(args.data, args.split, limit=args.limit)
    except (DatasetError, CheckpointError) as exc:
        raise UserError(str(exc)) from None
    if args.fuse == "mean":
        from coperc.models.baf import MeanFusion

        if models[0].kind == "cvt":
            raise UserError("--fuse mean: a CVT checkpoint has no candidates to fuse")
        models[0].model.fusion = MeanFusion()  # the ablation: candidates averaged instead of BAF
    grid = tuple(split.bev.shape[-2:])
    for ckpt, path in zip(models, [args.checkpoint, args.baseline]):
        if grid != (ckpt.config.bev_height, ckpt.config.bev_width):
            raise UserError(f"{path}: predicts {ckpt.config.bev_height}x{ckpt.config.bev_width} BEV cells, "
                            f"{args.data}/{args.split} has {grid[0]}x{grid[1]}")
    drivable = split.bev[:, 1].flatten(1).float().mean(1)
    # Predicting "road everywhere" scores IoU = road fraction: the bar a model must clear.
    report = {"data": str(args.data), "split": args.split, "samples": args.samples, "fuse": args.fuse, "models": {},
              "trivial_all_road_iou": {"opv2v": float(drivable.mean()), "cvt": float(split.bev[:, 1].float().mean())}}
    print(f"trivial all-road drivable IoU: per-frame {report['trivial_all_road_iou']['opv2v']:.3f}, "
          f"accumulated {report['trivial_all_road_iou']['cvt']:.3f}")
    for ckpt, path in zip(models, [args.checkpoint, args.baseline]):
        figures = evaluate(ckpt.model, split, samples=args.samples, seed=args.seed, device=device,
                           label_text=f"eval {ckpt.kind}")
        report["models"][str(path)] = {"kind": ckpt.kind, **figures}
        iou = figures["iou_cvt"]
        print(f"{path} ({ckpt.kind}): IoU accumulated " + ", ".join(
            f"{k} {v:.3f}" for k, v in iou.items() if v is not None)
              + f"; per-frame " + ", ".join(f"{k} {v:.3f}" for k, v in figures["iou_opv2v"].items() if v is not None)
              + f"; ECE {figures['ece']:.4f}" + (f"; GED2 {figures['ged2']:.3f}" if "ged2" in figures else ""))
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(report, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.pictures:
        generator = torch.Generator(device=device).manual_seed(args.seed)
        picks = torch.linspace(0, len(split) - 1, min(args.pictures_count, len(split))).round().long()
        for index in picks.tolist():
            batch = split.batch(torch.tensor([index]), device)
            panels, uncertainty = [], None
            for ckpt in reversed(models):  # the baseline first, as in the paper's figures
                pred = predict(ckpt.model, batch, args.samples, generator)
                if ckpt.kind == "tvb":
                    panels += [(f"TVB candidate {n}", pred["candidates"][0, n].cpu().numpy())
                               for n in range(min(3, pred["candidates"].shape[1]))]
                    uncertainty = pred["uncertainty"][0].cpu().numpy()
                panels.append((f"{ckpt.kind.upper()} fused" if ckpt.kind == "tvb" else "CVT",
                               pred["fused"][0].cpu().numpy()))
            name = split.names[index].replace("/", "_")
            save_png(Path(args.pictures) / f"{name}.png", bev_panel(batch["bev"][0].cpu().numpy(), panels, uncertainty))
        print(f"wrote {len(picks)} pictures to {args.pictures}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    """Run a scenario end to end: world, vehicles and ego as processes on a Zenoh bus; write the report."""
    import dataclasses
    import time

    from coperc.comm.bus import BusError
    from coperc.models.checkpoint import CheckpointError
    from coperc.progress import ProgressBar
    from coperc.runtime.run import RunError, run

    scn = _load(args.scenario)
    if args.seed is not None:
        scn = dataclasses.replace(scn, seed=args.seed)
    # a terminated `coperc run`, or one whose terminal closed (SIGHUP), stops its agents as Ctrl-C does
    signal.signal(signal.SIGTERM, _interrupt)
    signal.signal(signal.SIGHUP, _interrupt)
    out = Path(args.out) if args.out else Path("runs") / f"{scn.name}-{time.strftime('%Y%m%d-%H%M%S')}"
    bar = ProgressBar(args.frames, f"run {scn.name}", unit="frames")
    try:
        report = run(scn, args.scenario, out, args.frames, connect=args.connect, threads=args.threads,
                     every_ego=args.every_ego, on_progress=lambda d, t: bar.update(d), force=args.force,
                     authenticate=not args.no_auth)
    except (RunError, CheckpointError, BusError) as exc:
        raise UserError(str(exc)) from None
    finally:
        bar.close()
    print(f"report: {report}")
    return 0


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


def cmd_agent(args: argparse.Namespace) -> int:
    """Start one agent by hand (several machines: see the README)."""
    import importlib

    module = importlib.import_module(f"agents.{args.role}")
    return module.main(args.agent_args)


def cmd_router(args: argparse.Namespace) -> int:
    """Open a Zenoh router (the library's router mode) for agents on several machines."""
    from coperc.comm.bus import BusError
    from coperc.comm.router import serve

    try:
        serve(args.listen or ["tcp/0.0.0.0:7447"], args.zenoh_config)
    except BusError as exc:
        raise UserError(str(exc)) from None
    return 0


def cmd_bench(args: argparse.Namespace) -> int:
    """Benchmarks that print figures (never part of the tests)."""
    import json

    from coperc.bench import bench_model, format_table

    result = bench_model(repeats=args.repeats, threads=args.threads)
    print(format_table(result))
    if args.json:
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    return 0


def _coop_checkpoints(specs: list[str] | None) -> list[tuple[str, Path]]:
    """(row, path) of --coop NAME[:TAG]=PATH values, or of every shipped coop-<name>.pt."""
    from coperc.fusion.learned import KNOWN_FEATURE_FUSIONS
    from coperc.models.checkpoint import shipped_coop_checkpoint

    if not specs:
        return [(name, shipped_coop_checkpoint(name)) for name in KNOWN_FEATURE_FUSIONS
                if shipped_coop_checkpoint(name).is_file()]
    out = []
    for spec in specs:
        row, sep, path = spec.partition("=")
        if not sep or row.partition(":")[0] not in KNOWN_FEATURE_FUSIONS or not path:
            raise UserError(f"--coop {spec!r}: expected NAME=CHECKPOINT or NAME:TAG=CHECKPOINT with NAME one "
                            f"of {', '.join(KNOWN_FEATURE_FUSIONS)}")
        out.append((row, Path(path)))
    return out


def _frame_rate(data: str, split: str) -> float:
    """The simulation rate a coperc dataset records in data_protocol.yaml (10 Hz if none says)."""
    import yaml

    for protocol in sorted(Path(data, split).glob("*/data_protocol.yaml")):
        rate = (yaml.safe_load(protocol.read_text()) or {}).get("frame_rate_hz")
        if isinstance(rate, (int, float)) and rate > 0:
            return float(rate)
    return 10.0


def cmd_bench_coop(args: argparse.Namespace) -> int:
    """The cooperative benchmark: every fusion strategy on a split, under two links and a byte sweep."""
    import json

    import torch

    from coperc.data.opv2v import DatasetError
    from coperc.eval.coop_bench import (DEFAULT_BUDGETS, BenchModels, LinkCondition, format_markdown, plot_bytes,
                                        run_coop_bench)
    from coperc.models.checkpoint import WEIGHTS_DIR, CheckpointError, load
    from coperc.models.coop import CooperativeTVB, shares_encoder

    if not 0.0 <= args.loss < 1.0 or args.latency_ms < 0:
        raise UserError(f"--loss must be in [0, 1) and --latency-ms >= 0, got {args.loss} and {args.latency_ms}")
    torch.set_num_threads(args.threads)
    args.tvb = args.tvb or str(WEIGHTS_DIR / "tvb.pt")
    args.cvt = args.cvt or str(WEIGHTS_DIR / "cvt.pt")
    coop: dict[str, list] = {}
    try:
        tvb = load(args.tvb)
        cvt = None if args.cvt == "none" else load(args.cvt)
        for row, path in _coop_checkpoints(args.coop):
            ckpt = load(path)
            if not isinstance(ckpt.model, CooperativeTVB) or ckpt.model.fusion_name != row.partition(":")[0]:
                raise UserError(f"--coop {row}={path}: holds a {ckpt.kind} model"
                                + (f" with {ckpt.model.fusion_name}" if isinstance(ckpt.model, CooperativeTVB) else ""))
            coop.setdefault(row, []).append((str(path), ckpt.model))
    except CheckpointError as exc:
        raise UserError(str(exc)) from None
    if tvb.kind != "tvb" or (cvt is not None and cvt.kind != "cvt"):
        raise UserError(f"--tvb must hold a tvb model (got {tvb.kind}) and --cvt a cvt model")
    for row, entries in coop.items():
        for path, model in entries:
            if not shares_encoder(model, tvb.model):
                raise UserError(f"--coop {row}={path}: trained on another encoder's features than --tvb {args.tvb}'s")
    if not coop:
        print("coperc bench coop: no cooperative checkpoints (coperc/weights/coop-*.pt or --coop): "
              "map fusion only", file=sys.stderr)
    conditions = [LinkCondition("perfect"),
                  LinkCondition(f"{args.latency_ms:g} ms, {100 * args.loss:g} % loss", args.latency_ms, args.loss)]
    budgets = DEFAULT_BUDGETS if args.budgets is None else [None] + sorted(set(args.budgets), reverse=True)
    try:
        result = run_coop_bench(args.data, BenchModels(tvb.model, None if cvt is None else cvt.model, coop),
                                split=args.split, samples=args.samples, budgets=budgets, conditions=conditions,
                                limit=args.limit, seed=args.seed, frame_rate=_frame_rate(args.data, args.split))
    except DatasetError as exc:
        raise UserError(str(exc)) from None
    result["meta"]["checkpoints"] = {"tvb": args.tvb, "cvt": args.cvt,
                                     "coop": {n: [p for p, _ in e] for n, e in coop.items()}}
    table = format_markdown(result)
    print(table)
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n")
        print(f"wrote {args.json}")
    if args.plot:
        Path(args.plot).parent.mkdir(parents=True, exist_ok=True)
        plot_bytes(result, args.plot)
        print(f"wrote {args.plot}")
    return 0


def _device(name: str) -> str:
    import torch

    if name == "cuda" and not torch.cuda.is_available():
        raise UserError("--device cuda: no CUDA device is available to torch here")
    return name


def _positive(text: str) -> int:
    value = int(text)
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text}")
    return value


def _non_negative(text: str) -> int:
    value = int(text)
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected an integer >= 0, got {text}")
    return value


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of every subcommand."""
    parser = argparse.ArgumentParser(
        prog="coperc",
        description="V2V collaborative perception: highway-env traffic, per-vehicle cameras, "
                    "BEV segmentation and fusion.",
        epilog="Run `coperc COMMAND --help` for the options of one command.")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)

    p = sub.add_parser("validate", help="check scenario files and report the first problem in each",
                       description="Check scenario YAML files against the schema. A problem is "
                                   "reported as FILE: KEY.PATH: what was expected; exit code 2.")
    p.add_argument("files", nargs="+", metavar="SCENARIO", help="scenario YAML files")
    p.set_defaults(run=cmd_validate)

    p = sub.add_parser("dataset", help="simulate a scenario and write an OPV2V-layout dataset",
                       description="Simulate SCENARIO and write camera images, poses and BEV "
                                   "ground truth in the OPV2V camera-track layout: "
                                   "OUT/SPLIT/<scenario>_seed<S>[_part<k>]/<cav_id>/<timestamp>.yaml ...; a new folder "
                                   "starts when the traffic resets or the set of CAVs changes")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--frames", type=_positive, default=100, help="frames to write (default 100)")
    p.add_argument("--out", required=True, help="dataset root folder")
    p.add_argument("--split", choices=sorted(SPLIT_SEED_OFFSET), default="train",
                   help="split folder (default train)")
    p.add_argument("--seed", type=_non_negative, default=None,
                   help="traffic and appearance seed (default: the scenario's seed +10000 for train, "
                        "+11000 for validate, +12000 for test, so that splits never share traffic with "
                        "each other or with `coperc run`, which simulates the scenario's own seed)")
    p.add_argument("--stride", type=_positive, default=1,
                   help="keep every STRIDE-th simulated frame (default 1)")
    p.add_argument("--aux-labels", action="store_true",
                   help="also write each camera's per-pixel depth (<ts>_depth<i>.png, uint16 mm) and class "
                        "(<ts>_labels<i>.png: 0 other, 1 road, 2 lane, 3 vehicle, 4 building), for image-space "
                        "supervision; OPV2V loaders ignore them")
    p.set_defaults(run=cmd_dataset)

    p = sub.add_parser("show", help="draw one frame: all cameras, BEV ground truth, world from above",
                       description="Simulate SCENARIO up to FRAME and write a PNG with every camera "
                                   "of every CAV beside its BEV ground truth (vehicles the CAV "
                                   "does not see are darker), and the world from above.")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--frame", type=_non_negative, default=30, help="frame index (default 30)")
    p.add_argument("--out", default="show.png", help="PNG file to write (default show.png)")
    p.set_defaults(run=cmd_show)

    p = sub.add_parser("train", help="train TVB or the CVT baseline on an OPV2V-layout dataset",
                       description="Train the model a training config (configs/*.yaml) describes on "
                                   "DATA/train, validating on DATA/validate. OUT gets log.jsonl, "
                                   "curves.png, last.pt (for --resume) and best.pt (weights to ship). "
                                   "With --fusion, a cooperative TVB is trained on groups of CAVs "
                                   "(by default the ego and up to 4 peers within 70 m) whose BEV features it fuses.")
    p.add_argument("--config", required=True, help="training config YAML (see configs/)")
    p.add_argument("--data", required=True, help="dataset root with train/ and validate/ splits")
    p.add_argument("--out", required=True, help="output folder for logs and checkpoints")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where to train (default cpu)")
    p.add_argument("--fusion", default=None, metavar="NAME",
                   help="train a cooperative TVB with this feature fusion: fcooper, attfuse, v2vnet or "
                        "disconet (overrides the config's `fusion`)")
    p.add_argument("--init-from", default=None, metavar="CHECKPOINT",
                   help="start from the weights of this TVB checkpoint (overrides the config's `init_from`)")
    p.add_argument("--seed", type=int, default=None,
                   help="seed of initialisation, batch order and latent draws (overrides the config's `seed`)")
    p.set_defaults(run=cmd_train)

    p = sub.add_parser("eval", help="score a checkpoint: IoU (per frame and accumulated), ECE, GED^2",
                       description="Score CHECKPOINT on DATA/SPLIT: per-class IoU at threshold 0.5 "
                                   "both OPV2V-style (per frame, averaged) and CVT-style (accumulated "
                                   "over the split), expected calibration error, and candidate "
                                   "diversity (GED^2) for TVB.")
    p.add_argument("checkpoint", metavar="CHECKPOINT", help="a .pt file written by coperc train")
    p.add_argument("--data", required=True, help="dataset root")
    p.add_argument("--split", default="test", help="split to score (default test)")
    p.add_argument("--samples", type=_positive, default=None,
                   help="TVB candidates per frame (default: the checkpoint's config, 30)")
    p.add_argument("--baseline", default=None, help="a CVT checkpoint scored beside it and drawn in the pictures")
    p.add_argument("--json", default=None, help="write every figure to this JSON file")
    p.add_argument("--pictures", default=None, help="folder for BEV pictures (ground truth, CVT, candidates, fused, uncertainty)")
    p.add_argument("--pictures-count", type=_positive, default=6, help="how many samples to draw (default 6)")
    p.add_argument("--limit", type=_positive, default=None, help="score only the first LIMIT samples")
    p.add_argument("--fuse", choices=("model", "mean"), default="model",
                   help="how TVB fuses its candidates: as trained (BAF), or their plain mean (the ablation)")
    p.add_argument("--seed", type=_non_negative, default=0, help="seed of the latent draws (default 0)")
    p.add_argument("--device", choices=("cpu", "cuda"), default="cpu", help="where to run (default cpu)")
    p.set_defaults(run=cmd_eval)

    p = sub.add_parser("run", help="the main job: vehicles as processes on a Zenoh bus, fusion, report",
                       description="Run SCENARIO: a world process steps the traffic, one process per CAV "
                                   "renders its cameras and runs its TVB, and an ego process fuses what "
                                   "arrives with every strategy under every link setting of the scenario "
                                   "and scores it. Writes OUT/report.md, results.json, results.csv, "
                                   "plots/ and pictures/.")
    p.add_argument("scenario", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("--out", default=None, help="run folder (default runs/<scenario>-<time>)")
    p.add_argument("--frames", type=_positive, default=100, help="frames to simulate (default 100, 10 s of traffic)")
    p.add_argument("--seed", type=_non_negative, default=None, help="override the scenario's seed")
    p.add_argument("--connect", default=None, metavar="ENDPOINT",
                   help="join a Zenoh router at ENDPOINT (tcp/HOST:PORT) instead of the embedded loopback bus")
    p.add_argument("--threads", type=_positive, default=1,
                   help="torch threads per agent process (default 1: the agents outnumber the cores)")
    p.add_argument("--every-ego", action="store_true",
                   help="score every CAV as ego in turn, figures pooled (default: only the scenario's cavs.ego)")
    p.add_argument("--force", action="store_true",
                   help="reuse a non-empty --out folder, replacing the files of the run that was there")
    p.add_argument("--no-auth", action="store_true",
                   help="do not sign messages with a per-run secret (by default every agent drops, and the "
                        "ego counts, messages not from the run's own agents: docs/security.md)")
    p.set_defaults(run=cmd_run)

    p = sub.add_parser("agent", help="start one agent (world, vehicle or ego) by hand",
                       description="Start one agent of a run, e.g. on another machine joined through a "
                                   "Zenoh router. `coperc agent ROLE --help` lists its options.",
                       add_help=True)
    p.add_argument("role", choices=("world", "vehicle", "ego"), help="which agent")
    p.add_argument("agent_args", nargs=argparse.REMAINDER, help="the agent's own arguments")
    p.set_defaults(run=cmd_agent)

    p = sub.add_parser("router", help="open a Zenoh router for a run spread over several machines",
                       description="Open a Zenoh router with the eclipse-zenoh library's router mode (no "
                                   "zenohd needed). Agents on any machine join it with --connect "
                                   "tcp/HOST:PORT --client; runs stay apart by their run id. Runs until "
                                   "Ctrl-C. Authentication and TLS: Zenoh's own keys in --zenoh-config "
                                   "(docs/security.md).")
    p.add_argument("--listen", action="append", metavar="ENDPOINT",
                   help="endpoint to listen on, repeatable (default tcp/0.0.0.0:7447)")
    p.add_argument("--zenoh-config", default=None, metavar="FILE",
                   help="a Zenoh JSON5 config read first (auth, TLS, access control); --listen is set on top")
    p.set_defaults(run=cmd_router)

    p = sub.add_parser("bench", help="print figures: model latency (model) or the cooperative benchmark (coop)",
                       description="Benchmarks that print figures. `coperc bench model`: CPU latency and "
                                   "parameters of CVT and TVB for several K and N. `coperc bench coop`: "
                                   "every fusion strategy on a dataset split (Table II's analogue).")
    bench = p.add_subparsers(dest="what", required=True, metavar="WHAT")
    q = bench.add_parser("model", help="CPU inference latency and parameter counts, as ratios",
                         description="CPU inference latency and parameter counts of the CVT baseline and TVB "
                                     "for several K and N, measured in one run, as ratios.")
    q.add_argument("--json", default=None, help="also write the figures to this JSON file")
    q.add_argument("--repeats", type=_positive, default=7, help="timed rounds (default 7)")
    q.add_argument("--threads", type=_positive, default=1, help="torch threads (default 1)")
    q.set_defaults(run=cmd_bench)
    q = bench.add_parser("coop", help="the cooperative benchmark: IoU of every fusion strategy, links, bytes",
                         description="Score no fusion (CVT, TVB), map fusion (mean, max, attention, TVB-BAF "
                                     "across vehicles) and feature fusion (F-Cooper, AttFuse, V2VNet, DiscoNet) "
                                     "on the groups of a dataset split (the first CAV of each timestamp is the "
                                     "ego), under a perfect link, under latency with loss, and against a byte "
                                     "budget per message. Prints markdown tables; see docs/results.md.")
    q.add_argument("--data", required=True, help="OPV2V-layout dataset root (coperc dataset; stride 1 makes "
                                                 "the latency exact)")
    q.add_argument("--split", default="test", choices=("train", "validate", "test"), help="split (default test)")
    q.add_argument("--tvb", default=None,
                   help="single-agent TVB: every agent's encoder and maps (default: the shipped one)")
    q.add_argument("--cvt", default=None,
                   help="CVT baseline for the no-fusion row, or 'none' (default: the shipped one)")
    q.add_argument("--coop", action="append", metavar="NAME[:TAG]=CHECKPOINT",
                   help="a cooperative TVB to score (repeat; several per row are averaged as seeds, the first "
                        "is used for the byte sweep; NAME:TAG makes a row of its own, e.g. attfuse:augmented); "
                        "default: every coperc/weights/coop-NAME.pt")
    q.add_argument("--samples", type=_positive, default=10, help="TVB candidates per frame (default 10)")
    q.add_argument("--latency-ms", type=float, default=100.0, help="latency of the degraded link (default 100)")
    q.add_argument("--loss", type=float, default=0.2, help="message loss of the degraded link (default 0.2)")
    q.add_argument("--budgets", type=_positive, nargs="*", default=None,
                   metavar="BYTES", help="byte budgets per message for the sweep, besides unlimited "
                                         "(default 100000 30000 10000 3000 1000)")
    q.add_argument("--limit", type=_positive, default=None, help="score only the first N groups")
    q.add_argument("--seed", type=int, default=0, help="seed of latent draws and losses (default 0)")
    q.add_argument("--threads", type=_positive, default=2, help="torch threads (default 2)")
    q.add_argument("--json", default=None, help="write every figure to this JSON file")
    q.add_argument("--plot", default=None, help="write IoU against bytes per message to this PNG")
    q.set_defaults(run=cmd_bench_coop)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of the `coperc` console script."""
    args = build_parser().parse_args(argv)
    keep_freed_memory()  # every command runs models frame after frame or batch after batch
    try:
        return args.run(args)
    except UserError as exc:
        print(f"coperc: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("coperc: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
