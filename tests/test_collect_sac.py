"""collect_sac.py: the latest-20% selection, episode splitting, a tiny real run, and bad input."""

import json
import os
import signal
import time

import numpy as np
import pytest

from collect_sac import clearly_above, select_latest, split_episodes
from conftest import Started, run_python

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def run_script(*argv, cwd=ROOT, log_compiles=False):
    env = {
        k: v for k, v in os.environ.items() if k != "MUJOCO_GL"
    }  # --capture-video renders through the script's own default (EGL)
    if log_compiles:  # JAX names each program it compiles on stderr
        env["JAX_LOG_COMPILES"] = "1"
    return run_python([os.path.join(ROOT, "collect_sac.py"), *argv], cwd=cwd, env=env, timeout=900)


def test_select_latest_keeps_the_newest_episodes_covering_the_fraction():
    # a synthetic history of 10 episodes of growing length, ending at times 10, 20, ..., 100
    ends = np.arange(10, 101, 10)
    lengths = np.arange(1, 11) * 10  # 10 .. 100 steps, 550 in all
    keep = select_latest(ends, lengths, total_transitions=600, keep_fraction=0.2)  # 120 steps wanted
    assert keep.tolist() == [8, 9]  # 100 steps is not enough, 190 is the first count that reaches 120
    assert lengths[keep].sum() >= 0.2 * 600 and lengths[keep[1:]].sum() < 0.2 * 600
    # the order of the input does not matter, only the end times
    perm = np.random.default_rng(0).permutation(10)
    assert sorted(perm[select_latest(ends[perm], lengths[perm], 600, 0.2)].tolist()) == [8, 9]
    # everything is kept when the fraction asks for more than exists
    assert select_latest(ends, lengths, 600, 1.0).tolist() == list(range(10))


def test_split_episodes():
    dones = np.array([0, 0, 1, 0, 1, 0, 0], bool)
    # history from time 0: both finished episodes are complete, the unfinished tail is dropped
    assert split_episodes(dones, t0=0) == [(0, 3, 2), (3, 5, 4)]
    # history starting later: the first episode began before the buffer, so it is incomplete
    assert split_episodes(dones, t0=100) == [(3, 5, 104)]
    assert split_episodes(np.zeros(5, bool), t0=0) == []


def test_clearly_above():
    # hopper standing still returns about 1000
    assert clearly_above(2100, [1000, 100]) and not clearly_above(1400, [1000, 100])
    assert clearly_above(150, [0, -100]) and not clearly_above(90, [0, -100])  # halfcheetah: 100 above a reference near 0


# a tiny run: 2 chunks of 50 iterations x 8 envs (the first on random actions), evaluated after each (spring: the cheapest Brax backend to trace and compile)
TINY = (
    "--domains hopper --backend spring --num-agents 2 --total-timesteps 800 --num-envs 8 --learning-starts 400 "
    "--episode-length 50 --chunk-steps 50 --num-eval-envs 4 --buffer-size 4000 --eval-interval 400 --wandb-mode "
    "disabled"
).split()


@pytest.fixture(scope="module")
def tiny_dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("sac")
    proc = run_script(*TINY, "--output-dir", str(out), "--save-model", "--capture-video", cwd=str(out), log_compiles=True)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return out, proc


@pytest.mark.slow
def test_the_expert_is_kept_and_rendered(tiny_dataset):
    """--save-model keeps each agent's actor beside the dataset; --capture-video renders the best agent's deterministic episode."""
    import imageio

    out, proc = tiny_dataset
    with np.load(out / "hopper.actors.npz") as f:
        info = json.loads(str(f["info"]))
        kernels = {k: f[k].shape for k in f.files if k.endswith("kernel")}
    assert info["obs_dim"] == 11 and info["act_dim"] == 3 and len(info["seeds"]) == 2
    # 2 agents: two hidden layers, mean, log std
    assert sorted(kernels.values()) == sorted([(2, 11, 256), (2, 256, 256), (2, 256, 3), (2, 256, 3)])
    (video,) = (out / "videos").glob("*/hopper_expert.mp4")
    frames = imageio.mimread(str(video))
    assert 0 < len(frames) <= 50 and frames[0].shape == (240, 320, 3) and f"{len(frames)} steps" in proc.stdout
    # each program compiled once: training, evaluation, and the video's reset, actor and step (placed and typed as their inputs
    # come back from the step, which compiled twice before)
    compiled = [
        name
        for name in ("train_chunk", "evaluate", "reset", "<lambda>")
        for _ in range(proc.stderr.count(f"Compiling jit({name}) "))
    ]
    assert compiled == ["train_chunk", "evaluate", "reset", "<lambda>", "<lambda>"], compiled


