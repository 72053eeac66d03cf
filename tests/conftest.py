"""Shared fixtures: small synthetic datasets in collect_sac.py's format, written by the tests."""

import contextlib
import json
import os
import select
import shutil
import signal
import subprocess
import sys
import tempfile
import threading

import numpy as np
import pytest
import torch

os.environ.setdefault("MUJOCO_GL", "egl")  # headless rendering (--capture-video): MuJoCo reads it when first imported
# JAX's persistent compilation cache, one per test session: every script the tests start compiles the same Brax steps, and a
# subprocess that finds them compiled skips the 10-40 s of XLA (the same executables, so the same numbers). Set before jax is imported.
# The controller sets it before it starts the xdist workers, which inherit it: one cache for every worker and test. Every downstream
# test evaluates in the same batch (16 settings x 2 envs, 20 steps: FAST below), so the session compiles that program once.
if "JAX_COMPILATION_CACHE_DIR" not in os.environ:
    os.environ["JAX_COMPILATION_CACHE_DIR"] = _JAX_CACHE = tempfile.mkdtemp(prefix="pasta-tests-jax-cache-")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
# The tests' programs run a few steps each, so XLA's backend optimisation costs more in compiling than it saves in running (collect_sac's
# tiny run: 101 s of CPU at level 0 against 179 s at the default, cold cache); the same level for every test, so runs still compare exactly.
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()

import common

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


# The files by their time on a clean clone (`--durations=0`, summed per file), slowest first. xdist hands each worker the next file in
# collection order (pytest.ini: --dist loadfile --no-loadscope-reorder), so the long files start first and the short ones fill in at the
# end, instead of a long file starting last while the other worker idles. One exception: test_collect_sac.py second, so that the two
# workers start on different compiles; test_downstream_bc.py then finds the evaluation test_downstream_resume.py compiled in the cache
# (started together, both compiled it: 2 x 30 s).
SLOWEST_FIRST = (
    "test_downstream_resume.py test_collect_sac.py test_downstream_bc.py test_pretrain.py test_study.py "
    "test_downstream.py test_notebook.py test_variant.py test_zeroshot.py test_report.py test_report_checks.py test_modality.py test_export_minari.py "
    "test_masks.py test_common.py test_forkserver.py"
).split()


def pytest_collection_modifyitems(items):
    rank = {name: i for i, name in enumerate(SLOWEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, -1))  # stable: a file's tests keep their order; a new file goes first


def pytest_unconfigure(config):
    if "_JAX_CACHE" in globals():
        shutil.rmtree(_JAX_CACHE, ignore_errors=True)


