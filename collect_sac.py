"""Collect PASTA's offline datasets: train SAC agents on Brax and keep the latest 20% of their trajectories.

The whole loop is JAX: Brax step, replay insert and gradient updates run in one `jax.lax.scan`, and the
agents (seeds) of a domain train side by side under `jax.vmap`. One dataset per domain is written to
`<output-dir>/<domain>.npz` (layout in docs/datasets.md, "Dataset format"), with its metadata inside.

    python collect_sac.py --domains hopper --output-dir data/sac
"""

import json
import os
import sys
import time
from dataclasses import asdict, dataclass
from functools import partial

import numpy as np
import tyro

import common

# JAX's persistent compilation cache: a resumed run finds its SAC step compiled (the same executable, so the same numbers); unless the user set it
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", os.path.join(os.path.expanduser("~"), ".cache", "pasta", "jax"))


@dataclass
class Args:
    exp_name: str = os.path.basename(__file__)[: -len(".py")]
    """the name of this experiment"""
    runs_dir: str = "runs"
    """folder the run folder <runs_dir>/<run_name>/ is written in"""
    domains: str = "all"
    """one domain, a comma-separated list, or `all` (halfcheetah, hopper, walker2d, ant)"""
    seed: int = 1
    """seed of the first agent; agent i uses seed + i"""
    num_agents: int = 2
    """SAC agents (seeds) trained at once per domain (paper: 10)"""
    total_timesteps: int = 100_000
    """environment steps per agent (paper: 5,000,000)"""
    num_envs: int = 64
    """parallel environments per agent"""
    backend: str = "auto"
    """Brax physics backend: positional (descends from the paper's Brax 0.0.15 'pbd'), spring, generalized, mjx, or auto (per domain: AUTO_BACKENDS)"""
    episode_length: int = 1000
    """time limit of an episode (paper: 1000)"""
    keep_fraction: float = 0.2
    """share of each agent's transitions kept, its latest complete episodes (paper: 0.2; the shipped demo data: 0.04, to fit the repository)"""
    expert_span: float = 0.2
    """share of training, from the end, whose deterministic evaluations average into the expert return (paper: the kept data's span, 0.2)"""

    # SAC, paper's appendix table
    learning_rate: float = 3e-4
    """Adam step size of actor, critics and temperature"""
    gamma: float = 0.99
    """discount"""
    tau: float = 0.005
    """target smoothing coefficient"""
    batch_size: int = 256
    """minibatch size"""
    hidden_size: int = 256
    """units in each of the 2 hidden layers (ReLU)"""
    buffer_size: int = 1_000_000
    """replay buffer size per agent (must hold at least keep_fraction of total_timesteps)"""
    updates_per_step: float = 0.25
    """gradient steps per environment step of an agent (paper: 1; 0.25 with 64 envs learns about as much per CPU-second and collects 4x the data, benchmarks/RESULTS.md)"""
    learning_starts: int = 5_000
    """environment steps per agent with uniform random actions before learning starts"""

    # evaluation, checkpoints, outputs
    eval_interval: int = 51_200
    """environment steps per agent between deterministic evaluations (the learning curve; the expert return averages those of the kept data's span)"""
    num_eval_envs: int = 8
    """rollouts per agent in each evaluation, and rollouts of each reference policy (zero action, uniform random)"""
    chunk_steps: int = 200
    """iterations (one batched env step each) per compiled call: the granularity of logs, progress and checkpoints"""
    checkpoint_every: int = 5
    """chunks between checkpoints (`<output-dir>/checkpoints/<domain>.npz`: learners, optimisers, replay buffer, env states, RNG, curves)"""
    resume: bool = True
    """continue from a domain's checkpoint when one exists (same settings; it is kept once the dataset is written, so a larger --total-timesteps trains on); --no-resume starts afresh"""
    output_dir: str = "data/sac"
    """where the datasets go (the shipped demo dataset lives in data/demo and is never the default)"""
    overwrite: bool = False
    """replace existing datasets"""
    save_model: bool = False
    """also keep each agent's final actor beside the dataset (`<output-dir>/<domain>.actors.npz`), to roll it out or render it later"""
    capture_video: bool = False
    """render one deterministic episode of the best agent per domain to videos/<run_name>/<domain>_expert.mp4 (and wandb); on the CPU about 0.1 s
    per 240 x 320 frame, up to 2 minutes per 1000-step episode"""
    wandb_mode: str = "offline"
    """wandb mode: online, offline or disabled"""
    wandb_project: str = "pasta"
    """wandb project"""
    wandb_entity: str | None = None
    """wandb entity (team)"""


