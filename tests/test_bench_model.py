"""`coperc bench model` (coperc.bench) and the allocator setting it measures under."""

from __future__ import annotations

import platform

from coperc.allocator import keep_freed_memory
from coperc.bench import bench_model, format_table, shipped_configs


def test_keep_freed_memory_applies_on_glibc():
    if platform.libc_ver()[0] == "glibc":
        assert keep_freed_memory() is True
        assert keep_freed_memory() is True   # idempotent: a second call changes nothing


def test_bench_model_reports_every_configuration_and_ratio():
    result = bench_model(flow_steps=(0, 4, 6), samples=(1, 30), repeats=1, warmup=0, threads=1)
    ms = result["latency_ms"]
    assert set(ms) == {"cvt", "tvb_k0_n30", "tvb_k4_n1", "tvb_k4_n30", "tvb_k6_n30"}
    assert all(value > 0 for value in ms.values())
    assert result["ratios"] == {"tvb_over_cvt": ms["tvb_k4_n30"] / ms["cvt"],
                                "n30_over_n1": ms["tvb_k4_n30"] / ms["tvb_k4_n1"],
                                "k6_over_k0": ms["tvb_k6_n30"] / ms["tvb_k0_n30"],
                                "k6_over_k0_params": result["params"]["tvb_k6"] / result["params"]["tvb_k0"]}
    assert result["params"]["tvb_k6"] > result["params"]["tvb_k0"] > result["params"]["cvt"]
    assert result["setup"]["freed_memory_kept"] is (platform.libc_ver()[0] == "glibc")
    table = format_table(result)
    assert "tvb_over_cvt" in table and "allocator:" in table


def test_overrides_time_the_ablated_models():
    """--no-context's path: the overrides reach CVT and every TVB timed, and the setup records them."""
    from coperc.models import build_model
    base = bench_model(flow_steps=(4,), samples=(1,), repeats=1, warmup=0, threads=1)
    ablated = bench_model(flow_steps=(4,), samples=(1,), repeats=1, warmup=0, threads=1,
                          overrides={"context_dilations": ()})
    configs = shipped_configs()
    for kind, name in (("tvb", "tvb_k4"), ("cvt", "cvt")):
        blocks = sum(p.numel() for p in build_model(kind, configs[kind]).decoder.context.parameters())
        assert blocks > 0 and base["params"][name] - ablated["params"][name] == blocks, kind
    assert ablated["setup"]["overrides"] == {"context_dilations": []}


def test_bench_model_times_the_shipped_architectures():
    """What `coperc run` runs: the configs stored in coperc/weights/tvb.pt and cvt.pt, not a preset's."""
    from coperc.models import load
    from coperc.models.checkpoint import WEIGHTS_DIR
    result = bench_model(flow_steps=(4,), samples=(1,), repeats=1, warmup=0, threads=1)
    configs = shipped_configs()
    for kind, name in (("tvb", "tvb_k4"), ("cvt", "cvt")):
        shipped = load(WEIGHTS_DIR / f"{kind}.pt")
        assert shipped.config == configs[kind]
        assert result["params"][name] == sum(p.numel() for p in shipped.model.parameters()), kind