@pytest.mark.slow
def test_tiny_run_writes_a_valid_dataset(tiny_dataset):
    out, _ = tiny_dataset
    d = np.load(out / "hopper.npz")
    meta = json.loads(str(d["metadata"]))
    for key in (
        "brax_version",
        "backend",
        "sac",
        "seeds",
        "steps_per_agent",
        "wall_time_s",
        "command",
        "obs_names",
        "act_names",
        "expert_return",
        "random_return",
        "zero_action_return",
        "learning_curve",
        "num_transitions",
        "num_episodes",
        "dataset_mean_return",
    ):
        assert key in meta, key
    assert meta["seeds"] == [1, 2] and meta["steps_per_agent"] == 800 and meta["backend"] == "spring"
    assert len(meta["obs_names"]) == 11 and len(meta["act_names"]) == 3
    n = len(d["rewards"])
    assert n == meta["num_transitions"] and d["observations"].shape == (n, 11) and d["actions"].shape == (n, 3)
    for k in ("observations", "actions", "rewards", "final_observations", "episode_returns"):
        assert np.isfinite(d[k]).all(), k
    assert np.abs(d["actions"]).max() <= 1.0
    # episode boundaries: every episode starts once and ends once, by termination or by the time limit
    starts = np.flatnonzero(d["episode_starts"])
    ends = np.flatnonzero(d["terminals"] | d["timeouts"])
    assert starts[0] == 0 and len(starts) == len(ends) == meta["num_episodes"] == len(d["episode_lengths"])
    np.testing.assert_array_equal(ends + 1, np.append(starts[1:], n))
    np.testing.assert_array_equal(np.diff(np.append(starts, n)), d["episode_lengths"])
    assert not (d["terminals"] & d["timeouts"]).any() and (d["episode_lengths"] <= 50).all()
    assert (d["episode_lengths"][d["timeouts"][ends]] == 50).all()  # a timeout is the 50-step time limit
    np.testing.assert_allclose(np.add.reduceat(d["rewards"], starts), d["episode_returns"], rtol=1e-5)
    # each agent keeps at least keep_fraction of its 800 transitions
    for a in (0, 1):
        assert d["episode_lengths"][d["episode_agents"] == a].sum() >= 0.2 * 800
    # every episode starts from its own fresh reset (a reset drawn once per chunk repeats start states)
    assert len(np.unique(d["observations"][starts], axis=0)) == len(starts)
    # the learning curve: a deterministic evaluation every 400 steps, agents then the two references
    assert [c[0] for c in meta["learning_curve"]] == [400, 800]
    assert all(len(c[1]) == len(c[2]) == 4 for c in meta["learning_curve"])
    assert meta["expert_eval_steps"] == [800]  # the evaluations within the kept data's span (the last 20%)
    np.testing.assert_allclose(meta["expert_return"], np.mean(meta["learning_curve"][-1][1][:2]), rtol=1e-6)
    np.testing.assert_allclose(meta["zero_action_return"], np.mean([c[1][2] for c in meta["learning_curve"]]), rtol=1e-6)
    np.testing.assert_allclose(
        meta["dataset_mean_return"], np.average(d["episode_returns"], weights=d["episode_lengths"]), rtol=1e-5
    )
    with np.load(out / "checkpoints" / "hopper.npz") as f:  # kept, at the last step: a larger --total-timesteps would train on
        assert json.loads(str(f["info"]))["it"] * 8 == 800


@pytest.mark.slow
def test_interrupted_collection_resumes_where_it_stopped(tiny_dataset, tmp_path):
    """Kill a run right after its first checkpoint; the same command continues it to the uninterrupted run's very result."""
    reference, _ = tiny_dataset
    argv = [os.path.join(ROOT, "collect_sac.py"), *TINY, "--output-dir", str(tmp_path), "--checkpoint-every", "1"]
    ckpt = tmp_path / "checkpoints" / "hopper.npz"
    proc = Started(argv, cwd=tmp_path, env=dict(os.environ))
    deadline = time.time() + 600
    while not ckpt.exists() and proc.poll() is None and time.time() < deadline:
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    killed = proc.wait()
    assert killed.returncode == -signal.SIGKILL and ckpt.exists(), killed.stderr[-3000:]
    assert not (tmp_path / "hopper.npz").exists()
    with np.load(ckpt) as f:
        info = json.loads(str(f["info"]))
    # stopped after a chunk, before the end
    assert 50 <= info["it"] < 100 and all(c[0] <= info["it"] * 8 for c in info["curve"])
    # resuming with other settings is refused in one line
    other = run_python([*argv[:-2], "--num-envs", "4"], cwd=tmp_path, env=dict(os.environ))
    assert (
        other.returncode != 0
        and "was written with other settings (--num-envs 8)" in other.stderr
        and "Traceback" not in other.stderr
    )
    done = run_python(argv, cwd=tmp_path, env=dict(os.environ), timeout=900)
    assert done.returncode == 0 and f"resuming from {ckpt} at {info['it'] * 8:,} steps" in done.stdout, done.stderr[-3000:]
    a, b = np.load(reference / "hopper.npz"), np.load(tmp_path / "hopper.npz")
    meta_a, meta_b = json.loads(str(a["metadata"])), json.loads(str(b["metadata"]))
    # continued, not restarted
    assert meta_b["steps_per_agent"] == 800 and meta_b["learning_curve"] == meta_a["learning_curve"]
    for k in a.files:
        if k != "metadata":
            np.testing.assert_array_equal(a[k], b[k], err_msg=k)


@pytest.mark.slow
def test_existing_output_is_refused(tiny_dataset):
    out, _ = tiny_dataset
    before = (out / "hopper.npz").read_bytes()
    proc = run_script("--domains", "hopper", "--output-dir", str(out), "--wandb-mode", "disabled", cwd=str(out))
    assert proc.returncode != 0 and "exists; pass --overwrite" in proc.stderr
    assert (out / "hopper.npz").read_bytes() == before
    assert not list(out.glob("*.tmp"))


@pytest.mark.slow
@pytest.mark.parametrize(
    "argv, message",
    [
        (["--domains", "humanoid"], "unknown domain"),
        (["--total-timesteps", "0"], "--total-timesteps must be positive"),
        (["--num-envs", "-2"], "--num-envs must be positive"),
        (["--keep-fraction", "1.5"], "--keep-fraction must be in (0, 1]"),
        (["--backend", "pbd"], "unknown --backend"),
    ],
)
def test_bad_input_is_one_line_and_non_zero(tmp_path, argv, message):
    proc = run_script(*argv, "--output-dir", str(tmp_path), "--wandb-mode", "disabled", cwd=str(tmp_path))
    assert proc.returncode != 0
    assert message in proc.stderr and "Traceback" not in proc.stderr
    assert not list(tmp_path.glob("*.npz"))
