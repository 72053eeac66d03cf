"""The transformer's CPU training step with glibc's default handling of freed memory against freed memory kept.

By default glibc hands large freed blocks back to the system (munmap, or trimming the top of the heap), so every
training step faults its activations' pages in again, and the kernel zeroes each one. `MALLOC_MMAP_MAX_=0` and a
large `MALLOC_TRIM_THRESHOLD_` keep them for the next step; `study.py` sets both for every step it runs. The two
settings are compared in one process: after a warm-up, each round forks one child per setting (the child sets it
with `mallopt`, takes two untimed steps, then times `--steps` steps), so both start from the same model and memory.

    python benchmarks/bench_malloc.py --rounds 6

Reported per setting: median ms per step, minor page faults per step and system CPU ms per step (the faults' cost).
Steps: `pretrain` (4 layers x 128, batch 64 x context 128, a 1024-bin head and `common.bin_cross_entropy` on every
real position, AdamW) and `bc` (T(s) at the last real token, a 512-GELU head to 3 actions, MSE), as bench_peers.py.
"""

import argparse
import ctypes
import json
import os
import resource
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--rounds", type=int, default=6, help="forked children per setting, taken in turns")
p.add_argument("--steps", type=int, default=3, help="timed steps per child")
p.add_argument("--kinds", default="pretrain,bc")
p.add_argument("--threads", type=int, default=1)
cli = p.parse_args()
torch.set_num_threads(cli.threads)
M_TRIM_THRESHOLD, M_MMAP_MAX = -1, -4  # glibc's mallopt parameters (malloc.h)
B, T, BINS = 64, 128, 1024
cfg = common.TransformerConfig(n_layer=4, n_head=8, n_embd=128, context_len=T)
g = torch.Generator().manual_seed(0)
tokens, components = torch.randint(BINS, (B, T), generator=g), torch.randint(1, common.MAX_STEP_LEN + 1, (B, T), generator=g)
valid = torch.ones(B, T, dtype=torch.bool)
valid[::8, T - T // 4 :] = False  # one window in eight ends in padding
tokens[~valid], components[~valid] = BINS + 5, 0
targets, query, actions = torch.randint(BINS, (B, T), generator=g), valid.sum(1) - 1, torch.rand(B, 3, generator=g) * 2 - 1


def step(model, head, opt, kind):
    if kind == "pretrain":
        loss = common.bin_cross_entropy(model.logits(model(tokens, components, valid)[valid]), targets[valid])
    else:
        loss = F.mse_loss(torch.tanh(head(model(tokens, components, valid, query=query))), actions)
    opt.zero_grad(set_to_none=True)
    loss.backward()
    opt.step()


def child(setting, parts, kind, fd):
    if setting == "kept":
        libc = ctypes.CDLL("libc.so.6")
        libc.mallopt(M_MMAP_MAX, 0)
        libc.mallopt(M_TRIM_THRESHOLD, 2**31 - 1)
    step(*parts, kind), step(*parts, kind)  # copy-on-write faults and the heap's growth, for both settings alike
    r0, times = resource.getrusage(resource.RUSAGE_SELF), []
    for _ in range(cli.steps):
        t = time.perf_counter()
        step(*parts, kind)
        times.append(time.perf_counter() - t)
    r1 = resource.getrusage(resource.RUSAGE_SELF)
    os.write(
        fd, json.dumps([times, (r1.ru_minflt - r0.ru_minflt) / cli.steps, (r1.ru_stime - r0.ru_stime) / cli.steps]).encode()
    )
    os._exit(0)


print(f"torch {torch.__version__}, {cli.threads} thread(s), {cli.rounds} rounds x {cli.steps} steps per setting")
print(
    "| step | freed memory | ms per step (median) | minor faults per step | system ms per step |\n| --- | --- | --- | --- | --- |"
)
for kind in cli.kinds.split(","):
    torch.manual_seed(0)
    model = common.Transformer(cfg)
    head = nn.Sequential(nn.Linear(cfg.n_embd, 512), nn.GELU(), nn.Linear(512, 3))
    parts = (model, head, torch.optim.AdamW([*model.parameters(), *head.parameters()], lr=3e-4))
    step(*parts, kind)
    out = {"default": [], "kept": []}
    for _ in range(cli.rounds):
        for setting in out:
            r, w = os.pipe()
            if (pid := os.fork()) == 0:
                os.close(r)
                child(setting, parts, kind, w)
            os.close(w)
            with os.fdopen(r) as f:
                out[setting].append(json.loads(f.read()))
            os.waitpid(pid, 0)
    for setting, runs in out.items():
        times = sorted(t for run in runs for t in run[0])
        faults, system = sum(run[1] for run in runs) / len(runs), sum(run[2] for run in runs) / len(runs)
        print(f"| {kind} | {setting} | {times[len(times) // 2] * 1e3:.0f} | {faults:.0f} | {system * 1e3:.0f} |", flush=True)
