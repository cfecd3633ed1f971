"""Draws docs/img/architecture.png: coperc's layers and one frame's path through the processes.

    python docs/img/architecture.py
"""

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.patches import FancyArrowPatch, FancyBboxPatch  # noqa: E402

# Bottom to top, as tests/test_layers.py orders them: a layer imports only from the rows below.
LAYERS = [
    ("base", "errors  files  progress  allocator  geometry  validate"),
    ("warp", "warp: BEV maps into the ego's grid"),
    ("config / comm / models", "scenario config  ·  Zenoh bus, keys, wire, codecs  ·  TVB, CVT, BAF, feature fusion"),
    ("sim", "highway-env traffic, cameras, renderer, BEV labels"),
    ("data / fusion / bench", "OPV2V datasets  ·  the ego's strategies  ·  model benchmark"),
    ("eval", "metrics, results, report, coop bench"),
    ("train", "coperc train"),
    ("runtime", "world, vehicle and ego loops, the run launcher"),
    ("cli", "coperc <command>"),
]

STEPS = [  # (process, what it does with frame t)
    ("world", "steps highway-env; puts world/t"),
    ("vehicle k", "renders its cameras, runs its TVB,\nencodes every bandwidth level;\nputs payload/k/<kind>/<level>"),
    ("ego", "runs its own TVB; takes the payloads\nthrough each link setting (latency, loss);\nfuses with every strategy; scores"),
    ("ego", "puts control/ack t; writes results.json"),
    ("world", "paces on the ack: at most 2 frames ahead"),
]


def box(ax, x, y, w, h, title, text, colour):
    ax.add_patch(FancyBboxPatch((x, y), w, h, boxstyle="round,pad=0.02", fc=colour, ec="0.3", lw=1))
    ax.text(x + 0.02, y + h / 2, title, va="center", ha="left", fontsize=9, weight="bold")
    ax.text(x + w - 0.02, y + h / 2, text, va="center", ha="right", fontsize=7.5)


def main() -> None:
    fig, (left, right) = plt.subplots(1, 2, figsize=(14, 6.2), gridspec_kw={"width_ratios": [1.15, 1]})
    for ax in (left, right):
        ax.set_xlim(0, 1)
        ax.axis("off")
    left.set_ylim(0, len(LAYERS) + 0.6)
    left.set_title("Layers (each imports only from those below it)", fontsize=11)
    for k, (title, text) in enumerate(LAYERS):
        box(left, 0.01, k + 0.1, 0.97, 0.8, title, text, plt.cm.Blues(0.15 + 0.07 * k))

    right.set_ylim(0, len(STEPS) + 0.6)
    right.set_title("One frame t through the processes (Zenoh bus between them)", fontsize=11)
    colours = {"world": "#f6d8ae", "vehicle k": "#c8e6c9", "ego": "#d1c4e9"}
    for k, (who, text) in enumerate(STEPS):
        y = len(STEPS) - 1 - k + 0.1
        box(right, 0.01, y, 0.97, 0.8, who, text, colours[who])
        if k:
            right.add_patch(FancyArrowPatch((0.5, y + 1.0), (0.5, y + 0.8), arrowstyle="-|>", mutation_scale=12))
    fig.tight_layout()
    out = Path(__file__).with_name("architecture.png")
    fig.savefig(out, dpi=110)
    print(out)


if __name__ == "__main__":
    main()
