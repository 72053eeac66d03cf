"""downstream_td3bc.py end to end, and a killed BC or TD3-BC run resuming to an uninterrupted run's scores."""

import json

import numpy as np
import pytest

from conftest import check_finetuned, check_scores, run_downstream, run_downstream_dir, run_script


@pytest.mark.slow
@pytest.mark.parametrize(
    "argv", [["--baseline", "mlp"], ["--finetune", "probe", "--num-steps", "50", "--critic-input", "representation"]]
)
def test_td3bc(argv, tiny_checkpoint, synthetic_data, tmp_path):  # --finetune full: the uninterrupted run below
    _, out = run_downstream(
        "downstream_td3bc.py",
        tmp_path,
        synthetic_data,
        *(argv + (["--checkpoint", str(tiny_checkpoint)] if "mlp" not in argv else [])),
    )
    check_scores(out)
    assert out["algorithm"] == "td3bc"
    # the diagnostics of a learning TD3-BC: at every --val-interval the actor's held-out action error and the critic's Q(s, a) on
    # the held-out steps, beside the dataset's discounted return from those steps
    assert all(
        len(row) == 4 and np.isfinite(row[2]) and np.isfinite(row[3]) for c in out["held_out_curves"].values() for row in c
    )
    assert np.isfinite(out["held_out_discounted_return"]) and out["held_out_discounted_return"] != 0
    assert out["critic_input"] == ("representation" if "representation" in argv else "observation")


@pytest.mark.slow
@pytest.mark.parametrize("script", ["downstream_bc.py", "downstream_td3bc.py"])
def test_a_killed_run_resumes_to_the_same_scores(script, tiny_checkpoint, synthetic_data, tmp_path):
    """Killed (SIGKILL) while its second seed trains, then rerun with --resume: the scores and curves of an uninterrupted run."""
    import signal
    import time

    from conftest import start_script

    argv = ["--domain", "hopper", "--data-dir", str(synthetic_data), "--checkpoint", str(tiny_checkpoint)]
    argv += "--finetune full --num-steps 60 --batch-size 8 --seeds 2 --num-eval-envs 2 --episode-length 20".split()
    argv += "--val-interval 20 --val-samples 64 --save-interval 5 --save-model --wandb-mode disabled".split()
    whole, whole_dir = run_downstream_dir(script, tmp_path / "whole", argv)
    check_scores(whole)  # the uninterrupted run is also each script's full fine-tuning test
    if script == "downstream_bc.py":
        check_finetuned(whole_dir, whole, tiny_checkpoint)
    else:
        assert whole["algorithm"] == "td3bc" and whole["critic_input"] == "observation"
    (tmp_path / "killed").mkdir()
    proc = start_script(script, *argv, cwd=tmp_path / "killed")
    deadline = time.time() + 300
    while not list((tmp_path / "killed").glob("runs/*/training_seed2.pt")) and proc.poll() is None and time.time() < deadline:
        time.sleep(0.02)
    proc.send_signal(signal.SIGKILL)
    assert proc.wait().returncode == -signal.SIGKILL  # killed, not ended
    (run_dir,) = (tmp_path / "killed" / "runs").iterdir()
    assert (
        (run_dir / "seed1.json").exists()
        and (run_dir / "training_seed2.pt").exists()
        and not (run_dir / "scores.json").exists()
    )
    if script == "downstream_bc.py":  # (the same code in both)
        bad = run_script(script, *argv, "--resume", str(run_dir), "--num-steps", "61", cwd=tmp_path / "killed")
        assert bad.returncode != 0 and "its --num-steps differs from this command's" in bad.stderr
    config = json.load(open(run_dir / "config.json"))
    del config["args"]["past_actions"]  # as a run written before that option existed: it had the default, and resumes
    json.dump(config, open(run_dir / "config.json", "w"))
    resumed = run_script(script, *argv, "--resume", str(run_dir), cwd=tmp_path / "killed")
    assert resumed.returncode == 0, resumed.stderr[-3000:]
    assert "seed 1: kept" in resumed.stdout and "seed 2: resumed at step" in resumed.stdout
    out = json.load(open(run_dir / "scores.json"))
    assert out["scores"] == whole["scores"] and out["held_out_curves"] == whole["held_out_curves"]
    assert not list(run_dir.glob("training_seed*.pt"))  # a finished seed leaves its policy, not its training state
