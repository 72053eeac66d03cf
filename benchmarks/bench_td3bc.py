"""Cost of one TD3-BC step of downstream_td3bc.py against one BC step of downstream_bc.py, in one process.

What issue 59 asks before planning TD3-BC on a pre-trained representation: how much more a step costs than BC's.
Each path runs the scripts' own step on the same batches of dataset steps (a transformer's fully fine-tuned policy):
  bc:                   cut the windows, T(s) -> head -> MSE, backward, gradient clipping, AdamW step (downstream_bc.py)
  td3bc observation:    the twin critics on the raw observation (`--critic-input observation`, the default): the target
                        actor's action at s', the critics' update, every POLICY_FREQ steps the actor's update and Polyak
  td3bc representation: the same, the critics on T(s) and T'(s') (`--critic-input representation`): two more
                        no-gradient passes of the transformer per step
Steps are timed over an even count (the actor updates every other step), interleaved over `--rounds`; the best round counts.

    OMP_NUM_THREADS=1 python benchmarks/bench_td3bc.py --checkpoint runs/<run>/checkpoint.pt
"""

import argparse
import copy
import os
import sys
import time

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common  # noqa: E402
import downstream_td3bc as T  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--checkpoint", default=None, help="a component-level checkpoint; default: a random 4 x 128 model")
p.add_argument("--data", default="data/demo/hopper.npz")
p.add_argument("--batch-size", type=int, default=64)
p.add_argument("--steps", type=int, default=10, help="per round; rounded up to an even count")
p.add_argument("--rounds", type=int, default=3)
cli = p.parse_args()
torch.set_num_threads(int(os.environ.get("OMP_NUM_THREADS", "1")))
steps = cli.steps + cli.steps % 2

if cli.checkpoint:
    ckpt = torch.load(cli.checkpoint, weights_only=False)
    encoder = common.model_from_checkpoint(ckpt)
else:
    torch.manual_seed(0)
    encoder, ckpt = common.Transformer(common.TransformerConfig(n_layer=4, n_head=8, n_embd=128)), None
tok = common.Tokenizer(**ckpt["tokenizer"]) if ckpt else common.Tokenizer()
with np.load(cli.data) as f:
    obs, act, starts = f["observations"], f["actions"], f["episode_starts"]
    rewards, terminals = f["rewards"].astype(np.float32), f["terminals"].astype(np.float32)
domain = next(d for d, s in common.DOMAINS.items() if s.obs_dim == obs.shape[1] and s.act_dim == act.shape[1])
spec = common.DOMAINS[domain]
tokens = torch.from_numpy(common.step_tokens(tok, obs, act))
first = torch.from_numpy(np.flatnonzero(starts)[np.cumsum(starts) - 1])
C, D = encoder.cfg.context_len, encoder.cfg.n_embd
obs_mean, obs_std = obs.mean(0), obs.std(0) + 1e-3


def window(ends):
    return {"window": common.cut_windows(tokens, first, ends, domain, tok, C)}


def policy_copy():
    enc = type(encoder)(encoder.cfg)
    enc.load_state_dict(encoder.state_dict())
    return T.Policy(enc, spec, obs_mean, obs_std, causal=False).train()


gen = torch.Generator().manual_seed(0)
batches = [torch.randint(len(obs) - 1, (cli.batch_size,), generator=gen) for _ in range(steps)]
actions = lambda ends: torch.from_numpy(act[ends.numpy()])  # noqa: E731


def bc_path():
    policy = policy_copy()
    opt = torch.optim.AdamW(policy.parameters(), lr=1e-4)

    def step(ends, i):
        loss = ((policy(**window(ends)) - actions(ends)) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), 1.0)  # downstream_bc.py's --grad-clip
        opt.step()

    return step


def td3bc_path(critic_input):
    policy = policy_copy()
    raw = critic_input == "observation"
    critic = T.TwinCritic(spec.act_dim, *((obs_mean, obs_std) if raw else (np.zeros(D), np.ones(D))))
    critic_target, policy_target = copy.deepcopy(critic), copy.deepcopy(policy)
    actor_opt, critic_opt = torch.optim.Adam(policy.parameters(), lr=1e-4), torch.optim.Adam(critic.parameters(), lr=3e-4)

    @torch.no_grad()
    def critic_inputs(net, ends):  # as downstream_td3bc.py's: no gradient reaches the actor
        return torch.from_numpy(obs[ends.numpy()]) if raw else net.representation(**window(ends))

    def step(ends, i):  # downstream_td3bc.py's loop body, its logging left out
        nexts, a = ends + 1, actions(ends)
        r, done = torch.from_numpy(rewards[ends.numpy()]), torch.from_numpy(terminals[ends.numpy()])
        o, o_next = critic_inputs(policy, ends), critic_inputs(policy_target, nexts)
        with torch.no_grad():
            noise = (torch.randn_like(a) * T.POLICY_NOISE).clamp(-T.NOISE_CLIP, T.NOISE_CLIP)
            a_next = (policy_target(**window(nexts)) + noise).clamp(-1.0, 1.0)
            target_q = r + 0.99 * (1.0 - done) * critic_target(o_next, a_next).min(0).values
        critic_loss = ((critic(o, a) - target_q) ** 2).mean(1).sum()
        critic_opt.zero_grad(set_to_none=True)
        critic_loss.backward()
        critic_opt.step()
        if i % T.POLICY_FREQ == 0:
            pi = policy(**window(ends))
            q = critic(o, pi)[0]
            actor_loss = -T.ALPHA / q.abs().mean().detach() * q.mean() + ((pi - a) ** 2).mean()
            actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            actor_opt.step()
            with torch.no_grad():
                for net, target in ((critic, critic_target), (policy, policy_target)):
                    for q_, tq in zip(net.parameters(), target.parameters()):
                        tq.lerp_(q_, T.TAU)

    return step


def run(step):
    t = time.perf_counter()
    for i, ends in enumerate(batches):
        step(ends, i)
    return (time.perf_counter() - t) / steps


paths = {"bc": bc_path(), "td3bc observation": td3bc_path("observation"), "td3bc representation": td3bc_path("representation")}
for step in paths.values():  # warm-up: allocator, first-call costs
    run(step)
times = {name: [] for name in paths}
for _ in range(cli.rounds):  # interleaved, so a neighbour's load falls on every path alike
    for name, step in paths.items():
        times[name].append(run(step))
best = {name: min(ts) for name, ts in times.items()}
print(
    f"{domain}, {encoder.cfg.n_layer} x {D}, batch {cli.batch_size}, {torch.get_num_threads()} thread(s), {steps} steps a round"
)
print("| path | ms per step | against bc |\n| --- | --- | --- |")
for name in paths:
    print(f"| {name} | {1000 * best[name]:.0f} | {best[name] / best['bc']:.2f}x |")
