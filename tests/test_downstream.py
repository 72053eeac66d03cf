"""downstream_bc.py / downstream_td3bc.py: sensor failure, gravity, scores, rollout windows, fine-tuning modes."""

import os

import numpy as np
import pytest
import torch
import torch.nn as nn

import common
import downstream_bc as D
from conftest import ROOT, run_script


def test_sensor_mask_zeroes_exactly_the_chosen_coordinate():
    keep = D.sensor_mask(np.array([-1, 0, 3, 10]), 11)
    assert keep.shape == (4, 11)
    assert keep[0].eq(1).all()
    for row, i in ((1, 0), (2, 3), (3, 10)):
        assert keep[row, i] == 0 and keep[row].sum() == 10


def test_normalised_score():
    assert D.normalised_score(np.array(-20.0), -20.0, 300.0) == 0.0
    assert D.normalised_score(np.array(300.0), -20.0, 300.0) == 1.0
    assert D.normalised_score(np.array(140.0), -20.0, 300.0) == pytest.approx(0.5)


def test_evaluation_settings():
    s = D.evaluation_settings(D.Args(checkpoint="x"))
    assert len(s) == 16 and [t for t, *_ in s].count("sensor_failure") == 11
    assert [g for t, _, g, _ in s if t == "dynamics_change"] == [0.1, 0.25, 4.0, 10.0]
    assert sorted(i for t, _, _, i in s if t == "sensor_failure") == list(range(11))


@pytest.fixture(scope="module")
def hopper_env():
    # envs 0 and 2 at gravity x1, env 1 at x4, one compiled reset / step for the module
    return D.make_eval_env(common.DOMAINS["hopper"], "spring", [1.0, 4.0, 1.0], 30)


@pytest.mark.slow
def test_gravity_changes_the_trajectory_under_the_same_actions(hopper_env):
    import jax
    import jax.numpy as jnp

    reset, step = hopper_env
    state = reset(jnp.stack([jax.random.PRNGKey(0)] * 3))  # the same start for the three envs
    actions = jax.random.uniform(jax.random.PRNGKey(1), (20, 1, 3), minval=-1, maxval=1)
    for a in actions:
        state = step(state, jnp.repeat(a, 3, 0))
    obs = np.asarray(state.obs)
    assert obs.shape == (3, common.DOMAINS["hopper"].obs_dim)
    # the same gravity: the same dynamics; each env its own gravity
    np.testing.assert_allclose(obs[0], obs[2], atol=1e-5)
    assert np.abs(obs[1] - obs[0]).max() > 1e-2


@pytest.mark.slow
def test_the_time_limit_runs_in_the_evaluation_env(hopper_env):
    import jax
    import jax.numpy as jnp

    reset, step = hopper_env  # episode_length 30
    state = reset(jax.random.split(jax.random.PRNGKey(0), 3))
    for t in range(30):
        assert float(state.info["truncation"].max()) == 0.0, t
        state = step(state, jnp.zeros((3, 3)))
    alive = np.asarray(state.info["steps"]) == 30  # envs that did not fall: ended by the time limit
    assert (
        alive.any() and (np.asarray(state.info["truncation"])[alive] == 1).all() and (np.asarray(state.done)[alive] == 1).all()
    )


@pytest.mark.slow
def test_the_step_compiles_once_however_its_inputs_were_made(hopper_env, caplog):
    """A fresh jnp action (uncommitted to a device), a DLPack one from torch (committed: what rollout passes) and the states either
    made run the one compiled step; unplaced, they compiled it three times (about 45 s each here)."""
    import logging

    import jax
    import jax.numpy as jnp

    reset, step = hopper_env
    state = step(reset(jax.random.split(jax.random.PRNGKey(0), 3)), jnp.zeros((3, 3)))  # compiled here if no test before did
    with jax.log_compiles(True), caplog.at_level(logging.WARNING):
        state = step(state, jax.dlpack.from_dlpack(torch.zeros(3, 3)))
        state = step(
            step(reset(jnp.stack([jax.random.PRNGKey(1)] * 3)), jax.dlpack.from_dlpack(torch.zeros(3, 3))), jnp.ones((3, 3))
        )
    assert not [
        r.getMessage()[:80]
        for r in caplog.records
        if "Compiling jit(<lambda>)" in r.getMessage() or "Compiling jit(reset)" in r.getMessage()
    ]


