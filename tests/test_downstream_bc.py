"""downstream_bc.py end to end: the fine-tuning modes, the baselines, video, --save-model and --load-model."""

import imageio
import numpy as np
import pytest
import torch

from conftest import check_finetuned, check_scores, run_downstream, run_script


@pytest.mark.slow
@pytest.mark.parametrize("finetune", ["probe", "last-layer"])  # full: tests/test_downstream_resume.py's uninterrupted BC run
def test_bc_finetune_modes(finetune, tiny_checkpoint, synthetic_data, tmp_path):
    # 50 x 8 windows > the 360 steps: the trunk is cached
    longer = ["--num-steps", "50", "--val-interval", "25"] if finetune == "last-layer" else []
    # no past actions in any window: its own and the dataset's look the same
    longer += ["--past-actions", "mask"] if finetune == "probe" else []
    run_dir, out = run_downstream(
        "downstream_bc.py", tmp_path, synthetic_data, "--checkpoint", str(tiny_checkpoint), "--finetune", finetune, *longer
    )
    check_scores(out)
    check_finetuned(run_dir, out, tiny_checkpoint)


@pytest.mark.slow
@pytest.mark.parametrize("baseline", ["mlp", "scratch"])
def test_bc_baselines(baseline, tiny_checkpoint, synthetic_data, tmp_path):
    argv = ["--baseline", baseline] + (["--checkpoint", str(tiny_checkpoint)] if baseline != "mlp" else [])
    run_dir, out = run_downstream("downstream_bc.py", tmp_path, synthetic_data, *argv)
    check_scores(out)
    assert out["baseline"] == baseline
    # the two reference policies, scored on every setting
    assert set(out["references"]) == {"zero_action", "dataset_mean_action"}
    assert all(len(v) == 16 and all(np.isfinite(x["score"]) for x in v.values()) for v in out["references"].values())
    if baseline == "scratch":  # random weights, one draw per seed, then trained: neither the checkpoint's nor each other's
        a, b = (torch.load(run_dir / f"policy_seed{s}.pt") for s in (1, 2))
        before = torch.load(tiny_checkpoint, weights_only=False)["model"]
        assert not torch.equal(a["encoder.blocks.0.attn.qkv.weight"], before["blocks.0.attn.qkv.weight"])
        assert not torch.equal(a["encoder.blocks.0.attn.qkv.weight"], b["encoder.blocks.0.attn.qkv.weight"])


@pytest.mark.slow
def test_capture_video_save_model_load_model_and_window_actions(tiny_checkpoint, synthetic_data, tmp_path):
    """--capture-video films each seed's first standard episode; --load-model scores the saved policies again, the same episodes;
    --window-actions scores them once more with another policy's actions (the saved raw MLP's) as their past actions."""
    argv = [
        "--checkpoint",
        str(tiny_checkpoint),
        "--finetune",
        "full",
        "--seeds",
        "1",
    ]  # every setting: one compiled evaluation
    run_dir, out = run_downstream("downstream_bc.py", tmp_path, synthetic_data, *argv, "--capture-video")
    assert sorted(p.name for p in (tmp_path / "videos" / run_dir.name).iterdir()) == ["standard_seed1.mp4"]
    assert len(imageio.mimread(str(tmp_path / "videos" / run_dir.name / "standard_seed1.mp4"))) > 1
    assert (run_dir / "policy_seed1.pt").exists() and out["window_actions_scores"] == []
    (tmp_path / "mlp").mkdir()
    mlp_dir, _ = run_downstream("downstream_bc.py", tmp_path / "mlp", synthetic_data, "--baseline", "mlp", "--seeds", "1")
    (tmp_path / "again").mkdir()
    again = ["--load-model", str(run_dir), "--window-actions", str(mlp_dir)]
    _, out2 = run_downstream("downstream_bc.py", tmp_path / "again", synthetic_data, *argv, *again)
    assert [s["score"] for s in out2["scores"]] == [s["score"] for s in out["scores"]]  # the saved policies, the same episodes
    held_out = [c[-1][2] for c in out["held_out_curves"].values()]
    assert [c[-1][2] for c in out2["held_out_curves"].values()] == pytest.approx(held_out)
    window = out2["window_actions_scores"]  # beside the normal scores: the same settings, another policy's past actions
    assert [(s["task"], s["variant"], s["seed"]) for s in window] == [
        (s["task"], s["variant"], s["seed"]) for s in out2["scores"]
    ]
    assert {s["window_actions"] for s in window} == {str(mlp_dir)}
    assert [s["score"] for s in window] != [s["score"] for s in out2["scores"]]
    for flag, value, message in (
        ("--window-actions", str(tmp_path), "no policy_seed1.pt there"),
        ("--domain", "cartpole", "unknown --domain"),
    ):
        bad = run_script(
            "downstream_bc.py", "--data-dir", str(synthetic_data), *argv, flag, value, "--wandb-mode", "disabled", cwd=tmp_path
        )
        assert bad.returncode != 0 and message in bad.stderr and "Traceback" not in bad.stderr
