"""zeroshot_eval.py: the visible set of every task and form, the copy reference, tiny end-to-end runs."""

import json

import numpy as np
import pytest
import torch
import torch.nn as nn
import torch.nn.functional as F

import common
import zeroshot_eval as Z
from conftest import run_script

TINY = "--n-layer 1 --n-head 2 --n-embd 32 --batch-size 16 --eval-interval 5 --eval-batches 2 --wandb-mode disabled".split()


def episodes(domain, count=40, length=12, seed=0):
    """Many short episodes; sample b is step 10 of episode b, so perturbing one sample's steps never
    reaches into another sample's window (windows never cross episodes)."""
    tok, spec = common.Tokenizer(), common.DOMAINS[domain]
    rng = np.random.default_rng(seed)
    n = count * length
    steps = common.step_tokens(tok, rng.normal(size=(n, spec.obs_dim)), rng.uniform(-1, 1, (n, spec.act_dim)))
    start = torch.arange(n) // length * length
    return torch.from_numpy(steps), start, torch.arange(count) * length + 10, tok


def perturb(steps, which, rows, spec, gen):
    """A copy of step tokens with `which` ('s_next', 'a', 's', or ('a', j)) of the steps `rows` changed."""
    out = steps.clone()
    K = spec.obs_dim
    cols = {"s_next": slice(0, K), "s": slice(0, K), "a": slice(K, spec.step_len)}
    if isinstance(which, tuple):
        cols = {"a": slice(K + which[1], K + which[1] + 1), "s_next": slice(which[1], which[1] + 1)}
        which = which[0]
    r = rows + 1 if which == "s_next" else rows
    block = out[r, cols[which]]
    out[r, cols[which]] = (block + torch.randint(100, 900, block.shape, generator=gen)) % 1024
    return out


def predictions(model, steps, start, ends, domain, tok, task, form, modality, causal):
    spec = common.DOMAINS[domain]
    if modality:
        w = common.cut_step_windows(steps, start, ends + 1, domain, tok, common.matching_steps(domain))
        return Z.predict_modality_level(model, w, spec, task)
    w = common.cut_windows(steps, start, ends + 1, domain, tok, 128)
    return Z.predict_component_level(model, w, spec, task, form, causal, tok)


# (task, form) -> what may not change the prediction, what must be able to change it
CASES = [
    ("AP", "modality", ["a", "s_next"], ["s"]),
    ("AP", "component", ["s_next"], ["s"]),
    ("FP", "modality", ["s_next"], ["a", "s"]),
    ("FP", "component", [], ["a", "s"]),
    ("IP", "modality", ["a"], ["s_next", "s"]),
    ("IP", "component", [], ["s_next", "s"]),
]


@pytest.mark.parametrize("level", ["bidirectional", "causal", "modality"])
@pytest.mark.parametrize("task, form, hidden, visible", CASES)
def test_visible_set(level, task, form, hidden, visible):
    domain = "hopper"
    spec = common.DOMAINS[domain]
    torch.manual_seed(0)
    # wide heads: a random model's argmax varies more
    cfg = common.TransformerConfig(n_layer=2, n_head=2, n_embd=32, modality_head_dim=64)
    model = (common.ModalityTransformer(cfg, [domain]) if level == "modality" else common.Transformer(cfg)).eval()
    with torch.no_grad():  # large random weights, so that the argmax reacts to any input it sees
        for p in model.parameters():
            p.normal_(0.0, 0.5)
    if level == "causal" and task == "IP":
        hidden = hidden + ["s_next"]  # a causal model predicts a_t before it reaches s_{t+1}
        visible = [v for v in visible if v != "s_next"]
    if level == "modality" and form == "component":  # a modality token is hidden whole
        hidden = sorted(set(hidden) | ({"a"} if task != "FP" else {"s_next"}))
    steps, start, ends, tok = episodes(domain)
    gen = torch.Generator().manual_seed(1)
    base = predictions(model, steps, start, ends, domain, tok, task, form, level == "modality", level == "causal")
    assert base.shape == (len(ends), spec.obs_dim if task == "FP" else spec.act_dim)
    for which in hidden:
        changed = predictions(
            model,
            perturb(steps, which, ends, spec, gen),
            start,
            ends,
            domain,
            tok,
            task,
            form,
            level == "modality",
            level == "causal",
        )
        assert torch.equal(base, changed), f"{which} leaked into {task}/{form}"
    for which in visible:
        changed = predictions(
            model,
            perturb(steps, which, ends, spec, gen),
            start,
            ends,
            domain,
            tok,
            task,
            form,
            level == "modality",
            level == "causal",
        )
        assert not torch.equal(base, changed), f"{which} is not seen by {task}/{form}"
    if form == "component" and level == "bidirectional":
        # the target component itself is hidden, the other target components are visible
        target = ("s_next" if task == "FP" else "a", 0)
        changed = predictions(
            model, perturb(steps, target, ends, spec, gen), start, ends, domain, tok, task, form, False, False
        )
        assert torch.equal(base[:, 0], changed[:, 0]) and not torch.equal(base[:, 1:], changed[:, 1:])


