"""Model benchmarks shared by benchmarks/bench_model.py and the CLI: CPU inference latency and sizes.

`bench_model` times TVB at every (K, N) asked for and the CVT baseline in one run, eval mode under
torch.inference_mode, batch 1, with the architectures of the shipped weights (coperc/weights/tvb.pt and
cvt.pt: what `coperc run` runs; 4 cameras of 96x128, BEV 128x128). Weights are drawn afresh: they do
not change the work.
Configurations are interleaved round by round (each round runs every configuration once, in a
shuffled order) so that drifts in a shared machine's load hit all of them alike; each figure is
the median over the rounds after warmup. At inference z is drawn from the prior and the flow does
not run, so K changes the parameter count only, not the work.
"""

from __future__ import annotations

import dataclasses
import platform
import random
import statistics
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch

from coperc.allocator import keep_freed_memory
from coperc.models.checkpoint import WEIGHTS_DIR, build_model, load
from coperc.models.config import ModelConfig

TARGETS = {"tvb_over_cvt": 1.84, "n30_over_n1": 1.15, "k6_over_k0": 1.05}


def _batch(cameras: int, height: int, width: int, scenario: str | Path | None) -> dict[str, torch.Tensor]:
    """One frame of random images with the scenario's camera rig (intrinsics rescaled to the size)."""
    from coperc.config import load_scenario
    from coperc.sim.camera import CameraRig

    path = scenario or Path(__file__).resolve().parents[1] / "scenarios" / "intersection.yaml"
    section = load_scenario(path).cameras
    rig = CameraRig.from_config(section)
    k = torch.tensor(rig.K, dtype=torch.float32)
    k[:, 0] *= width / section.width
    k[:, 1] *= height / section.height
    reps = -(-cameras // rig.count)
    g = torch.Generator().manual_seed(0)
    return {"images": torch.rand(1, cameras, 3, height, width, generator=g),
            "intrinsics": k.repeat(reps, 1, 1)[:cameras][None],
            "cam_to_ego": torch.tensor(rig.cam_to_vehicle, dtype=torch.float32).repeat(reps, 1, 1)[:cameras][None]}


def shipped_configs() -> dict[str, ModelConfig]:
    """The model configs of the shipped `tvb.pt` and `cvt.pt`, by kind."""
    return {kind: load(WEIGHTS_DIR / f"{kind}.pt").config for kind in ("tvb", "cvt")}


def bench_model(flow_steps: Sequence[int] = (0, 1, 2, 4, 6), samples: Sequence[int] = (1, 10, 30, 50, 100),
                repeats: int = 15, warmup: int = 3, threads: int | None = None, cameras: int = 4,
                image_hw: tuple[int, int] = (96, 128), scenario: str | Path | None = None,
                seed: int = 0, keep_memory: bool = True, overrides: dict[str, Any] | None = None,
                configs: dict[str, ModelConfig] | None = None) -> dict[str, Any]:
    """Median CPU latency (ms) and parameter counts of CVT and TVB over K x N, plus the target ratios.

    TVB at flow_steps K is timed at every N in `samples`; since K does not change the inference
    work, the full K x N grid is timed only at the reference K (4, or the first given) and every
    other K at N = 30 (or the first N given). keep_memory: first keep freed memory in the
    process (`coperc.allocator`), as every coperc command and agent does; False measures glibc's
    default only if nothing in this process has kept it already. overrides: ModelConfig fields
    that replace the configs' for every model timed, CVT and TVB (an ablation's cost). configs: the
    "tvb" and "cvt" model configs timed (default `shipped_configs()`). Returns a JSON-ready dict.
    """
    if threads is not None:
        torch.set_num_threads(threads)
    memory_kept = keep_freed_memory() if keep_memory else False
    torch.manual_seed(seed)
    batch = _batch(cameras, *image_hw, scenario)
    configs = configs or shipped_configs()
    models = {"cvt": build_model("cvt", dataclasses.replace(configs["cvt"], **(overrides or {}))).eval()}
    ref_k = 4 if 4 in flow_steps else flow_steps[0]
    ref_n = 30 if 30 in samples else samples[0]
    runs: dict[str, tuple[str, int | None]] = {"cvt": ("cvt", None)}
    for k in flow_steps:
        config = dataclasses.replace(configs["tvb"], **(overrides or {}), flow_steps=k)
        models[f"tvb_k{k}"] = build_model("tvb", config).eval()
        for n in samples if k == ref_k else (ref_n,):
            runs[f"tvb_k{k}_n{n}"] = (f"tvb_k{k}", n)
    times: dict[str, list[float]] = {name: [] for name in runs}
    order = list(runs)
    rng = random.Random(seed)
    with torch.inference_mode():
        for round_ in range(warmup + repeats):
            rng.shuffle(order)
            for name in order:
                model_name, n = runs[name]
                model = models[model_name]
                start = time.perf_counter()
                model(batch) if n is None else model(batch, samples=n)
                if round_ >= warmup:
                    times[name].append(time.perf_counter() - start)
    latency = {name: 1e3 * statistics.median(t) for name, t in times.items()}
    params = {name: sum(p.numel() for p in m.parameters()) for name, m in models.items()}
    ratios: dict[str, float] = {}
    ref = f"tvb_k{ref_k}_n{ref_n}"
    ratios["tvb_over_cvt"] = latency[ref] / latency["cvt"]
    if 1 in samples and ref_n != 1:
        ratios["n30_over_n1"] = latency[ref] / latency[f"tvb_k{ref_k}_n1"]
    if 0 in flow_steps and 6 in flow_steps:
        ratios["k6_over_k0"] = latency[f"tvb_k6_n{ref_n}"] / latency[f"tvb_k0_n{ref_n}"]
        ratios["k6_over_k0_params"] = params["tvb_k6"] / params["tvb_k0"]
    return {
        "machine": {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
                    "torch": torch.__version__, "threads": torch.get_num_threads()},
        "setup": {"batch": 1, "cameras": cameras, "image_hw": list(image_hw),
                  "bev_hw": [configs["tvb"].bev_height, configs["tvb"].bev_width],
                  "repeats": repeats, "warmup": warmup, "reference": {"flow_steps": ref_k, "samples": ref_n},
                  "overrides": {k: list(v) if isinstance(v, tuple) else v for k, v in (overrides or {}).items()},
                  "freed_memory_kept": memory_kept},
        "latency_ms": latency, "params": params, "ratios": ratios,
        "targets": {k: {"max": v, "met": ratios[k] <= v} for k, v in TARGETS.items() if k in ratios},
        "note": "at inference z is drawn from the prior and the flow does not run: K changes parameters only",
    }


def format_table(result: dict[str, Any]) -> str:
    """A plain-text table of a `bench_model` result."""
    lines = [f"{'configuration':<18}{'latency ms':>12}{'params':>12}"]
    for name, ms in result["latency_ms"].items():
        model = "cvt" if name == "cvt" else name.rsplit("_n", 1)[0]
        lines.append(f"{name:<18}{ms:>12.1f}{result['params'][model]:>12,}")
    lines.append("")
    for key, value in result["ratios"].items():
        target = result["targets"].get(key)
        met = "" if target is None else f"  (target <= {target['max']}: {'met' if target['met'] else 'MISSED'})"
        lines.append(f"{key:<18}{value:>8.3f}{met}")
    lines.append(result["note"])
    kept = result["setup"]["freed_memory_kept"]
    lines.append("allocator: freed memory kept (coperc.allocator)" if kept else "allocator: the C library's default")
    return "\n".join(lines)