AUTO_BACKENDS = {"halfcheetah": "positional", "hopper": "mjx", "walker2d": "mjx", "ant": "positional"}
"""--backend auto: MuJoCo's own physics (mjx) where positional makes standing still a local optimum SAC does not leave (docs/datasets.md)"""
# settings a checkpoint must share with the command that resumes it
RESUME_KEYS = (
    "seed",
    "num_agents",
    "num_envs",
    "episode_length",
    "learning_rate",
    "gamma",
    "tau",
    "batch_size",
    "hidden_size",
    "buffer_size",
    "updates_per_step",
    "learning_starts",
    "chunk_steps",
    "eval_interval",
    "num_eval_envs",
)


def clearly_above(expert: float, references) -> bool:
    """Does the expert return clearly beat every reference policy (at least 1.5x the best, and 100 above it)?"""
    best = max(references)
    return expert >= best + max(100.0, 0.5 * abs(best))


def check_args(args: Args) -> list:
    try:
        domains = common.resolve_domains(args.domains)
    except ValueError as e:
        raise SystemExit(f"error: {e}")
    for name in (
        "num_agents",
        "total_timesteps",
        "num_envs",
        "batch_size",
        "buffer_size",
        "num_eval_envs",
        "chunk_steps",
        "episode_length",
        "eval_interval",
        "checkpoint_every",
    ):
        if getattr(args, name) <= 0:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be positive, got {getattr(args, name)}")
    for name in ("keep_fraction", "expert_span"):
        if not 0 < getattr(args, name) <= 1:
            raise SystemExit(f"error: --{name.replace('_', '-')} must be in (0, 1], got {getattr(args, name)}")
    if args.updates_per_step * args.num_envs < 0.5:
        raise SystemExit(
            f"error: --updates-per-step x --num-envs must be at least one update per iteration, got {args.updates_per_step}"
        )
    if args.backend not in ("auto", "positional", "spring", "generalized", "mjx"):
        raise SystemExit(f"error: unknown --backend {args.backend!r}; valid: auto, positional, spring, generalized, mjx")
    if args.buffer_size < args.keep_fraction * args.total_timesteps:
        raise SystemExit(
            "error: --buffer-size must hold keep_fraction * total_timesteps (the kept data is read from the replay buffer)"
        )
    for d in domains:
        path = os.path.join(args.output_dir, f"{d}.npz")
        if os.path.exists(path) and not args.overwrite:
            raise SystemExit(f"error: {path} exists; pass --overwrite to replace it")
    return domains


def renderer_check():
    """Start MuJoCo's renderer once (headless: EGL unless MUJOCO_GL says otherwise); a clear error where none can start."""
    os.environ.setdefault("MUJOCO_GL", "egl")
    try:
        import mujoco

        mujoco.Renderer(mujoco.MjModel.from_xml_string("<mujoco/>"), 240, 320).close()
    except Exception as e:  # noqa: BLE001 - whatever the GL back-end raised
        raise SystemExit(
            f"error: --capture-video cannot start MuJoCo's renderer (MUJOCO_GL={os.environ['MUJOCO_GL']}): {type(e).__name__}: {e}; "
            "on Debian/Ubuntu install EGL with `apt-get install libegl1 libgl1-mesa-dri`, or set MUJOCO_GL=osmesa (libosmesa6)"
        )


def render_video(mj_model, trajectory, path: str, fps: float, height: int = 240, width: int = 320):
    """(T, H, W, 3) uint8 frames of a recorded trajectory [(q, qd)] from the model's tracking camera, written to `path` (mp4)."""
    import imageio
    import mujoco

    renderer, data = mujoco.Renderer(mj_model, height, width), mujoco.MjData(mj_model)
    frames = []
    for q, qd in tqdm(trajectory, desc=f"rendering {os.path.basename(path)}", leave=False):
        data.qpos, data.qvel = q, qd
        mujoco.mj_forward(mj_model, data)
        renderer.update_scene(data, camera=0 if mj_model.ncam else -1)
        frames.append(renderer.render().copy())
    renderer.close()
    os.makedirs(os.path.dirname(path), exist_ok=True)
    imageio.mimwrite(path, frames, fps=float(fps), macro_block_size=8)
    return np.stack(frames)


