"""Training tokens per second of each pre-training script's real step against a bare step, in one process.

Real step: the script's own `sample_batch` (window cutting from the datasets) and `objective` (masks,
forward, head on the predicted positions), the loss, backward, clip and AdamW step, as in its main loop.
Bare step: one fixed batch of the same shape, forward through the same transformer, the head on every
real position, cross-entropy, backward and step. Tokens counted the same way for both (real tokens).

    python benchmarks/bench_pretrain.py --data-dir data/demo
"""

import argparse
import importlib
import os
import sys
import time

import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--data-dir", default="data/demo")
p.add_argument("--domains", default="all")
p.add_argument("--scripts", default="pasta_cgpt,pasta_cbert,pasta_cmtm,pasta_csmart,pasta_mtm,pasta_smart")
p.add_argument("--steps", type=int, default=20)
p.add_argument("--batch-size", type=int, default=None, help="default: the scripts' default")
p.add_argument("--n-layer", type=int, default=None)
p.add_argument("--n-embd", type=int, default=None)
p.add_argument("--compile", action="store_true", help="torch.compile the model, as the scripts' --compile")
p.add_argument("--peak-tflops", type=float, default=989.4, help="the card's dense bf16 peak, for MFU (H100 SXM: 989.4)")
cli = p.parse_args()
device = "cuda" if torch.cuda.is_available() else "cpu"


def make(module, data):
    torch.manual_seed(0)
    cfg = common.TransformerConfig(n_layer=args.n_layer, n_head=args.n_head, n_embd=args.n_embd, context_len=args.context_len)
    model = (common.ModalityTransformer(cfg, list(data)) if module.TOKENIZATION == "modality" else common.Transformer(cfg)).to(
        device
    )
    return model, torch.optim.AdamW(model.parameters(), lr=args.learning_rate, fused=device == "cuda")


def run(step_fn, steps):
    step_fn()  # warm-up
    if device == "cuda":
        torch.cuda.synchronize()
    t, tokens = time.perf_counter(), 0
    for _ in range(steps):
        tokens += step_fn()
    if device == "cuda":
        torch.cuda.synchronize()
    elapsed = time.perf_counter() - t
    return tokens / elapsed, steps / elapsed


def flops_per_step(model, args):
    """Model FLOPs of one training step (PaLM / nanoGPT count): 6 per parameter and position outside the
    embeddings, plus 12 x layers x width x context per position for attention; every position of the batch."""
    embeddings = sum(m.weight.numel() for m in model.modules() if isinstance(m, torch.nn.Embedding))
    n = model.num_parameters() - embeddings
    per_position = 6 * n + 12 * args.n_layer * args.n_embd * args.context_len
    return per_position * args.batch_size * args.context_len


tokenizer = common.Tokenizer()
print(f"device: {torch.cuda.get_device_name() if device == 'cuda' else 'cpu'}, torch threads {torch.get_num_threads()}")
for name in cli.scripts.split(","):
    module = importlib.import_module(name)
    args = module.Args(domains=cli.domains, data_dir=cli.data_dir)
    for k in ("batch_size", "n_layer", "n_embd"):
        if getattr(cli, k) is not None:
            setattr(args, k, getattr(cli, k))
    data = module.load_datasets(args, tokenizer)
    model, opt = make(module, data)
    flops = flops_per_step(model, args)
    if cli.compile:
        model = torch.compile(model)
    gen = torch.Generator().manual_seed(0)

    def real_step():
        batch = module.sample_batch(data, "train", args.batch_size, tokenizer, args, gen)
        with torch.autocast("cuda", torch.bfloat16, enabled=device == "cuda"):
            terms = module.objective(model, batch, 0.5, tokenizer, args, gen)
            loss = sum(common.bin_cross_entropy(logits.float(), targets) for logits, targets, _, _ in terms) / len(terms)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        opt.step()
        return int(batch["valid"].sum())

    fixed = {k: v.to(device) for k, v in module.sample_batch(data, "train", args.batch_size, tokenizer, args, gen).items()}

    def bare_step():
        with torch.autocast("cuda", torch.bfloat16, enabled=device == "cuda"):
            if module.TOKENIZATION == "modality":  # every component of every real token predicted
                hidden, ((logits, targets, _, _),) = model(
                    fixed, predict=[fixed["valid"] & (fixed["kinds"] >= common.KIND_STATE)]
                )
            else:  # every real position predicted
                hidden = model(fixed["tokens"], fixed["components"], fixed["valid"])
                logits, targets = (
                    model.logits(hidden[fixed["valid"]]),
                    fixed["tokens"][fixed["valid"]].clamp(max=tokenizer.num_bins - 1),
                )
            loss = common.bin_cross_entropy(logits.float(), targets)
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), args.grad_clip)
        opt.step()
        return int(fixed["valid"].sum())

    bare, bare_steps = run(bare_step, cli.steps)
    real, real_steps = run(real_step, cli.steps)
    mfu = (
        f", MFU real {real_steps * flops / cli.peak_tflops / 1e12:.1%} bare {bare_steps * flops / cli.peak_tflops / 1e12:.1%}"
        if device == "cuda"
        else ""
    )
    print(
        f"{name}: {args.n_layer}x{args.n_embd}, batch {args.batch_size}: real {real:,.0f} tok/s, bare {bare:,.0f} tok/s, ratio {real / bare:.2f}{mfu}"
    )