class CopyPrevious(nn.Module):
    """Predicts every token as the same component one step earlier (a bidirectional component model)."""

    def __init__(self, step_len):
        super().__init__()
        self.step_len = step_len

    def forward(self, tokens, components=None, valid=None, causal=False):
        return F.one_hot(torch.roll(tokens, self.step_len, dims=1).clamp(max=1023), 1024).float()

    def logits(self, hidden):
        return hidden


@pytest.mark.parametrize("task", ["AP", "FP"])
def test_copy_model_matches_the_copy_reference(task):
    domain, tok = "walker2d", common.Tokenizer()
    spec = common.DOMAINS[domain]
    rng = np.random.default_rng(0)
    # values on bin centres, so that decoding a copied token gives the value back exactly
    obs = tok.decode(tok.encode(np.cumsum(rng.normal(scale=0.1, size=(200, spec.obs_dim)), 0)))
    act = tok.decode(tok.encode(np.clip(np.cumsum(rng.normal(scale=0.1, size=(200, spec.act_dim)), 0), -1, 1)))
    steps = torch.from_numpy(common.step_tokens(tok, obs, act))
    t = np.arange(20, 180)
    w = common.cut_windows(steps, torch.zeros(200, dtype=torch.long), torch.from_numpy(t + 1), domain, tok)
    pred = tok.decode(Z.predict_component_level(CopyPrevious(spec.step_len), w, spec, task, "modality", False, tok).numpy())
    true = obs[t + 1] if task == "FP" else act[t]
    copy = obs[t] if task == "FP" else act[t - 1]
    rng = np.random.default_rng(0)
    model_err, copy_err = Z.errors(pred, true, tok, 200, rng), Z.errors(copy, true, tok, 200, rng)
    assert model_err["mse"]["mean"] == pytest.approx(copy_err["mse"]["mean"], rel=1e-6)
    mean_err = Z.errors(np.broadcast_to((obs if task == "FP" else act).mean(0), true.shape), true, tok, 200, rng)
    assert copy_err["mse"]["mean"] < 0.5 * mean_err["mse"]["mean"]


@pytest.mark.slow
@pytest.mark.parametrize("script", ["pasta_cbert.py", "pasta_cgpt.py", "pasta_smart.py"])
def test_tiny_end_to_end(script, synthetic_data, tmp_path):
    proc = run_script(
        script, "--domains", "hopper,ant", "--data-dir", str(synthetic_data), *TINY, "--epochs", "0.5", cwd=tmp_path
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (run_dir,) = (tmp_path / "runs").iterdir()
    proc = run_script(
        "zeroshot_eval.py",
        "--checkpoint",
        str(run_dir / "checkpoint.pt"),
        "--num-samples",
        "20",
        "--bootstrap-reps",
        "100",
        "--wandb-mode",
        "disabled",
        cwd=tmp_path,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    (out,) = (tmp_path / "runs").glob("*zeroshot_eval*/zeroshot.json")
    res = json.load(open(out))["results"]
    assert set(res) == {f"{d}/{t}/{f}" for d in ("hopper", "ant") for t in Z.TASKS for f in Z.FORMS}
    for r in res.values():
        for row in ("model", "dataset_mean", "copy_previous"):
            for metric in ("mse", "mse_mu_law", "accuracy"):
                m = r[row][metric]
                assert np.isfinite(m["mean"]) and m["ci_low"] <= m["mean"] <= m["ci_high"]
        assert r["num_samples"] == 20


@pytest.mark.slow
def test_bad_input(synthetic_data, tmp_path):
    proc = run_script("zeroshot_eval.py", "--checkpoint", str(tmp_path / "nope.pt"), cwd=tmp_path)
    assert proc.returncode != 0 and "not found" in proc.stderr and "Traceback" not in proc.stderr
    (tmp_path / "bad.pt").write_bytes(b"garbage")
    proc = run_script("zeroshot_eval.py", "--checkpoint", str(tmp_path / "bad.pt"), cwd=tmp_path)
    assert proc.returncode != 0 and "not a usable PASTA checkpoint" in proc.stderr and "Traceback" not in proc.stderr
    proc = run_script(
        "pasta_cbert.py", "--domains", "hopper", "--data-dir", str(synthetic_data), *TINY, "--epochs", "0.2", cwd=tmp_path
    )
    (run_dir,) = (tmp_path / "runs").iterdir()
    proc = run_script("zeroshot_eval.py", "--checkpoint", str(run_dir / "checkpoint.pt"), "--domains", "ant", cwd=tmp_path)
    assert proc.returncode != 0 and "not in the checkpoint" in proc.stderr
    ckpt = torch.load(run_dir / "checkpoint.pt", weights_only=False)
    ckpt["val_episodes"]["hopper"] = []
    torch.save(ckpt, tmp_path / "no_val.pt")
    proc = run_script("zeroshot_eval.py", "--checkpoint", str(tmp_path / "no_val.pt"), cwd=tmp_path)
    assert proc.returncode != 0 and "too few held-out episodes" in proc.stderr and "Traceback" not in proc.stderr