def select_latest(episode_ends, episode_lengths, total_transitions: int, keep_fraction: float):
    """Indices of the latest complete episodes that together cover `keep_fraction` of all transitions.

    episode_ends: (E,) time at which each episode ended; episode_lengths: (E,) its number of steps;
    total_transitions: every transition the agent produced (complete episodes or not).
    """
    order = np.argsort(-np.asarray(episode_ends), kind="stable")  # newest first
    covered = np.cumsum(np.asarray(episode_lengths)[order])
    target = keep_fraction * total_transitions
    n = int(np.searchsorted(covered, target, side="left")) + 1  # smallest count that reaches the target
    return np.sort(order[: min(n, len(order))])


def split_episodes(dones, t0: int):
    """Episodes of one env's time-ordered history: (start, stop, end_time) for each complete one.

    dones: (T,) bool, True on the last step of an episode. t0: global time of dones[0]. The first episode
    is complete only when the history starts at time 0 (otherwise its start fell out of the buffer).
    """
    ends = np.flatnonzero(dones)
    starts = np.concatenate([[0], ends[:-1] + 1])
    keep = np.ones(len(ends), bool)
    if t0 > 0 and len(ends):
        keep[0] = False
    return [(int(s), int(e) + 1, t0 + int(e)) for s, e, k in zip(starts, ends, keep) if k]


