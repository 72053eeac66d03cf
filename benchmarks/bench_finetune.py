"""Speed of one behaviour-cloning step of downstream_bc.py, each path against the previous one, in one process.

A step: cut the windows of a batch of dataset steps, T(s) -> policy head -> MSE, backward, optimizer step.
Paths, for full and last-layer fine-tuning of a component-level transformer:
  before:  the whole last block on every position, T(s) picked from the full output (the code before the query path)
  query:   the last block computes the last observed position alone (`query=`, today's code)
  compile: torch.compile of the encoder, on top of query (full fine-tuning only)
  cached:  last-layer only: the frozen blocks' output read from a cache, only the last block runs (downstream_bc.py once had
           this cache and dropped it for a shorter script: benchmarks/RESULTS.md, "Behaviour-cloning step")
Each path runs `--steps` steps, interleaved over `--rounds` rounds; the best round of each counts.

    OMP_NUM_THREADS=1 python benchmarks/bench_finetune.py --checkpoint runs/<run>/checkpoint.pt
"""

import argparse
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common  # noqa: E402
import downstream_bc as D  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", default=None, help="a component-level checkpoint; default: a random 4 x 128 model")
p.add_argument("--data", default="data/demo/hopper.npz")
p.add_argument("--batch-size", type=int, default=64)
p.add_argument("--steps", type=int, default=10)
p.add_argument("--rounds", type=int, default=3)
p.add_argument("--no-compile", action="store_true")
cli = p.parse_args()
torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))

if cli.checkpoint:
    ckpt = torch.load(cli.checkpoint, weights_only=False)
    encoder = common.model_from_checkpoint(ckpt)
else:
    torch.manual_seed(0)
    encoder, ckpt = common.Transformer(common.TransformerConfig(n_layer=4, n_head=8, n_embd=128)), None
tok = common.Tokenizer(**ckpt["tokenizer"]) if ckpt else common.Tokenizer()
with np.load(cli.data) as f:
    obs, act, starts = f["observations"], f["actions"], f["episode_starts"]
domain = next(d for d, s in common.DOMAINS.items() if s.obs_dim == obs.shape[1] and s.act_dim == act.shape[1])
spec = common.DOMAINS[domain]
tokens = torch.from_numpy(common.step_tokens(tok, obs, act))
first = torch.from_numpy(np.flatnonzero(starts)[np.cumsum(starts) - 1])
C = encoder.cfg.context_len


def windows(ends):
    return common.cut_windows(tokens, first, ends, domain, tok, C)


class Before(D.Policy):  # the previous representation: every position through the last block
    def representation(self, window=None, features=None):
        hidden = self.encoder(window["tokens"], window["components"], window["valid"], causal=self.causal)
        return hidden[torch.arange(len(hidden)), window["length"] - 1]


def make(kind, mode):
    enc = type(encoder)(encoder.cfg)
    enc.load_state_dict(encoder.state_dict())
    policy = (Before if kind == "before" else D.Policy)(enc, spec, obs.mean(0), obs.std(0) + 1e-3, causal=False)
    for q in enc.parameters():
        q.requires_grad_(mode == "full")
    for q in enc.blocks[-1].parameters():
        q.requires_grad_(True)
    if kind == "compile":
        policy.encoder = torch.compile(enc)
    return policy.train(), torch.optim.AdamW([q for q in policy.parameters() if q.requires_grad], lr=3e-4)


gen = torch.Generator().manual_seed(0)
ends_of_run = [torch.randint(len(obs), (cli.batch_size,), generator=gen) for _ in range(cli.steps)]
trunk = None


def run(policy, opt, cached):
    t = time.perf_counter()
    for ends in ends_of_run:
        w = windows(ends)
        if cached:  # the last block on the cached output of the frozen ones
            out = torch.tanh(policy.head(policy.encoder.top(trunk[ends], w["valid"], False, w["length"] - 1)))
        else:
            out = policy(window=w)
        loss = ((out - torch.from_numpy(act[ends.numpy()])) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
    return (time.perf_counter() - t) / cli.steps


paths = [("full", "before"), ("full", "query")] + ([] if cli.no_compile else [("full", "compile")])
paths += [("last-layer", "before"), ("last-layer", "query"), ("last-layer", "cached")]
built = {path: make("query" if path[1] == "cached" else path[1], path[0]) for path in paths}
t0 = time.perf_counter()
with torch.no_grad():
    frozen = built[("last-layer", "cached")][0].eval().encoder
    parts = [(e, windows(e)) for e in torch.arange(len(obs)).split(256)]
    trunk = torch.cat([frozen.trunk(w["tokens"], w["components"], w["valid"], False) for _, w in parts])
built[("last-layer", "cached")][0].train()
cache_s = time.perf_counter() - t0
for path, (policy, opt) in built.items():  # warm-up: compile, allocator
    t0 = time.perf_counter()
    run(policy, opt, path[1] == "cached")
    if path[1] == "compile":
        print(f"compile + first {cli.steps} steps: {time.perf_counter() - t0:.1f} s")
best = {path: min(run(*built[path], path[1] == "cached") for _ in range(cli.rounds)) for path in paths}
print(
    f"{domain}, {encoder.cfg.n_layer} x {encoder.cfg.n_embd}, batch {cli.batch_size}, {torch.get_num_threads()} thread(s); "
    f"caching the frozen blocks' output of {len(obs)} steps: {cache_s:.0f} s ({trunk.numel() * 4 / 2**30:.2f} GB)"
)
print("| mode | path | ms per step | against before |\n| --- | --- | --- | --- |")
for mode, kind in paths:
    print(f"| {mode} | {kind} | {1000 * best[(mode, kind)]:.0f} | {best[(mode, 'before')] / best[(mode, kind)]:.2f}x |")
