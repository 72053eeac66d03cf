"""downstream_bc.py end to end: the fine-tuning modes, the baselines, video, --save-model and --load-model."""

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
@pytest.mark.parametrize("baseline", ["mlp", "scratch", "random"])
def test_bc_baselines(baseline, tiny_checkpoint, synthetic_data, tmp_path):
    argv = ["--baseline", baseline] + (["--checkpoint", str(tiny_checkpoint)] if baseline != "mlp" else [])
    run_dir, out = run_downstream("downstream_bc.py", tmp_path, synthetic_data, *argv)
    check_scores(out)
    assert out["baseline"] == baseline
    # the two reference policies, scored on every setting
    assert set(out["references"]) == {"zero_action", "dataset_mean_action"}
    assert all(len(v) == 16 and all(np.isfinite(x["score"]) for x in v.values()) for v in out["references"].values())
    if baseline == "random":  # one random draw, frozen: the same weights in both seeds, not the checkpoint's
        a, b = (torch.load(run_dir / f"policy_seed{s}.pt") for s in (1, 2))
        before = torch.load(tiny_checkpoint, weights_only=False)["model"]
        assert all(torch.equal(a[k], b[k]) for k in a if k.startswith("encoder."))
        assert not torch.equal(a["encoder.blocks.0.attn.qkv.weight"], before["blocks.0.attn.qkv.weight"])
        assert not torch.equal(a["head.0.weight"], b["head.0.weight"])  # the heads train, one per seed


@pytest.mark.slow
def test_capture_video_save_model_and_load_model(tiny_checkpoint, synthetic_data, tmp_path):
    argv = [
        "--checkpoint",
        str(tiny_checkpoint),
        "--finetune",
        "full",
        "--seeds",
        "1",
    ]  # every setting: the session's one compiled evaluation
    run_dir, out = run_downstream(
        "downstream_bc.py", tmp_path, synthetic_data, *argv, "--capture-video", "--video-settings", "standard", "sensor_1"
    )
    videos = sorted(p.name for p in (tmp_path / "videos" / run_dir.name).iterdir())
    assert videos == ["sensor_1_seed1.mp4", "standard_seed1.mp4"]
    assert (run_dir / "policy_seed1.pt").exists()
    again = tmp_path / "again"
    again.mkdir()
    run_dir2, out2 = run_downstream("downstream_bc.py", again, synthetic_data, *argv, "--load-model", str(run_dir))
    assert [s["score"] for s in out2["scores"]] == [
        s["score"] for s in out["scores"]
    ]  # the saved policies, evaluated again: the same episodes
    assert [c[-1][2] for c in out2["held_out_curves"].values()] == pytest.approx(
        [c[-1][2] for c in out["held_out_curves"].values()]
    )
    bad = run_script(
        "downstream_bc.py",
        "--domain",
        "hopper",
        "--data-dir",
        str(synthetic_data),
        *argv,
        "--capture-video",
        "--video-settings",
        "sensor_11",
        "--wandb-mode",
        "disabled",
        cwd=tmp_path,
    )
    assert bad.returncode != 0 and "not evaluated in this run" in bad.stderr