if __name__ == "__main__":
    args = tyro.cli(Args)
    domains = check_args(args)
    if args.capture_video:  # before anything is written, and before Brax imports MuJoCo (which reads MUJOCO_GL once)
        renderer_check()

    import brax
    import flax.linen as nn
    import jax
    import jax.numpy as jnp
    import optax
    from brax import envs
    from tqdm import tqdm

    run_name = f"{args.domains.replace(',', '+')}__{args.exp_name}__{args.seed}__{int(time.time())}"
    run_dir = os.path.join(args.runs_dir, run_name)
    os.makedirs(run_dir, exist_ok=True)
    os.makedirs(args.output_dir, exist_ok=True)
    import wandb

    wandb.init(
        project=args.wandb_project,
        entity=args.wandb_entity,
        mode=args.wandb_mode,
        name=run_name,
        config=asdict(args),
        dir=run_dir,
    )
    with open(os.path.join(run_dir, "config.json"), "w") as f:
        json.dump({"args": asdict(args), "command": " ".join(sys.argv)}, f, indent=2)

    LOG_STD_MIN, LOG_STD_MAX = -5.0, 2.0

    class Actor(nn.Module):
        act_dim: int
        hidden: int

        @nn.compact
        def __call__(self, obs):
            x = nn.relu(nn.Dense(self.hidden)(obs))
            x = nn.relu(nn.Dense(self.hidden)(x))
            mean, log_std = nn.Dense(self.act_dim)(x), nn.Dense(self.act_dim)(x)
            log_std = LOG_STD_MIN + 0.5 * (LOG_STD_MAX - LOG_STD_MIN) * (jnp.tanh(log_std) + 1)  # CleanRL's squash
            return mean, log_std

    class TwinCritic(nn.Module):
        hidden: int

        @nn.compact
        def __call__(self, obs, act):
            qs = []
            for _ in range(2):
                x = jnp.concatenate([obs, act], -1)
                x = nn.relu(nn.Dense(self.hidden)(x))
                x = nn.relu(nn.Dense(self.hidden)(x))
                qs.append(nn.Dense(1)(x)[..., 0])
            return jnp.stack(qs)  # (2, B)

    def sample_action(actor, params, obs, key):
        mean, log_std = actor.apply(params, obs)
        u = mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape)
        # log N(u) - log|d tanh(u)/du|, the correction written stably
        logp = (-0.5 * ((u - mean) / jnp.exp(log_std)) ** 2 - log_std - 0.5 * jnp.log(2 * jnp.pi)).sum(-1)
        logp -= (2 * (jnp.log(2.0) - u - jax.nn.softplus(-2 * u))).sum(-1)
        return jnp.tanh(u), logp

    def tree_where(cond, a, b):  # per-env select between two batched env states
        return jax.tree.map(lambda x, y: jnp.where(cond.reshape(cond.shape + (1,) * (x.ndim - cond.ndim)), x, y), a, b)

    summary = {}
    for domain in domains:
        spec = common.DOMAINS[domain]
        backend = AUTO_BACKENDS[domain] if args.backend == "auto" else args.backend
        A, E, K, L = args.num_agents, args.num_envs, spec.obs_dim, spec.act_dim
        iterations = -(-args.total_timesteps // E)
        iterations = -(-iterations // args.chunk_steps) * args.chunk_steps  # whole chunks
        cap = max(1, args.buffer_size // E)  # buffer rows; each row holds one step of every env
        updates = int(round(args.updates_per_step * E))
        start_iter = -(-args.learning_starts // E)
        settings = {k: getattr(args, k) for k in RESUME_KEYS} | {"backend": backend}
        ckpt_path = os.path.join(args.output_dir, "checkpoints", f"{domain}.npz")
        resume = os.path.exists(ckpt_path) and args.resume
        if resume:  # checked before anything is built or compiled
            with np.load(ckpt_path) as f:
                info = json.loads(str(f["info"]))
            changed = [k for k in settings if info["settings"].get(k) != settings[k]]
            if changed:
                was = ", ".join(f"--{k.replace('_', '-')} {info['settings'].get(k)}" for k in changed)
                raise SystemExit(
                    f"error: {ckpt_path} was written with other settings ({was}); pass them again, or --no-resume to start afresh"
                )
            if info["it"] > iterations:
                raise SystemExit(
                    f"error: {ckpt_path} is at {info['it'] * E} steps per agent, past --total-timesteps {args.total_timesteps}"
                )
        env = envs.create(
            spec.brax_env, episode_length=args.episode_length, auto_reset=False, batch_size=A * E, backend=backend
        )
        actor, critic = Actor(L, args.hidden_size), TwinCritic(args.hidden_size)
        adam = optax.adam(args.learning_rate)

        def init_learner(key):
            ka, kc = jax.random.split(key)
            actor_params = actor.init(ka, jnp.zeros((1, K)))
            critic_params = critic.init(kc, jnp.zeros((1, K)), jnp.zeros((1, L)))
            log_alpha = jnp.zeros(())
            return dict(
                actor=actor_params,
                critic=critic_params,
                target=critic_params,
                log_alpha=log_alpha,
                actor_opt=adam.init(actor_params),
                critic_opt=adam.init(critic_params),
                alpha_opt=adam.init(log_alpha),
            )

        def sac_update(learner, buffer, filled, key):
            """One SAC gradient step of one agent (CleanRL's losses, automatic temperature)."""
            kt, ke, kn, kp = jax.random.split(key, 4)
            t, e = jax.random.randint(kt, (args.batch_size,), 0, filled), jax.random.randint(ke, (args.batch_size,), 0, E)
            obs, act, rew, next_obs, term = (buffer[k][t, e] for k in ("obs", "act", "rew", "next_obs", "term"))
            alpha = jnp.exp(learner["log_alpha"])
            next_act, next_logp = sample_action(actor, learner["actor"], next_obs, kn)
            next_q = critic.apply(learner["target"], next_obs, next_act).min(0) - alpha * next_logp
            target_q = jax.lax.stop_gradient(rew + args.gamma * (1.0 - term) * next_q)

            def critic_loss(p):
                return ((critic.apply(p, obs, act) - target_q) ** 2).mean(1).sum()

            q_loss, grads = jax.value_and_grad(critic_loss)(learner["critic"])
            upd, critic_opt = adam.update(grads, learner["critic_opt"])
            critic_params = optax.apply_updates(learner["critic"], upd)

            def actor_loss(p):
                a, logp = sample_action(actor, p, obs, kp)
                return (alpha * logp - critic.apply(critic_params, obs, a).min(0)).mean(), logp

            (pi_loss, logp), grads = jax.value_and_grad(actor_loss, has_aux=True)(learner["actor"])
            upd, actor_opt = adam.update(grads, learner["actor_opt"])
            actor_params = optax.apply_updates(learner["actor"], upd)
            entropy_gap = jax.lax.stop_gradient(logp).mean() - L  # target entropy -|A|
            grad = jax.grad(lambda la: -la * entropy_gap)(learner["log_alpha"])
            upd, alpha_opt = adam.update(grad, learner["alpha_opt"])
            target = jax.tree.map(lambda t_, c: (1 - args.tau) * t_ + args.tau * c, learner["target"], critic_params)
            new = dict(
                actor=actor_params,
                critic=critic_params,
                target=target,
                log_alpha=optax.apply_updates(learner["log_alpha"], upd),
                actor_opt=actor_opt,
                critic_opt=critic_opt,
                alpha_opt=alpha_opt,
            )
            return new, jnp.stack([q_loss, pi_loss, alpha])

        def iteration(carry, it):
            learner, buffer, env_state, ep_return, ep_length, stats, key = carry
            key, ka, kr, ku, ks = jax.random.split(key, 5)
            obs = env_state.obs.reshape(A, E, K)
            policy_act, _ = jax.vmap(partial(sample_action, actor))(learner["actor"], obs, jax.random.split(ka, A))
            random_act = jax.random.uniform(kr, (A, E, L), minval=-1.0, maxval=1.0)
            act = jnp.where(it < start_iter, random_act, policy_act)
            nstate = env.step(env_state, act.reshape(A * E, L))
            done, trunc = nstate.done, nstate.info["truncation"]
            row = it % cap
            step = dict(
                obs=obs,
                act=act,
                rew=nstate.reward.reshape(A, E),
                next_obs=nstate.obs.reshape(A, E, K),
                term=(done * (1 - trunc)).reshape(A, E),
                done=done.reshape(A, E),
            )
            buffer = {k: buffer[k].at[:, row].set(v.astype(buffer[k].dtype)) for k, v in step.items()}
            ep_return, ep_length = ep_return + nstate.reward, ep_length + 1
            stats = stats + jnp.stack(
                [(x * done).reshape(A, E).sum(1) for x in (ep_return, ep_length, jnp.ones_like(done))], 1
            )  # (A, 3)
            ep_return, ep_length = ep_return * (1 - done), ep_length * (1 - done)
            # every env that is done starts again from its own fresh random state
            env_state = jax.lax.cond(done.any(), lambda: tree_where(done > 0, env.reset(ks), nstate), lambda: nstate)
            filled = jnp.minimum(it + 1, cap)

            def learn(learner):
                def one(lr, k):
                    return jax.vmap(sac_update, in_axes=(0, 0, None, 0))(lr, buffer, filled, jax.random.split(k, A))

                learner, losses = jax.lax.scan(one, learner, jax.random.split(ku, updates))
                return learner, losses.mean(0)

            learner, losses = jax.lax.cond(it >= start_iter, learn, lambda lr: (lr, jnp.zeros((A, 3))), learner)
            return (learner, buffer, env_state, ep_return, ep_length, stats, key), losses

        @partial(jax.jit, donate_argnums=(1,))
        def train_chunk(learner, buffer, env_state, ep_return, ep_length, key, it0):
            carry = (learner, buffer, env_state, ep_return, ep_length, jnp.zeros((A, 3)), key)
            carry, losses = jax.lax.scan(iteration, carry, it0 + jnp.arange(args.chunk_steps))
            learner, buffer, env_state, ep_return, ep_length, stats, key = carry
            # strong types, as reset's: one compile, not two
            env_state = jax.tree.map(lambda x: jnp.asarray(x, x.dtype), env_state)
            return learner, buffer, env_state, ep_return, ep_length, key, stats, losses.mean(0)

        # deterministic evaluation of every agent, beside the two reference policies: zero action and uniform random actions
        n = args.num_eval_envs
        eval_env = envs.create(
            spec.brax_env, episode_length=args.episode_length, auto_reset=False, batch_size=(A + 2) * n, backend=backend
        )

        @jax.jit
        def evaluate(actor_params, key):
            def step(carry):
                state, total, length, alive, t, key = carry
                key, ka = jax.random.split(key)
                obs = state.obs.reshape(A + 2, n, K)
                policy = jnp.tanh(jax.vmap(actor.apply)(actor_params, obs[:A])[0])
                act = jnp.concatenate(
                    [policy, jnp.zeros((1, n, L)), jax.random.uniform(ka, (1, n, L), minval=-1.0, maxval=1.0)]
                )
                state = eval_env.step(state, act.reshape(-1, L))
                total, length = total + jnp.where(alive > 0, state.reward, 0.0), length + alive
                return state, total, length, alive * (1 - state.done), t + 1, key

            key, kr = jax.random.split(key)
            init = (eval_env.reset(kr), jnp.zeros((A + 2) * n), jnp.zeros((A + 2) * n), jnp.ones((A + 2) * n), 0, key)
            _, total, length, _, _, _ = jax.lax.while_loop(
                lambda c: (c[4] < args.episode_length) & (c[3].sum() > 0), step, init
            )
            return total.reshape(A + 2, n), length.reshape(A + 2, n)

        key = jax.random.PRNGKey(args.seed)
        key, kenv = jax.random.split(key)
        learner = jax.vmap(init_learner)(jnp.stack([jax.random.PRNGKey(args.seed + i) for i in range(A)]))
        shapes = dict(obs=K, act=L, rew=None, next_obs=K, term=None, done=None)
        buffer = {
            k: jnp.zeros((A, cap, E) + ((d,) if d else ()), jnp.bool_ if k == "done" else jnp.float32)
            for k, d in shapes.items()
        }
        env_state = env.reset(kenv)
        ep_return, ep_length = jnp.zeros(A * E), jnp.zeros(A * E)  # returns and lengths of the episodes under way
        curve, start_it, time_before = (
            [],
            0,
            0.0,
        )  # curve: [env steps, per-agent, zero-action and random mean returns, same for lengths]
        if resume:
            with np.load(ckpt_path) as f:
                state = (learner, env_state, ep_return, ep_length, key)
                leaves = [jnp.asarray(f[f"leaf_{i}"]) for i in range(len(jax.tree.leaves(state)))]
                learner, env_state, ep_return, ep_length, key = jax.tree.unflatten(jax.tree.structure(state), leaves)
                buffer = {k: v.at[:, : f[f"buffer_{k}"].shape[1]].set(f[f"buffer_{k}"]) for k, v in buffer.items()}
            curve, start_it, time_before = info["curve"], info["it"], info["wall_time_s"]
            print(f"{domain}: resuming from {ckpt_path} at {start_it * E:,} steps per agent")
        t_start = time.time()
        pbar = tqdm(
            range(start_it, iterations, args.chunk_steps),
            total=iterations // args.chunk_steps,
            initial=start_it // args.chunk_steps,
            desc=f"{domain} SAC ({backend})",
            unit="chunk",
        )
        for it0 in pbar:
            learner, buffer, env_state, ep_return, ep_length, key, stats, losses = train_chunk(
                learner, buffer, env_state, ep_return, ep_length, key, it0
            )
            stats, losses = np.asarray(stats), np.asarray(losses)
            if not np.isfinite(losses).all() or not np.isfinite(np.asarray(env_state.obs)).all():
                raise SystemExit(
                    f"error: NaN in the SAC learner ({domain}, after {(it0 + args.chunk_steps) * E} steps per agent); lower --learning-rate"
                )
            env_steps, last = (it0 + args.chunk_steps) * E, it0 + args.chunk_steps == iterations
            log = {
                f"{domain}/critic_loss": float(losses[:, 0].mean()),
                f"{domain}/actor_loss": float(losses[:, 1].mean()),
                f"{domain}/alpha": float(losses[:, 2].mean()),
                f"{domain}/env_steps": env_steps,
                f"{domain}/steps_per_second": (env_steps - start_it * E) * A / (time.time() - t_start),
            }
            if stats[:, 2].any():  # training episodes (stochastic policy) that ended in this chunk
                log.update(
                    {
                        f"{domain}/train_episode_return": float(stats[:, 0].sum() / stats[:, 2].sum()),
                        f"{domain}/train_episode_length": float(stats[:, 1].sum() / stats[:, 2].sum()),
                    }
                )
            if last or env_steps // args.eval_interval > (env_steps - args.chunk_steps * E) // args.eval_interval:
                returns, lengths = (
                    np.asarray(x).mean(1)
                    for x in evaluate(learner["actor"], jax.random.fold_in(jax.random.PRNGKey(args.seed + 10_000), env_steps))
                )
                curve.append([env_steps, returns.tolist(), lengths.tolist()])
                log.update(
                    {
                        f"{domain}/eval_return": float(returns[:A].mean()),
                        f"{domain}/eval_length": float(lengths[:A].mean()),
                        f"{domain}/zero_action_return": float(returns[A]),
                        f"{domain}/random_return": float(returns[A + 1]),
                    }
                )
                pbar.set_postfix(
                    eval=f"{returns[:A].mean():.0f}",
                    zero=f"{returns[A]:.0f}",
                    steps=env_steps,
                    sps=f"{log[f'{domain}/steps_per_second']:.0f}",
                )
            wandb.log(log)
            if last or ((it0 - start_it) // args.chunk_steps + 1) % args.checkpoint_every == 0:
                state = jax.tree.leaves((learner, env_state, ep_return, ep_length, key))
                filled = min(it0 + args.chunk_steps, cap)
                info = dict(
                    it=it0 + args.chunk_steps, settings=settings, curve=curve, wall_time_s=time_before + time.time() - t_start
                )
                os.makedirs(os.path.dirname(ckpt_path), exist_ok=True)
                with open(ckpt_path + ".tmp", "wb") as f:  # write then rename: a checkpoint is whole or absent
                    np.savez(
                        f,
                        info=np.array(json.dumps(info)),
                        **{f"leaf_{i}": np.asarray(x) for i, x in enumerate(state)},
                        **{f"buffer_{k}": np.asarray(v[:, :filled]) for k, v in buffer.items()},
                    )
                os.replace(ckpt_path + ".tmp", ckpt_path)
        train_time = time_before + time.time() - t_start

        # the expert: mean deterministic return of the evaluations of the last expert_span of training
        steps_per_agent = iterations * E
        kept_span = [c for c in curve if c[0] >= (1 - args.expert_span) * steps_per_agent] or curve[-1:]
        expert_per_agent = np.mean([c[1][:A] for c in kept_span], 0)
        zero_return, random_ret = float(np.mean([c[1][A] for c in curve])), float(np.mean([c[1][A + 1] for c in curve]))

        # the dataset: each agent's latest complete episodes, oldest first
        total_iters = iterations
        filled = min(total_iters, cap)
        t0 = total_iters - filled  # global time of the oldest buffer row
        order = (np.arange(filled) + t0) % cap  # ring -> time order
        host = {k: np.asarray(v)[:, order] for k, v in buffer.items()}
        columns = {k: [] for k in ("observations", "actions", "rewards", "terminals", "timeouts", "episode_starts")}
        final_obs, ep_returns, ep_lengths, ep_agent = [], [], [], []
        for a in range(A):
            episodes = [(e, s, stop, end) for e in range(E) for (s, stop, end) in split_episodes(host["done"][a, :, e], t0)]
            keep = select_latest(
                [ep[3] for ep in episodes], [ep[2] - ep[1] for ep in episodes], total_iters * E, args.keep_fraction
            )
            for i in sorted(keep, key=lambda i: episodes[i][3]):
                e, s, stop, _ = episodes[i]
                columns["observations"].append(host["obs"][a, s:stop, e])
                columns["actions"].append(host["act"][a, s:stop, e])
                columns["rewards"].append(host["rew"][a, s:stop, e])
                columns["terminals"].append(host["term"][a, s:stop, e] > 0)
                columns["timeouts"].append(host["done"][a, s:stop, e] & ~(host["term"][a, s:stop, e] > 0))
                columns["episode_starts"].append(np.arange(s, stop) == s)
                final_obs.append(host["next_obs"][a, stop - 1, e])
                ep_returns.append(float(host["rew"][a, s:stop, e].sum()))
                ep_lengths.append(stop - s)
                ep_agent.append(a)
        if not ep_returns:
            raise SystemExit(f"error: no complete episode was recorded for {domain}; raise --total-timesteps")
        data = {
            k: np.concatenate(v).astype(np.float32 if k in ("observations", "actions", "rewards") else bool)
            for k, v in columns.items()
        }
        data.update(
            final_observations=np.stack(final_obs).astype(np.float32),
            episode_returns=np.array(ep_returns, np.float32),
            episode_lengths=np.array(ep_lengths, np.int64),
            episode_agents=np.array(ep_agent, np.int16),
        )
        metadata = {
            "domain": domain,
            "obs_names": list(spec.obs_names),
            "act_names": list(spec.act_names),
            "brax_version": brax.__version__,
            "jax_version": jax.__version__,
            "backend": backend,
            "sac": {
                k: getattr(args, k)
                for k in (
                    "learning_rate",
                    "gamma",
                    "tau",
                    "batch_size",
                    "hidden_size",
                    "buffer_size",
                    "updates_per_step",
                    "learning_starts",
                    "num_envs",
                )
            },
            "seeds": [args.seed + i for i in range(A)],
            "steps_per_agent": steps_per_agent,
            "keep_fraction": args.keep_fraction,
            "expert_span": args.expert_span,
            "episode_length": args.episode_length,
            "wall_time_s": round(time_before + time.time() - t_start, 1),
            "train_time_s": round(train_time, 1),
            "command": " ".join(["python"] + sys.argv),
            "created": time.strftime("%Y-%m-%dT%H:%M:%S"),
            "num_transitions": int(len(data["rewards"])),
            "num_episodes": len(ep_returns),
            "num_terminated_episodes": int(data["terminals"].sum()),
            "mean_episode_length": float(np.mean(ep_lengths)),
            # a transition's episode return, averaged over transitions: short episodes do not outweigh long ones
            "dataset_mean_return": float(np.average(ep_returns, weights=ep_lengths)),
            "dataset_mean_episode_return": float(np.mean(ep_returns)),
            "expert_return": float(expert_per_agent.mean()),
            "expert_return_per_agent": expert_per_agent.tolist(),
            "expert_eval_steps": [c[0] for c in kept_span],
            "expert_episode_length": float(np.mean([c[2][:A] for c in kept_span])),
            "zero_action_return": zero_return,
            "random_return": random_ret,
            "num_eval_rollouts": n,
            "learning_curve": curve,
        }
        path = os.path.join(args.output_dir, f"{domain}.npz")
        tmp = path + ".tmp"
        with open(tmp, "wb") as f:  # write then rename: an interrupted run leaves no half-written dataset
            np.savez_compressed(f, metadata=np.array(json.dumps(metadata)), **data)
        os.replace(tmp, path)
        if args.save_model:  # every agent's actor (leading axis: the agent), its architecture and the dataset it made
            import flax

            leaves = flax.traverse_util.flatten_dict(flax.core.unfreeze(learner["actor"]), sep="/")
            info = {
                "domain": domain,
                "backend": backend,
                "hidden_size": args.hidden_size,
                "obs_dim": K,
                "act_dim": L,
                "seeds": metadata["seeds"],
                "expert_return_per_agent": metadata["expert_return_per_agent"],
                "action": "tanh(mean) of the first Dense output",
            }
            with open(os.path.join(args.output_dir, f"{domain}.actors.npz.tmp"), "wb") as f:
                np.savez(f, info=np.array(json.dumps(info)), **{k: np.asarray(v) for k, v in leaves.items()})
            os.replace(
                os.path.join(args.output_dir, f"{domain}.actors.npz.tmp"),
                os.path.join(args.output_dir, f"{domain}.actors.npz"),
            )
        if args.capture_video:  # the best agent's deterministic policy, one episode from a fixed start
            best = int(np.argmax(expert_per_agent))
            single = envs.create(spec.brax_env, episode_length=args.episode_length, auto_reset=False, backend=backend)
            # the step's state typed as reset types it (Brax's step returns some fields weakly typed), so that the second step runs the first one's compile
            reset_one, step_one = (
                jax.jit(single.reset),
                jax.jit(lambda s, a: jax.tree.map(lambda x: x.astype(x.dtype), single.step(s, a))),
            )
            act_one = jax.jit(lambda p, o: jnp.tanh(actor.apply(p, o)[0]))
            # the start key committed to the device, as the actor's parameters are: else the step compiles twice (uncommitted, then committed states)
            start = jax.device_put(jax.random.PRNGKey(args.seed + 20_000), jax.devices()[0])
            params, state, trajectory, ret = jax.tree.map(lambda x: x[best], learner["actor"]), reset_one(start), [], 0.0
            while len(trajectory) < args.episode_length:
                trajectory.append((np.asarray(state.pipeline_state.q), np.asarray(state.pipeline_state.qd)))
                state = step_one(state, act_one(params, state.obs))
                ret += float(state.reward)
                if float(state.done):
                    break
            path, t0 = os.path.join("videos", run_name, f"{domain}_expert.mp4"), time.time()
            frames = render_video(single.sys.mj_model, trajectory, path, fps=1.0 / float(single.dt))
            print(f"-> {path}: agent {best}, return {ret:.0f} over {len(frames)} steps, rendered in {time.time() - t0:.0f} s")
            if args.wandb_mode != "disabled":
                wandb.log({f"videos/{domain}_expert": wandb.Video(path, format="mp4")})
        summary[domain] = {
            k: metadata[k]
            for k in (
                "num_transitions",
                "num_episodes",
                "dataset_mean_return",
                "expert_return",
                "zero_action_return",
                "random_return",
                "wall_time_s",
            )
        }
        wandb.summary.update({f"{domain}/{k}": v for k, v in summary[domain].items()})
        print(f"{domain}: {json.dumps(summary[domain])} -> {path}")
        if not clearly_above(metadata["expert_return"], [zero_return, random_ret]):
            print(
                f"warning: {domain}: the expert return {metadata['expert_return']:.0f} is not clearly above the zero-action ({zero_return:.0f}) "
                f"and random ({random_ret:.0f}) returns; raise --total-timesteps",
                file=sys.stderr,
            )

    with open(os.path.join(run_dir, "summary.json"), "w") as f:
        json.dump(summary, f, indent=2)
    wandb.finish()
