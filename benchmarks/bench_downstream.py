"""Evaluation speed of downstream_bc.py's rollout loop against its bare parts, in one process.

Loop: `downstream_bc.rollout` (Brax step, DLPack hand-off, token history, windows, policy forward).
Bare: the same jitted batched Brax step alone, plus the same policy's forward on one fixed batch of
windows of the same shape. The loop's overhead is loop time / (bare step + bare forward) - 1.

    python benchmarks/bench_downstream.py --domain hopper --num-eval-envs 4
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
p.add_argument("--domain", default="hopper")
p.add_argument("--num-eval-envs", type=int, default=4, help="per setting; 16 settings")
p.add_argument("--steps", type=int, default=100)
p.add_argument("--rounds", type=int, default=2, help="interleaved repetitions; the best time of each part counts")
p.add_argument("--n-layer", type=int, default=4)
p.add_argument("--n-embd", type=int, default=128)
cli = p.parse_args()

import jax  # noqa: E402

spec, tok = common.DOMAINS[cli.domain], common.Tokenizer()
args = D.Args(checkpoint="none", domain=cli.domain, num_eval_envs=cli.num_eval_envs, episode_length=cli.steps)
settings = D.evaluation_settings(args)
N = cli.num_eval_envs
reset, step = D.make_eval_env(spec, "positional", np.repeat([g for _, _, g, _ in settings], N), cli.steps)
keep = D.sensor_mask(np.repeat([i for _, _, _, i in settings], N), spec.obs_dim)
E = len(keep)
torch.manual_seed(0)
encoder = common.Transformer(common.TransformerConfig(n_layer=cli.n_layer, n_head=8, n_embd=cli.n_embd)).eval()
policy = D.Policy(encoder, spec, np.zeros(spec.obs_dim), np.ones(spec.obs_dim), causal=False).eval()


def windows(tokens, first, ends):
    return common.cut_windows(tokens, first, ends, cli.domain, tok, 128)


calls = []


def counted(**kw):  # the rollout stops once every env has terminated: count the steps it really ran
    calls.append({k: v.clone() for k, v in kw["window"].items()} if len(calls) == cli.steps // 2 else None)
    return policy(**kw)


def time_loop():
    calls.clear()
    t = time.perf_counter()
    D.rollout(counted, (reset, step, cli.steps, spec), keep, 0, tok, windows, "cpu")
    return (time.perf_counter() - t) / len(calls)


def time_env():
    state = reset(jax.random.split(jax.random.PRNGKey(0), E))
    actions = jax.random.uniform(jax.random.PRNGKey(1), (cli.steps, E, spec.act_dim), minval=-1.0, maxval=1.0)
    # the 2nd call compiles again (reset's state types)
    state = jax.block_until_ready(step(step(state, actions[0]), actions[0]))
    t = time.perf_counter()
    for i in range(cli.steps):  # blocking on every step, as the rollout does when it reads the observation
        state = jax.block_until_ready(step(state, actions[i]))
    return (time.perf_counter() - t) / cli.steps


@torch.no_grad()
def time_policy():
    fixed = calls[cli.steps // 2]  # the windows the loop's policy read half-way through
    policy(window=fixed)
    t = time.perf_counter()
    for _ in range(cli.steps):
        policy(window=fixed)
    return (time.perf_counter() - t) / cli.steps


D.rollout(counted, (reset, step, 3, spec), keep, 0, tok, windows, "cpu")  # compile and warm up
rounds = [(time_loop(), time_env(), time_policy()) for _ in range(cli.rounds)]  # interleaved: the machine's load drifts
for i, (lp, env, pol) in enumerate(rounds):
    print(f"round {i}: loop {lp * 1e3:.1f} ms, bare Brax step {env * 1e3:.1f} ms, bare policy forward {pol * 1e3:.1f} ms")
loop, bare_env, bare_policy = (min(r[i] for r in rounds) for i in range(3))
print(
    f"device: cpu, {cli.domain}, {E} envs ({len(settings)} settings x {N}), policy on a {cli.n_layer}x{cli.n_embd} transformer"
)
print(
    f"bare Brax step {bare_env * 1e3:.1f} ms + bare policy forward {bare_policy * 1e3:.1f} ms = {(bare_env + bare_policy) * 1e3:.1f} ms per step"
)
print(
    f"rollout loop {loop * 1e3:.1f} ms per step ({E / loop:.0f} env steps/s): overhead {loop / (bare_env + bare_policy) - 1:+.1%}"
)
