"""Speed of collect_sac.py's compiled loop against bare jitted parts of identical shapes, in one process.

Runs collect_sac.py itself (tiny budget, to a temporary folder) through runpy, then times more calls of
its `train_chunk` against (a) a bare jitted scan of the same SAC updates on the same buffer and batch and
(b) a bare jitted scan of the same batched Brax step with random actions.

    python benchmarks/bench_collect.py --domain hopper
"""

import argparse
import os
import runpy
import sys
import tempfile
import time

import jax

p = argparse.ArgumentParser()
p.add_argument("--domain", default="hopper")
p.add_argument("--num-agents", type=int, default=2)
p.add_argument("--num-envs", type=int, default=64)
p.add_argument("--updates-per-step", type=float, default=0.25)
p.add_argument("--backend", default="auto")
p.add_argument("--chunk-steps", type=int, default=50)
p.add_argument("--repeats", type=int, default=3)
cli = p.parse_args()

root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, root)
out = tempfile.mkdtemp()
steps = 2 * cli.chunk_steps * cli.num_envs
sys.argv = [
    "collect_sac.py",
    "--domains",
    cli.domain,
    "--num-agents",
    str(cli.num_agents),
    "--num-envs",
    str(cli.num_envs),
    "--total-timesteps",
    str(steps),
    "--learning-starts",
    "0",
    "--chunk-steps",
    str(cli.chunk_steps),
    "--num-eval-envs",
    "2",
    "--episode-length",
    "1000",
    "--output-dir",
    out,
    "--wandb-mode",
    "disabled",
    "--updates-per-step",
    str(cli.updates_per_step),
    "--backend",
    cli.backend,
    "--buffer-size",
    str(steps),
    "--eval-interval",
    str(10 * steps),
]
os.chdir(out)
g = runpy.run_path(os.path.join(root, "collect_sac.py"), run_name="__main__")
A, E, L, U, n = g["A"], g["E"], g["L"], g["updates"], cli.chunk_steps
learner, buffer, env_state, key = g["learner"], g["buffer"], g["env_state"], g["key"]
ep_return, ep_length, it0 = g["ep_return"], g["ep_length"], g["iterations"]
held = {"buffer": buffer}  # train_chunk donates its buffer: each call gets the one the last call returned


def loop_call():
    out = g["train_chunk"](learner, held["buffer"], env_state, ep_return, ep_length, key, it0)
    held["buffer"] = out[1]
    return out


def timed(fn, *a):
    jax.block_until_ready(fn(*a))  # compile / warm up
    best = float("inf")
    for _ in range(cli.repeats):
        t = time.perf_counter()
        jax.block_until_ready(fn(*a))
        best = min(best, time.perf_counter() - t)
    return best


loop = timed(loop_call)
filled = g["cap"]
buffer = held["buffer"]


@jax.jit
def bare_updates(learner, key):
    def one(lr, k):
        return jax.vmap(g["sac_update"], in_axes=(0, 0, None, 0))(lr, buffer, filled, jax.random.split(k, A))

    return jax.lax.scan(one, learner, jax.random.split(key, n * U))[0]


@jax.jit
def bare_env(state, key):
    def one(s, k):
        return g["env"].step(s, jax.random.uniform(k, (A * E, L), minval=-1, maxval=1)), None

    return jax.lax.scan(one, state, jax.random.split(key, n))[0]


upd = timed(bare_updates, learner, key)
envt = timed(bare_env, env_state, key)
print(
    f"device: {jax.devices()[0].device_kind}, backend {g['backend']}, {cli.domain}, {A} agents x {E} envs, {U} updates per iteration, batch {g['args'].batch_size}"
)
print(f"bare SAC updates/s (all agents): {n * U * A / upd:.0f}")
print(f"bare env steps/s (all agents):   {n * A * E / envt:.0f}")
print(f"loop: {n * U * A / loop:.0f} updates/s and {n * A * E / loop:.0f} env steps/s, interleaved")
print(f"loop keeps {(upd + envt) / loop:.2f} of the bare rate (bare updates + bare env steps of the same work / loop time)")