class Recorder(nn.Module):
    """A policy that plays fixed pseudo-random actions and keeps every window it is shown, with the envs they are of
    (`envs`: set by the test's `windows`, which sees the history rows the rollout windows)."""

    def __init__(self, n_envs, horizon):
        super().__init__()
        self.actions = torch.rand(horizon, n_envs, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
        self.seen, self.t, self.envs = [], 0, None

    def forward(self, window=None, obs=None):
        self.seen.append(({k: v.clone() for k, v in window.items()}, self.envs.clone()))
        self.t += 1
        return self.actions[self.t - 1][self.envs]


@pytest.mark.slow
def test_the_policy_runs_on_the_live_envs_only_and_scores_as_if_on_all(hopper_env):
    import jax

    reset, step = hopper_env
    spec, tok, E, H = common.DOMAINS["hopper"], common.Tokenizer(), 3, 30
    keep, rows = torch.ones(E, spec.obs_dim), []

    def policy(obs=None):  # row-wise (elementwise), so its action for an env is the same in a batch of any size: falls soon
        rows.append(len(obs))
        return torch.tanh(8.0 * obs[:, 1:4] + 1.0)

    returns, _ = D.rollout(policy, (reset, step, H, spec), keep, 3, tok, None, "cpu")
    state, total, alive, live = reset(jax.random.split(jax.random.PRNGKey(3), E)), np.zeros(E), np.ones(E), []
    for t in range(H):  # the reference: the policy on every env, each env's reward summed while it lives
        live.append(int(alive.sum()))
        state = step(state, jax.numpy.asarray(policy(obs=torch.from_numpy(np.asarray(state.obs))).numpy()))
        total += alive * np.asarray(state.reward)
        alive *= 1.0 - np.asarray(state.done)
        if not alive.any():
            break
    assert rows[: len(live)] == live and min(live) < E  # an env ended on the way, and the policy then saw the others only
    np.testing.assert_allclose(returns.numpy(), total, rtol=1e-6)  # summed in float32 there, float64 here


@pytest.mark.slow
def test_rollout_windows_match_the_training_windows(hopper_env):
    import jax

    reset, step = hopper_env
    spec, tok = common.DOMAINS["hopper"], common.Tokenizer()
    H = 30
    keep = D.sensor_mask(np.array([-1, 2, -1]), spec.obs_dim)
    policy = Recorder(3, H)

    def windows(tokens, first, ends):
        policy.envs = ends // H
        return common.cut_windows(tokens, first, ends, "hopper", tok, 128)

    D.rollout(policy, (reset, step, H, spec), keep, 5, tok, windows, "cpu")
    # replay the same actions from the same start, and window the trajectory as a dataset
    state = reset(jax.random.split(jax.random.PRNGKey(5), 3))
    obs = []
    for t in range(len(policy.seen)):
        obs.append(np.asarray(state.obs) * keep.numpy())
        state = step(state, jax.numpy.asarray(policy.actions[t].numpy()))
    obs = np.stack(obs, 1)  # (E, T, K)
    T = len(policy.seen)
    for e in range(3):
        steps = common.step_tokens(tok, obs[e], policy.actions[:T, e].numpy())
        ref = common.cut_windows(steps, np.zeros(T, int), np.arange(T), "hopper", tok, 128)
        for t in range(T):
            seen, envs = policy.seen[t]
            if e in envs.tolist():  # while env e lives
                for k in ("tokens", "components", "kinds", "valid", "length"):
                    assert torch.equal(seen[k][envs.tolist().index(e)], ref[k][t]), (e, t, k)
    last, envs = policy.seen[-1]
    assert envs.tolist()[:2] == [0, 1]  # envs 0 and 1 live to the end: the checks below read them
    n = int(last["length"][1])
    assert last["tokens"][1, n - spec.obs_dim + 2] == tok.encode(np.zeros(1))[0]  # env 1's sensor 2 reads 0 in s_t
    assert last["tokens"][0, n - spec.obs_dim + 2] != tok.encode(np.zeros(1))[0]


@pytest.mark.slow
def test_a_failed_sensor_reads_its_value_at_every_step(hopper_env):
    """--sensor-value: exactly the failed coordinate reads the value, at every step: in the MLP's input (zero, mean) and in every
    state of the transformer's window (mask)."""
    reset, step = hopper_env
    spec, tok, H = common.DOMAINS["hopper"], common.Tokenizer(), 30
    keep = D.sensor_mask(np.array([-1, 2, -1]), spec.obs_dim)  # env 1's sensor 2 fails
    mean = torch.linspace(0.5, 1.5, spec.obs_dim)
    seen = {}
    for value, fill in (("zero", 0.0), ("mean", mean)):
        obs_seen = []

        def policy(obs=None):  # plays the same actions whatever it reads: the trajectories agree between the two runs
            obs_seen.append(obs.clone())
            return torch.zeros(len(obs), 3) + 0.1

        D.rollout(policy, (reset, step, H, spec), keep, 7, tok, None, "cpu", fill=fill)
        seen[value] = torch.stack([o[:2] for o in obs_seen if len(o) == 3])  # (T, 2 envs, K) while all three live
    for t in range(len(seen["zero"])):
        assert seen["zero"][t, 1, 2] == 0.0 and seen["mean"][t, 1, 2] == mean[2]  # the failed coordinate, at every step
        others = [k for k in range(spec.obs_dim) if k != 2]
        assert torch.equal(seen["zero"][t, 1, others], seen["mean"][t, 1, others]) and torch.equal(
            seen["zero"][t, 0], seen["mean"][t, 0]
        )
    assert seen["zero"][:, 0, 2].abs().sum() > 0  # env 0's sensor 2 still reads the world
    policy = Recorder(3, H)

    def windows(tokens, first, ends):
        policy.envs = ends // H
        return common.cut_windows(tokens, first, ends, "hopper", tok, 128)

    D.rollout(policy, (reset, step, H, spec), keep, 5, tok, windows, "cpu", mask=True)
    last, envs = policy.seen[-1]
    for row, env in enumerate(envs.tolist()):
        states = last["kinds"][row] == common.KIND_STATE
        failed = states & (last["components"][row] == 3)  # sensor 2: component 3
        assert failed.sum() >= 2  # several steps in the window
        assert (last["tokens"][row][failed] == tok.mask_token).all() == (env == 1)
        assert not (last["tokens"][row][states & ~failed] == tok.mask_token).any()  # no other coordinate is masked


@pytest.mark.slow
def test_cached_representations_match_the_training_windows(tiny_checkpoint, synthetic_data):
    """Probing caches T(s) of every dataset step: row t must be the representation of the window ending at t."""
    ckpt = torch.load(tiny_checkpoint, weights_only=False)
    encoder = common.model_from_checkpoint(ckpt).eval()
    spec, tok = common.DOMAINS["hopper"], common.Tokenizer(**ckpt["tokenizer"])
    with np.load(synthetic_data / "hopper.npz") as f:
        obs, act, starts = f["observations"], f["actions"], f["episode_starts"]
    tokens = torch.from_numpy(common.step_tokens(tok, obs, act))
    first = torch.from_numpy(np.flatnonzero(starts)[np.cumsum(starts) - 1])
    policy = D.Policy(encoder, spec, obs.mean(0), obs.std(0) + 1e-3, causal=False)

    def windows(ends):
        return common.cut_windows(tokens, first, ends, "hopper", tok, ckpt["model_config"]["context_len"])

    features = D.dataset_representations(policy, windows, len(obs), "cpu", batch_size=7)  # batches that cut episodes
    assert features.shape == (len(obs), encoder.cfg.n_embd)
    ends = torch.tensor([0, 1, 6, 59, 60, 61, 200, len(obs) - 1])
    with torch.no_grad():
        direct = policy.representation(windows(ends))
        assert torch.allclose(features[ends], direct, atol=1e-5)
        assert torch.allclose(policy(features=features[ends]), policy(window=windows(ends)), atol=1e-5)


@pytest.mark.slow
@pytest.mark.parametrize(
    "argv, message",
    [
        (["--checkpoint", "missing.pt"], "not found"),
        (["--checkpoint", "CKPT", "--domain", "walker2d"], "not in the checkpoint"),
        (["--checkpoint", "CKPT", "--num-steps", "0"], "must be positive"),
        (["--baseline", "none"], "--checkpoint is needed"),
        (["--baseline", "mlp", "--sensor-value", "mask"], "--sensor-value mask needs a component-level checkpoint"),
        (["--baseline", "mlp", "--past-actions", "mask"], "--past-actions mask needs a transformer"),
        (["--baseline", "mlp", "--window-actions", "mean"], "--window-actions needs a transformer policy"),
        (["--checkpoint", "CKPT", "--sensor-value", "nan"], "unknown --sensor-value"),
    ],
)
def test_bad_input(argv, message, tiny_checkpoint, synthetic_data, tmp_path):
    argv = [str(tiny_checkpoint) if a == "CKPT" else a for a in argv]
    proc = run_script("downstream_bc.py", "--data-dir", str(synthetic_data), "--wandb-mode", "disabled", *argv, cwd=tmp_path)
    assert proc.returncode != 0 and message in proc.stderr, proc.stderr[-2000:]
    assert "Traceback" not in proc.stderr


@pytest.mark.slow
def test_the_camera_films_one_distinct_frame_per_step_of_the_first_env(hopper_env):
    """A real render (MuJoCo on EGL): one 240 x 320 RGB frame per step env 0 lives, the hopper moving between them."""
    reset, step = hopper_env
    policy = Recorder(3, 30)
    keep = D.sensor_mask(np.array([-1, -1, -1]), 11)
    spec, tok = common.DOMAINS["hopper"], common.Tokenizer()

    def windows(history, first, ends):
        policy.envs = ends // 30  # the envs the windows are of
        return common.cut_windows(history, first, ends, "hopper", tok, 128)

    camera, fps = D.make_camera(spec, "spring")
    total, frames = D.rollout(policy, (reset, step, 30, spec), keep, 5, tok, windows, "cpu", camera=camera)
    lived = sum(0 in envs.tolist() for _, envs in policy.seen)  # the steps env 0 was alive for
    assert len(frames) == lived > 0 and fps > 0
    assert all(f.shape == (240, 320, 3) and f.dtype == np.uint8 for f in frames)
    assert len({f.tobytes() for f in frames}) > len(frames) // 2  # the picture changes as the hopper moves
    policy = Recorder(3, 30)
    assert D.rollout(policy, (reset, step, 30, spec), keep, 5, tok, windows, "cpu")[1] == []  # no camera, no frames


@pytest.mark.slow
@pytest.mark.parametrize("name", ["downstream_bc", "downstream_td3bc"])
def test_jax_is_told_not_to_preallocate_and_where_to_cache_before_it_is_imported(name):
    """torch and JAX share one GPU in these scripts: the variable is set by the time the script's module is loaded, before jax is, unless set;
    so is JAX's persistent compilation cache (~/.cache/pasta/jax)."""
    import subprocess
    import sys

    check = (
        f"import os, sys; sys.path.insert(0, {ROOT!r}); import {name}; assert 'jax' not in sys.modules; "
        "print(os.environ['XLA_PYTHON_CLIENT_PREALLOCATE'], os.environ['JAX_COMPILATION_CACHE_DIR'])"
    )
    env = {k: v for k, v in os.environ.items() if k not in ("XLA_PYTHON_CLIENT_PREALLOCATE", "JAX_COMPILATION_CACHE_DIR")} | {
        "HOME": "/home/u"
    }
    assert (
        subprocess.run([sys.executable, "-c", check], env=env, capture_output=True, text=True).stdout.strip()
        == "false /home/u/.cache/pasta/jax"
    )
    user = subprocess.run(
        [sys.executable, "-c", check],
        env=env | {"XLA_PYTHON_CLIENT_PREALLOCATE": "true", "JAX_COMPILATION_CACHE_DIR": "/c"},
        capture_output=True,
        text=True,
    )
    assert user.stdout.strip() == "true /c", user.stderr[-2000:]  # the compilation cache too: set by then, unless set
