"""The paper's Figure 1, made by the pre-training scripts' own code: one real hopper window from data/demo, drawn once per
objective and term, each token marked as read (input), masked or predicted.

Every pasta_*.py beside study.py that states its OBJECTIVE is found (study.pretraining_scripts), imported, and asked for its own
masks(batch, ctx) on the window at its tokenisation level (common.cut_windows; common.cut_step_windows at the modality level).
Nothing here draws a mask of its own making, so a copied variant gets its panel, and a script whose masks can no longer be
drawn fails here (tests/test_masks.py).

    python docs/masks.py --out docs/masks.png
"""

import importlib.util
import os
import sys
from dataclasses import dataclass

import numpy as np
import torch
import tyro

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, ROOT)
import common  # noqa: E402
import study  # noqa: E402


@dataclass
class Args:
    data_dir: str = os.path.join(ROOT, "data", "demo")
    """folder of the <domain>.npz datasets"""
    domain: str = "hopper"
    """the domain of the window"""
    step: int = 400
    """the window ends on s_t of this step of the dataset's first episode"""
    steps_shown: int = 3
    """the window's last steps drawn (the window holds more: 128 tokens, hopper's last 9 steps)"""
    progress: float = 0.5
    """the share of training done that the masks are drawn at (C-SMART and SMART's curriculum grows with it)"""
    seed: int = 0
    """seed of the masks' generator"""
    root: str = ROOT
    """the folder of the pasta_*.py scripts"""
    out: str = os.path.join(ROOT, "docs", "masks.png")
    """the picture"""


def load(path: str):
    """A pre-training script as a module (its __main__ part does not run)."""
    spec = importlib.util.spec_from_file_location(os.path.basename(path)[:-3], path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def panels(args: Args):
    """[(objective, tokenization, term, window, inputs, masked, predicted)] for every script and term, from the script's own
    masks(batch, ctx) on the same window; each of the masks checked to be a (1, T) boolean of the window."""
    tokenizer, spec = common.Tokenizer(), common.DOMAINS[args.domain]
    with np.load(os.path.join(args.data_dir, f"{args.domain}.npz")) as f:
        tokens = torch.from_numpy(common.step_tokens(tokenizer, f["observations"], f["actions"]))
        starts = f["episode_starts"]
    first = torch.from_numpy(np.flatnonzero(starts)[np.cumsum(starts) - 1])
    end = torch.tensor([args.step])
    out = []
    for objective, (name, tokenization) in study.pretraining_scripts(args.root).items():
        module = load(os.path.join(args.root, name))
        if tokenization == "modality":
            window = common.cut_step_windows(tokens, first, end, args.domain, tokenizer, common.matching_steps(args.domain))
        else:
            window = common.cut_windows(tokens, first, end, args.domain, tokenizer, 128)
        ctx = module.Context(args.progress, tokenizer, module.Args(), torch.Generator().manual_seed(args.seed))
        for term, inputs, masked, predicted in module.masks(window, ctx):
            for what, m in (("masked", masked), ("predicted", predicted)):
                if not (isinstance(m, torch.Tensor) and m.dtype == torch.bool and m.shape == window["kinds"].shape):
                    raise SystemExit(
                        f"error: {name}'s masks gave {what} of {term!r} as {m!r}, not a (1, T) boolean of the window"
                    )
            if not predicted.any():
                raise SystemExit(f"error: {name}'s masks predict nothing in the window for {term!r}")
            out.append((objective, tokenization, term, window, inputs, masked, predicted))
    return out, spec


def draw(args: Args):
    """Draw the panels (one row per objective and term, the last `steps_shown` steps of the window) to args.out."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch, Rectangle

    found, spec = panels(args)
    shown = args.steps_shown * spec.step_len  # the component tokens of the last steps: s_{t-n}, a_{t-n}, ..., a_{t-1}, s_t
    width = shown - spec.act_dim  # a_t is not in the window
    fig, ax = plt.subplots(figsize=(0.16 * width + 2.5, 0.42 * len(found) + 1.6))
    colour = {"input": "#dfe7ef", "masked": "#33415c", "random": "#e09f3e"}
    mask_token = common.Tokenizer().mask_token
    for row, (objective, tokenization, term, window, inputs, masked, predicted) in enumerate(found):
        y, n = len(found) - 1 - row, int(window["length"][0])
        cells, x = [], width  # (position, cell width, left edge), from s_t back: a cell per token, its components wide
        for i in range(n - 1, 0, -1):
            kind = window["kinds"][0, i]
            size = 1 if tokenization == "component" else spec.obs_dim if kind == common.KIND_STATE else spec.act_dim
            if x - size < 0:
                break
            x -= size
            cells.append((i, size, x))
        for i, size, x in cells:
            kind = "masked" if masked[0, i] else "input"
            if masked[0, i] and inputs is not None and inputs[0, i] != mask_token:
                kind = "random"  # C-BERT: a chosen token that reads a random value
            ax.add_patch(Rectangle((x, y), size - 0.08, 0.8, color=colour[kind], lw=0))
            if predicted[0, i]:
                ax.plot(x + (size - 0.08) / 2, y + 0.4, "o", ms=3.2, color="#c1121f")
        ax.text(-0.6, y + 0.4, f"{objective}: {term}", ha="right", va="center", fontsize=8)
    for k in range(args.steps_shown):  # the steps above the rows
        x0 = k * spec.step_len
        label = "s_t" if k == args.steps_shown - 1 else f"s_{{t-{args.steps_shown - 1 - k}}}"
        ax.text(x0 + spec.obs_dim / 2, len(found) + 0.15, f"${label}$", ha="center", fontsize=8)
        if k < args.steps_shown - 1:
            act = "a_{t-1}" if k == args.steps_shown - 2 else f"a_{{t-{args.steps_shown - 1 - k}}}"
            ax.text(x0 + spec.obs_dim + spec.act_dim / 2, len(found) + 0.15, f"${act}$", ha="center", fontsize=8)
    legend = [Patch(color=colour["input"], label="read as it is"), Patch(color=colour["masked"], label="masked (MASK)")]
    legend += [Patch(color=colour["random"], label="C-BERT: a random value")]
    legend += [plt.Line2D([], [], marker="o", color="#c1121f", lw=0, ms=4, label="predicted: in the loss")]
    ax.legend(handles=legend, loc="upper center", bbox_to_anchor=(0.5, -0.02), ncol=4, fontsize=7, frameon=False)
    ax.set_xlim(-0.2, width + 0.2), ax.set_ylim(-0.3, len(found) + 0.7), ax.axis("off")
    ax.set_title(
        f"One {args.domain} window (data/demo, step {args.step}), its last {args.steps_shown} steps, masked by each script's own "
        f"masks()\n(training progress {args.progress:g}; a cell per component token, a wide cell per token at the modality level)",
        fontsize=8,
    )
    fig.tight_layout()
    os.makedirs(os.path.dirname(os.path.abspath(args.out)), exist_ok=True)
    fig.savefig(args.out, dpi=110), plt.close(fig)
    return found


if __name__ == "__main__":
    args = tyro.cli(Args)
    found = draw(args)
    print(f"{len(found)} panels from {len({p[0] for p in found})} objectives -> {args.out}")
