"""The evaluation environment's step, all envs at once against a few at a time, in one process.

Bare: `downstream_bc.make_eval_env(..., chunk=0)`, the study's batched step (16 settings x --num-eval-envs envs, per-env
gravity, one `vmap` over every env). Chunked: the same envs and gravities, stepped --chunk at a time inside one compiled step
(`lax.map` over the chunks, `vmap` within one; the scripts' `--env-chunk`, 64 by default). Both take the same random
actions from the same reset; the script prints each one's time per step, their ratio, and how far apart their observations
are after the timed steps (float rounding only: each env's dynamics are the same). On the CPU, MJX costs less per env in small batches, the positional backend does
not (benchmarks/RESULTS.md, "Evaluation rollouts").

    python benchmarks/bench_env_chunks.py --domain hopper --backend mjx --chunk 64
"""

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
import common  # noqa: E402
import downstream_bc as D  # noqa: E402

p = argparse.ArgumentParser()
p.add_argument("--domain", default="hopper")
p.add_argument(
    "--backend", default="mjx", help="mjx (hopper's and walker2d's demo data) or positional (halfcheetah's and ant's)"
)
p.add_argument("--num-eval-envs", type=int, default=16, help="per setting; 16 settings (the study's 16 x 16 = 256 envs)")
p.add_argument("--chunk", type=int, default=64, help="envs per chunk of the chunked step")
p.add_argument("--steps", type=int, default=28, help="timed steps, after two untimed ones")
cli = p.parse_args()

import jax  # noqa: E402
import jax.numpy as jnp  # noqa: E402

spec = common.DOMAINS[cli.domain]
E = 16 * cli.num_eval_envs
gravities = np.repeat([1.0] * 12 + [0.1, 0.25, 4.0, 10.0], cli.num_eval_envs)
bare = D.make_eval_env(spec, cli.backend, gravities, 1000)
chunked = D.make_eval_env(spec, cli.backend, gravities, 1000, cli.chunk)
keys = jax.random.split(jax.random.PRNGKey(0), E)
actions = [jax.random.uniform(jax.random.PRNGKey(i), (E, spec.act_dim), minval=-1, maxval=1) for i in range(cli.steps + 2)]
final, ms = {}, {}
for name, (reset, step) in (("bare", bare), ("chunked", chunked)):
    state = reset(keys)
    for a in actions[:2]:  # compiles
        state = step(state, a)
    jax.block_until_ready(state.obs)
    t = time.perf_counter()
    for a in actions[2:]:
        state = step(state, a)
    jax.block_until_ready(state.obs)
    ms[name], final[name] = (time.perf_counter() - t) / cli.steps * 1000, state
    print(
        f"{cli.domain} {cli.backend} {E} envs, {name}{f' ({cli.chunk} per chunk)' if name == 'chunked' else ''}: {ms[name]:.0f} ms per step",
        flush=True,
    )
diff = float(jnp.abs(final["bare"].obs - final["chunked"].obs).max())
print(
    f"chunked / bare time: {ms['chunked'] / ms['bare']:.2f}; after {cli.steps + 2} steps max |obs difference| {diff:.2e}, "
    f"dones equal: {bool((final['bare'].done == final['chunked'].done).all())}"
)