def write_synthetic_dataset(folder, domain, episodes=6, length=60, seed=0):
    """Smooth trajectories with real structure: obs follow a damped linear system driven by the actions."""
    spec = common.DOMAINS[domain]
    rng = np.random.default_rng(seed + spec.index)
    mix = rng.normal(scale=0.3, size=(spec.act_dim, spec.obs_dim))
    obs, act, starts, final = [], [], [], []
    for _ in range(episodes):
        s = rng.normal(size=spec.obs_dim)
        for t in range(length):
            a = np.tanh(0.5 * s[: spec.act_dim] + 0.1 * rng.normal(size=spec.act_dim))
            obs.append(s), act.append(a), starts.append(t == 0)
            s = 0.9 * s + a @ mix + 0.05 * rng.normal(size=spec.obs_dim)
        final.append(s)
    n = episodes * length
    ends = np.zeros(n, bool)
    ends[length - 1 :: length] = True
    meta = {
        "domain": domain,
        "expert_return": 100.0,
        "random_return": 0.0,
        "obs_names": list(spec.obs_names),
        "act_names": list(spec.act_names),
        "num_transitions": n,
        "num_episodes": episodes,
        "dataset_mean_return": float(length),
        "seeds": [1],
        "steps_per_agent": n,
        "backend": "spring",
        "wall_time_s": 60.0,
        "zero_action_return": 20.0,
        "learning_curve": [[n // 2, [10.0, 20.0, 0.0], [5.0, 60.0, 3.0]], [n, [90.0, 20.0, 0.0], [60.0, 60.0, 3.0]]],
    }
    np.savez(
        os.path.join(folder, f"{domain}.npz"),
        metadata=np.array(json.dumps(meta)),
        observations=np.array(obs, np.float32),
        actions=np.array(act, np.float32),
        rewards=np.ones(n, np.float32),
        terminals=np.zeros(n, bool),
        timeouts=ends,
        episode_starts=np.array(starts),
        final_observations=np.array(final, np.float32),
        episode_returns=np.full(episodes, float(length), np.float32),
        episode_lengths=np.full(episodes, length),
        episode_agents=np.zeros(episodes, np.int16),
    )


@pytest.fixture(scope="session")
def synthetic_data(tmp_path_factory):
    folder = tmp_path_factory.mktemp("data")
    for domain in common.DOMAINS:
        write_synthetic_dataset(str(folder), domain)
    return folder


_FORK_SERVER = None


def fork_server():
    """This test process's tests/forkserver.py, started when first needed. Its pipes are unbuffered bytes, so that select() sees every
    answer it has written and none is read ahead (Started.poll)."""
    global _FORK_SERVER
    if _FORK_SERVER is None or _FORK_SERVER.poll() is not None:
        server_env = {
            k: v for k, v in os.environ.items() if k != "OMP_NUM_THREADS"
        }  # each script's torch threads are set after the fork
        _FORK_SERVER = subprocess.Popen(
            [sys.executable, os.path.join(ROOT, "tests", "forkserver.py")],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            bufsize=0,
            env=server_env,
        )
        assert json.loads(_FORK_SERVER.stdout.readline()) == {"ready": True}
    return _FORK_SERVER


class Started:
    """`python *argv` started and not waited for, as subprocess.Popen starts it: `pid`, `poll()`, `send_signal(sig)`, then `wait(timeout)`,
    which returns what subprocess.run(capture_output=True, text=True) would, or kills the script and raises subprocess.TimeoutExpired past
    `timeout` seconds. Started by tests/forkserver.py, which has torch, JAX and Brax imported already: a fresh interpreter spends 5-8 s of
    CPU on that in each of the suite's hundred scripts. The script is still a process of its own. PASTA_TESTS_FORK=0: a fresh
    interpreter each time. One at a time per test process: the fork server answers for one script before it starts the next."""

    def __init__(self, argv, cwd, env):
        self.args, self.returncode, self._popen = [sys.executable, *[str(a) for a in argv]], None, None
        self._out = tempfile.mkdtemp(prefix="pasta-run-")
        self._files = [os.path.join(self._out, name) for name in ("stdout", "stderr")]
        for name in self._files:  # there even if the script is killed before it opens them
            open(name, "w").close()
        if os.environ.get("PASTA_TESTS_FORK", "1") == "0":
            with open(self._files[0], "w") as out, open(self._files[1], "w") as err:
                self._popen = subprocess.Popen(
                    self.args, cwd=str(cwd), env=env, stdin=subprocess.DEVNULL, stdout=out, stderr=err
                )
            self.pid = self._popen.pid
            return
        request = {"argv": self.args[1:], "cwd": str(cwd), "env": env, "stdout": self._files[0], "stderr": self._files[1]}
        line, server = (json.dumps(request) + "\n").encode(), fork_server()
        while line:  # an unbuffered pipe may take a long request in parts
            line = line[server.stdin.write(line) :]
        self.pid = json.loads(_FORK_SERVER.stdout.readline())["pid"]

    def poll(self):
        if self.returncode is None:
            if self._popen is not None:
                self.returncode = self._popen.poll()
            elif select.select([_FORK_SERVER.stdout], [], [], 0)[0]:  # the server has answered: the script has ended
                self.returncode = json.loads(_FORK_SERVER.stdout.readline())["returncode"]
        return self.returncode

    def send_signal(self, sig):
        if self.poll() is None:
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, sig)

    def wait(self, timeout=600):
        timed_out = threading.Event()

        def kill():  # (not send_signal: its poll would read the answer that this thread waits for)
            timed_out.set()
            with contextlib.suppress(ProcessLookupError):
                os.kill(self.pid, signal.SIGKILL)

        timer = threading.Timer(timeout, kill)
        timer.start()
        if self._popen is not None:
            self.returncode = self._popen.wait()
        elif self.returncode is None:
            self.returncode = json.loads(_FORK_SERVER.stdout.readline())["returncode"]
        timer.cancel()
        stdout, stderr = (open(name, errors="replace").read() for name in self._files)
        shutil.rmtree(self._out, ignore_errors=True)
        if timed_out.is_set():
            raise subprocess.TimeoutExpired(self.args, timeout, stdout, stderr)
        return subprocess.CompletedProcess(self.args, self.returncode, stdout, stderr)


def run_python(argv, cwd, env, timeout=600):
    """`python *argv`, waited for: what subprocess.run(capture_output=True, text=True, timeout=timeout) returns (see Started)."""
    return Started(argv, cwd, env).wait(timeout)


def start_script(script, *argv, cwd, env=None):
    """One of the repository's scripts started (Started), wandb off, one torch thread; env={"NAME": None}: the script runs without NAME."""
    full_env = {
        k: v for k, v in dict(os.environ, WANDB_MODE="disabled", OMP_NUM_THREADS="1", **(env or {})).items() if v is not None
    }
    return Started([os.path.join(ROOT, script), *argv], cwd=cwd, env=full_env)


def run_script(script, *argv, cwd, env=None, timeout=600):
    """start_script, waited for: a subprocess.CompletedProcess with the script's stdout and stderr."""
    return start_script(script, *argv, cwd=cwd, env=env).wait(timeout)


# ------------------------------------------------------------------------------------ downstream runs

TINY_PRETRAIN = (
    "--n-layer 2 --n-head 2 --n-embd 32 --batch-size 16 --eval-interval 5 --eval-batches 2 --wandb-mode disabled"
).split()
# the downstream tests' budget: every one of them evaluates the 16 settings x 2 envs for 20 steps, one compiled Brax program
FAST = (
    "--num-steps 6 --batch-size 8 --seeds 2 --num-eval-envs 2 --episode-length 20 --val-interval 3 --save-model "
    "--wandb-mode disabled"
).split()


@pytest.fixture(scope="session")
def tiny_checkpoint(synthetic_data, tmp_path_factory):
    """A tiny C-BERT pre-trained on hopper and ant (synthetic data), once per worker, for the downstream tests."""
    out = tmp_path_factory.mktemp("pre")
    proc = run_script(
        "pasta_cbert.py",
        "--domains",
        "hopper,ant",
        "--data-dir",
        str(synthetic_data),
        *TINY_PRETRAIN,
        "--epochs",
        "0.3",
        cwd=out,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (out / "runs").iterdir()
    return run_dir / "checkpoint.pt"


def run_downstream(script, tmp_path, synthetic_data, *argv):
    proc = run_script(
        script, "--domain", "hopper", "--data-dir", str(synthetic_data), *FAST, *argv, cwd=tmp_path, env={"MUJOCO_GL": None}
    )  # --capture-video renders through the script's own default (EGL)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = [d for d in (tmp_path / "runs").iterdir() if "downstream" in d.name]
    return run_dir, json.load(open(run_dir / "scores.json"))


def check_scores(out, seeds=(1, 2)):
    assert {(s["task"], s["seed"]) for s in out["scores"]} == {
        (t, s) for t in ("standard", "sensor_failure", "dynamics_change") for s in seeds
    }
    assert len(out["scores"]) == 16 * len(seeds) and all(np.isfinite(s["score"]) for s in out["scores"])
    # the held-out (open-loop) action error beside each closed-loop score, and its curve
    assert all(
        np.isfinite(s["held_out_mse"]) and s["held_out_mse"] == out["held_out_curves"][str(s["seed"])][-1][2]
        for s in out["scores"]
    )
    steps = out["args"]["num_steps"]
    assert all(
        [c[0] for c in curve]
        == sorted(set(range(out["args"]["val_interval"], steps + 1, out["args"]["val_interval"])) | {steps})
        for curve in out["held_out_curves"].values()
    )
    # each task's mean over its variants and seeds
    for task, mean in out["summary"].items():
        assert mean == pytest.approx(np.mean([s["score"] for s in out["scores"] if s["task"] == task]))
    assert list(out["summary"]) == ["standard", "sensor_failure", "dynamics_change"]


def check_finetuned(run_dir, out, checkpoint):
    """What each fine-tuning mode changed in the pre-trained encoder (policy_seed1.pt against the checkpoint), and whether the held-out
    error with the policy's own past actions differs from the dataset's (it does unless --past-actions mask)."""
    finetune = out["args"]["finetune"]
    before = torch.load(checkpoint, weights_only=False)["model"]
    after = {k[len("encoder.") :]: v for k, v in torch.load(run_dir / "policy_seed1.pt").items() if k.startswith("encoder.")}
    changed = {k for k in before if not torch.equal(before[k], after[k])}
    own = {int(k): v for k, v in out["held_out_mse_own_actions"].items()}
    for seed, curve in out["held_out_curves"].items():
        if out["args"]["past_actions"] == "mask":  # no past actions in any window
            assert own[int(seed)] == pytest.approx(curve[-1][2], rel=1e-5)
        else:
            assert own[int(seed)] != pytest.approx(curve[-1][2], rel=1e-5)  # its own past actions are not the dataset's
    if finetune == "probe":
        assert changed == set()  # bit-identical
    elif finetune == "last-layer":
        assert changed and all(k.startswith("blocks.1.") for k in changed)  # the tiny checkpoint's last block
    else:
        assert any(k.startswith("blocks.0.") for k in changed) and "tok_emb.weight" in changed


def run_downstream_dir(script, folder, argv):
    folder.mkdir()
    proc = run_script(script, *argv, cwd=folder)
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (folder / "runs").iterdir()
    return json.load(open(run_dir / "scores.json")), run_dir


# ------------------------------------------------------------------------------------ report runs (synthetic score files)


def write_run(
    folder,
    name,
    algorithm,
    domain,
    baseline="none",
    finetune="full",
    objective="c-bert",
    tokenization="component",
    pretrain=("halfcheetah", "hopper", "walker2d", "ant"),
    scores=None,
    exp_name="study-x",
    extra=None,
):
    d = folder / name
    d.mkdir(parents=True)
    rows = [{"task": t, "variant": v, "seed": s, "score": float(x), "return": 0.0} for (t, v, s), x in scores.items()]
    json.dump(
        {
            "args": {"exp_name": exp_name},
            "algorithm": algorithm,
            "domain": domain,
            "baseline": baseline,
            "finetune": finetune,
            "objective": None if baseline == "mlp" else objective,
            "tokenization": None if baseline == "mlp" else tokenization,
            "pretrain_domains": None if baseline == "mlp" else list(pretrain),
            "scores": rows,
        }
        | (extra or {}),
        open(d / "scores.json", "w"),
    )


def section(md, title):
    """The lines of the markdown section whose heading starts with `title`."""
    lines = md.splitlines()
    start = next(i for i, line in enumerate(lines) if line.startswith("## " + title)) + 1
    end = next((i for i in range(start, len(lines)) if lines[i].startswith("## ")), len(lines))
    return lines[start:end]


def sensor_scores(rng, seeds=(1, 2, 3)):
    return {("sensor_failure", f"sensor_{i}", s): rng.uniform(0, 1) for i in range(11) for s in seeds} | {
        ("standard", "standard", s): rng.uniform(0, 1) for s in seeds
    }
