"""study.py: the dry run lists every step, marks what is complete, and resumes a partial pre-training; the
submitit launcher (its local executor) runs steps side by side in dependency order and skips a failed step's dependents."""

import glob
import json
import os
import shutil

import pytest

import study
import study_submitit
from conftest import run_script


def fake_run(runs, folder, cmd, **files):
    """A run folder as the step's command would have made it: its config (the command's Args) and the given files."""
    d = runs / folder
    d.mkdir(parents=True)
    config = {
        "args": study.command_args(cmd),
        "command": " ".join(os.path.basename(c) if i == 0 else c for i, c in enumerate(cmd[1:])),
    }
    for name, content in {"config.json": json.dumps(config | files.pop("config", {})), **files}.items():
        (d / name).write_text(content) if isinstance(content, str) else (d / name).write_bytes(content)
    return d


def fake_pretrain(runs, cmd, step, total, stamp=123):
    exp = cmd[cmd.index("--exp-name") + 1]
    return fake_run(
        runs,
        f"all__{exp}__1__{stamp}",
        cmd,
        config={"total_steps": total},
        **{"checkpoint.pt": b"x", "metrics.jsonl": json.dumps({"step": step}) + "\n"},
    )


def commands(args):
    return {st.name: st.command for st in study.plan(args)}


@pytest.mark.slow
def test_dry_run_lists_and_skips(tmp_path):
    runs = tmp_path / "runs"
    args = study.Args(
        runs_dir=str(runs),
        domains="hopper",
        objectives="all",
        tasks="pretrain,pretrain-budget,zeroshot,bc,td3bc,bc-budget,recipe,budget,single-domain",
    )
    steps = study.plan(args)
    names = [st.name for st in steps]
    # every task: 6 multi-domain objectives + 1 single-domain C-BERT and the budget curve's 4 and 8 epochs (16, the largest the curve runs
    # until 8 and 16 are measured, is the study's own; 32 waits for them), a zero-shot of each, 14 downstream runs (C-BERT's and MTM's
    # TD3-BC among them), the MLP at the transformers' budget, the
    # curve's two BC runs, the report; the longer C-GPT and C-BERT runs (2500 steps at demo scale) and a zero-shot of each kept checkpoint;
    # the downstream budget: C-BERT full and no pre-training at twice the BC steps; the three fine-tuning recipes
    assert len(steps) == 9 + 9 + 14 + 1 + 2 + 1 + 2 * (1 + 5) + 2 + 3 + 1 and names[-2:] == ["report", "report checks"]
    default = [st.name for st in study.plan(study.Args(runs_dir=str(runs), domains="hopper"))]
    # the default study: the paper's six objectives and the single-domain C-BERT pre-trained and zero-shot, the curve's two budgets
    # pre-trained, zero-shot and fine-tuned; BC of the six fully fine-tuned, C-BERT last-layer / probe and single-domain, no pre-training,
    # the raw MLP at its budget and at the transformers'; C-BERT's, MTM's and the MLP's TD3-BC; the two budget checks; the MLP at 2 and 3
    # x 256; the sensor protocol (mean for the 12 saved BC policies, MASK for the 8 component-level ones); the copycat diagnostic (the
    # MLP's and the dataset-mean action in the windows) and C-BERT and MTM with masked past actions; the report
    assert (
        len(default) == 9 + 9 + 11 + 1 + 2 + 3 + 2 + 2 + 12 + 8 + 2 + 2 + 2
        and "downstream_bc hopper: smart (all, full)" in default
    )
    assert "pretrain c-bert budget 8 epochs" in default and "pretrain c-bert budget 32 epochs" not in default
    # every step writes where the study looks
    assert all(st.command[st.command.index("--runs-dir") + 1] == str(runs) for st in steps if st.stage != "report")
    cmds = {st.name: st.command for st in steps}
    assert (
        flag(cmds["pretrain c-bert budget 4 epochs"], "--epochs") == "4"
        and flag(cmds["pretrain c-bert on all"], "--epochs") == "16"
    )
    curve_bc = cmds["downstream_bc hopper budget 8 epochs: c-bert (all, full)"]
    assert curve_bc[curve_bc.index("--seeds") + 1] == "1" and "<study-c-bert-multi-e8 checkpoint>" in curve_bc
    budget = {st.name: (st.command, st.needs) for st in steps if "budget step" in st.name or st.name.endswith(" budget")}
    assert budget["pretrain c-bert budget"][0][-7:] == [
        "--steps",
        "2500",
        "--save-interval",
        "500",
        "--keep-checkpoints",
        "--eval-interval",
        "100",
    ]
    assert [n for n in budget if n.startswith("zero-shot c-gpt")] == [
        f"zero-shot c-gpt budget step {k}" for k in range(500, 2501, 500)
    ]
    assert all(needs == ["pretrain c-gpt budget"] for n, (_, needs) in budget.items() if n.startswith("zero-shot c-gpt"))
    assert all(st.state == "todo" for st in steps[:-2])
    assert {st.stage for st in steps} == {"pretrain", "zeroshot", "downstream", "report"} and steps[0].stage == "pretrain"
    done = fake_pretrain(runs, cmds["pretrain c-bert on all"], 10, 10, stamp=100)
    partial = fake_pretrain(runs, cmds["pretrain c-gpt on all"], 4, 10, stamp=101)
    cmds = commands(args)  # C-BERT's checkpoint is known now
    fake_run(
        runs,
        "hopper__any-name__c-bert-full__1__124",
        cmds["downstream_bc hopper: c-bert (all, full)"],
        **{"scores.json": "{}"},
    )  # its name says nothing
    steps = {st.name: (st.command, st.state) for st in study.plan(args)}
    assert steps["pretrain c-bert on all"][1] == "done"
    cmd, state = steps["pretrain c-gpt on all"]
    assert state == "partial" and cmd[-2:] == ["--resume", str(partial / "checkpoint.pt")]
    assert steps["downstream_bc hopper: c-bert (all, full)"][1] == "done"
    assert str(done / "checkpoint.pt") in steps["downstream_bc hopper: c-bert (all, probe)"][0]
    assert steps["downstream_bc hopper: mlp"][1] == "todo" and "--checkpoint" not in steps["downstream_bc hopper: mlp"][0]
    # started and did not finish: resumed
    started = fake_run(runs, "hopper__study-bc-mlp__mlp__1__125", cmds["downstream_bc hopper: mlp"])
    cmd, state = {st.name: (st.command, st.state) for st in study.plan(args)}["downstream_bc hopper: mlp"]
    assert state == "partial" and cmd[-2:] == ["--resume", str(started)]
    mlp = cmds["downstream_bc hopper: mlp"]
    other = mlp[: mlp.index("--num-steps") + 1] + ["500"] + mlp[mlp.index("--num-steps") + 2 :]  # one budget flag changed
    fake_run(runs, "hopper__study-bc-mlp__mlp__1__126", other, **{"scores.json": "{}"})
    step = next(st for st in study.plan(args) if st.name == "downstream_bc hopper: mlp")
    assert step.state == "partial" and step.run == str(started)  # the run of the other budget is not the step's
    (started / "config.json").unlink()
    step = next(st for st in study.plan(args) if st.name == "downstream_bc hopper: mlp")
    assert step.state == "todo" and "--resume" not in step.command and step.run is None
    assert (
        step.note
        == "stale: hopper__study-bc-mlp__mlp__1__126 was made differently (num_steps is 500 there, 20000 in the plan); a new run is planned"
    )
    sensor = {
        st.name: st for st in study.plan(study.Args(runs_dir=str(runs), domains="hopper"))
    }  # the saved policies, under other sensor values
    assert (
        sensor["sensor mean hopper: c-bert (all, full)"].state == "blocked"
        and "not in this checkout" in sensor["sensor mean hopper: c-bert (all, full)"].note
    )
    # no MASK token per sensor there
    assert "sensor mask hopper: mtm (all, full)" not in sensor and "sensor mask hopper: mlp" not in sensor
    again = {
        st.name: st for st in study.plan(study.Args(runs_dir=str(runs), domains="hopper", rerun_for_policies=True))
    }  # a new run for its policies
    bc = again["downstream_bc hopper: c-bert (all, full)"]
    assert (
        sensor["downstream_bc hopper: c-bert (all, full)"].state == "done"
        and bc.state == "todo"
        and bc.run is None
        and "--resume" not in bc.command
    )
    assert (
        again["sensor mean hopper: c-bert (all, full)"].state
        == again["sensor mask hopper: c-bert (all, full)"].state
        == "todo"
    )
    assert (
        again["sensor mean hopper: c-bert (all, full)"].needs == [bc.name]
        and "--rerun-for-policies" in sensor["sensor mean hopper: c-bert (all, full)"].note
    )
    full = next(r for r in runs.iterdir() if r.name.startswith("hopper__any-name"))
    (full / "policy_seed1.pt").write_bytes(b"x")  # one seed's policy of three: --load-model would refuse, so still blocked
    assert {st.name: st for st in study.plan(study.Args(runs_dir=str(runs), domains="hopper"))}[
        "sensor mask hopper: c-bert (all, full)"
    ].state == "blocked"
    for k in (2, 3):
        (full / f"policy_seed{k}.pt").write_bytes(b"x")
    step = {st.name: st for st in study.plan(study.Args(runs_dir=str(runs), domains="hopper"))}[
        "sensor mask hopper: c-bert (all, full)"
    ]
    assert step.state == "todo" and step.command[-5:] == [
        "--load-model",
        str(full),
        "--sensor-value",
        "mask",
        "--no-dynamics-change",
    ]
    here = {st.name: st for st in study.plan(study.Args(runs_dir=str(runs), domains="hopper"))}
    evaluated = [
        fake_run(
            runs,
            f"hopper__study-sensor-{v}-x__c-bert-full__1__{130 + i}",
            here[f"sensor {v} hopper: c-bert (all, full)"].command,
            **{"scores.json": "{}"},
        )
        for i, v in enumerate(("mean", "mask"))
    ]  # both evaluated while the policies were here
    for k in (1, 2, 3):
        (full / f"policy_seed{k}.pt").unlink()  # then gone (weights are not committed): the finished evaluations still count
    for rerun in (
        False,
        True,
    ):  # and --rerun-for-policies leaves the BC step alone, since no evaluation of it waits for its policies
        gone = {st.name: st for st in study.plan(study.Args(runs_dir=str(runs), domains="hopper", rerun_for_policies=rerun))}
        assert [gone[f"sensor {v} hopper: c-bert (all, full)"].run for v in ("mean", "mask")] == [str(e) for e in evaluated]
        assert {gone[f"sensor {v} hopper: c-bert (all, full)"].state for v in ("mean", "mask")} == {"done"}
        assert gone["downstream_bc hopper: c-bert (all, full)"].state == "done"
    (
        evaluated[1] / "scores.json"
    ).unlink()  # MASK's evaluation cut off: it waits for the policies again, and a rerun trains them again
    gone = {st.name: st for st in study.plan(study.Args(runs_dir=str(runs), domains="hopper"))}
    assert (
        gone["sensor mean hopper: c-bert (all, full)"].state == "done"
        and gone["sensor mask hopper: c-bert (all, full)"].state == "blocked"
    )
    again = {st.name: st for st in study.plan(study.Args(runs_dir=str(runs), domains="hopper", rerun_for_policies=True))}
    assert (
        again["downstream_bc hopper: c-bert (all, full)"].state == "todo"
        and again["sensor mask hopper: c-bert (all, full)"].state == "todo"
    )
    for e in evaluated:
        shutil.rmtree(e)
    last = cmds["downstream_bc hopper: c-bert (all, last-layer)"]
    # one seed of three done
    fake_run(runs, "hopper__study-bc-c-bert-all-e4-last-layer__c-bert-last-layer__1__127", last, **{"seed1.json": "{}"})
    budget_run = fake_pretrain(runs, cmds["pretrain c-bert budget"], 2500, 2500, stamp=128)
    # planned before the run existed
    assert steps["zero-shot c-bert budget step 1000"][0][3] == "<study-budget-c-bert checkpoint_1000>"
    assert commands(args)["zero-shot c-bert budget step 1000"][3] == str(budget_run / "checkpoint_1000.pt")
    proc = run_script("study.py", "--runs-dir", str(runs), "--domains", "hopper", "--dry-run", cwd=tmp_path)
    assert proc.returncode == 0, proc.stderr
    assert "65 steps, 2 done already" in proc.stdout and "partial pretrain c-gpt on all\n" in proc.stdout
    assert "partial downstream_bc hopper: c-bert (all, last-layer) (1 of 3 seeds done)" in proc.stdout
    assert "stale: hopper__study-bc-mlp__mlp__1__126 was made differently (num_steps is 500 there" in proc.stdout
    assert "--run-dirs <2 run folders: the steps done>" in proc.stdout
    gpus = run_script(
        "study.py", "--runs-dir", str(runs), "--dry-run", "--launcher", "submitit", "--pretrain.gpus", "4", cwd=tmp_path
    )
    assert gpus.returncode == 0, gpus.stderr
    import re

    torchrun = re.findall(
        r"-m torch.distributed.run --standalone --nproc_per_node=4 \S*(pasta_\w+.py) --domains all", gpus.stdout
    )
    # C-BERT's study budget is done; its curve's are not
    assert torchrun == [
        "pasta_cgpt.py",
        "pasta_cmtm.py",
        "pasta_csmart.py",
        "pasta_mtm.py",
        "pasta_smart.py",
        "pasta_cbert.py",
        "pasta_cbert.py",
    ]
    assert re.search(r"\n {10}\S*zeroshot_eval.py --checkpoint", gpus.stdout)  # a zero-shot job runs the script itself


def test_a_step_run_again_for_its_policies_stays_done_on_its_finished_run_until_the_new_one_finishes(tmp_path):
    runs = tmp_path / "runs"
    args, again = (
        study.Args(runs_dir=str(runs), domains="hopper"),
        study.Args(runs_dir=str(runs), domains="hopper", rerun_for_policies=True),
    )
    plan = lambda a: {st.name: st for st in study.plan(a)}  # noqa: E731
    cmd = plan(args)["downstream_bc hopper: mlp"].command
    # finished, its policies not kept
    first = fake_run(runs, "hopper__study-bc-mlp__mlp__1__100", cmd, **{"scores.json": "{}"})
    assert plan(again)["downstream_bc hopper: mlp"].state == "todo" and plan(again)["downstream_bc hopper: mlp"].run is None
    # the run again, cut off after one seed
    newer = fake_run(runs, "hopper__study-bc-mlp__mlp__1__101", cmd, **{"seed1.json": "{}"})
    steps = plan(args)  # the finished run still counts: the report reads it, its sensor evaluations wait for policies
    assert steps["downstream_bc hopper: mlp"].state == "done" and steps["downstream_bc hopper: mlp"].run == str(first)
    assert (
        "hopper__study-bc-mlp__mlp__1__101, a newer run of its command, is unfinished"
        in steps["downstream_bc hopper: mlp"].note
    )
    assert str(first) in steps["report"].command and str(newer) not in steps["report"].command
    assert steps["sensor mean hopper: mlp"].state == "blocked"
    steps = plan(again)  # and --rerun-for-policies resumes the run again, not a third one
    assert steps["downstream_bc hopper: mlp"].state == "partial" and steps["downstream_bc hopper: mlp"].command[-2:] == [
        "--resume",
        str(newer),
    ]
    assert steps["sensor mean hopper: mlp"].state == "todo" and steps["sensor mean hopper: mlp"].needs == [
        "downstream_bc hopper: mlp"
    ]
    (newer / "scores.json").write_text("{}")
    for k in range(1, 21):
        (newer / f"policy_seed{k}.pt").write_bytes(b"x")
    steps = plan(args)  # finished with its policies: the step is the new run's, and its evaluations read them
    assert steps["downstream_bc hopper: mlp"].run == str(newer) and steps["downstream_bc hopper: mlp"].note == ""
    assert steps["sensor mean hopper: mlp"].state == "todo" and steps["sensor mean hopper: mlp"].command[-5:-3] == [
        "--load-model",
        str(newer),
    ]


def test_other_scales_count_none_of_the_demo_runs_and_write_elsewhere(tmp_path):
    demo = study.Args(runs_dir=str(tmp_path / "study_runs"), domains="hopper")
    cmds = commands(demo)
    fake_pretrain(tmp_path / "study_runs", cmds["pretrain c-bert on all"], 10, 10)
    fake_run(
        tmp_path / "study_runs",
        "hopper__study-bc-mlp__mlp__1__124",
        cmds["downstream_bc hopper: mlp"],
        **{"scores.json": "{}"},
    )
    assert {st.name: st.state for st in study.plan(demo)}["downstream_bc hopper: mlp"] == "done"
    for scale in ("paper", "smoke"):
        # pointed at the demo's runs, the other scales' steps find them made differently
        steps = study.plan(study.Args(runs_dir=str(tmp_path / "study_runs"), domains="hopper", scale=scale))
        assert not [st.name for st in steps if st.state == "done"], scale
        assert "was made differently (" in next(st for st in steps if st.name == "downstream_bc hopper: mlp").note
        own = study.with_folders(study.Args(scale=scale))
        assert (own.runs_dir, own.report_dir) == (f"study_runs_{scale}", f"report_{scale}")
    assert (study.with_folders(study.Args()).runs_dir, study.with_folders(study.Args()).report_dir) == ("study_runs", "report")


def test_commands_and_recorded_configs_compare_as_values():
    cmd = (
        "python downstream_bc.py --num-steps 6000 --adam-betas 0.9 0.95 --no-sensor-failure --save-model --checkpoint "
        "./study_runs/x/checkpoint.pt"
    ).split()
    want = study.command_args(cmd)
    assert (
        want["num_steps"] == "6000"
        and want["adam_betas"] == ["0.9", "0.95"]
        and want["sensor_failure"] is False
        and want["save_model"] is True
    )
    assert want["learning_rate"] == 3e-4  # a flag not given: the script's default
    assert (
        study.same("6000", 6000)
        and study.same(["0.9", "0.95"], [0.9, 0.95])
        and study.same("./study_runs/x/checkpoint.pt", "study_runs/x/checkpoint.pt")
    )
    assert (
        not study.same("6000", 3000)
        and not study.same(False, True)
        and not study.same("full", "probe")
        and not study.same(None, "x")
    )


def test_single_domain_pretraining_gets_the_multi_domain_steps(synthetic_data, tmp_path):
    import numpy as np

    import common

    tokens = {}
    for d in common.DOMAINS:
        with np.load(synthetic_data / f"{d}.npz") as f:
            tokens[d] = f["observations"].size + f["actions"].size  # one token per component
    expected = 2.0 * sum(tokens.values()) / tokens["hopper"]
    assert abs(study.matched_epochs(str(synthetic_data), "hopper", 2.0) - expected) < 0.01
    steps = {
        st.name: st.command
        for st in study.plan(
            study.Args(
                runs_dir=str(tmp_path / "runs"), data_dir=str(synthetic_data), domains="hopper", tasks="pretrain,single-domain"
            )
        )
    }
    single, multi = steps["pretrain c-bert on hopper"], steps["pretrain c-bert on all"]
    assert multi[multi.index("--epochs") + 1] == "16" and float(single[single.index("--epochs") + 1]) == study.matched_epochs(
        str(synthetic_data), "hopper", 16.0
    )


def test_each_step_needs_the_pre_training_of_its_checkpoint(tmp_path):
    steps = {
        st.name: st.needs
        for st in study.plan(
            study.Args(runs_dir=str(tmp_path / "runs"), domains="hopper", tasks="pretrain,zeroshot,bc,td3bc,single-domain")
        )
    }
    assert steps["zero-shot c-gpt (all)"] == ["pretrain c-gpt on all"] and steps["pretrain c-gpt on all"] == []
    assert steps["downstream_bc hopper: c-bert (hopper, full)"] == ["pretrain c-bert on hopper"]
    assert steps["downstream_bc hopper: mlp"] == [] and set(steps["report"]) == set(steps) - {"report", "report checks"}
    some = {
        st.name for st in study.plan(study.Args(runs_dir=str(tmp_path / "runs"), objectives="mtm", tasks="pretrain,zeroshot"))
    }
    assert some == {"pretrain mtm on all", "zero-shot mtm (all)", "report", "report checks"}


SMOKE = "--scale smoke --objectives c-gpt,mtm --tasks pretrain,zeroshot --domains hopper --poll-seconds 0.5".split()
# the smoke scale writes in study_runs_smoke/, not the scripts' own runs/: every step must write where the study looks


def outputs(root):
    """The kinds of files a study wrote: run files by step kind, and the report."""
    kinds = {
        (os.path.basename(os.path.dirname(p)).split("__")[1], os.path.basename(p))
        for p in glob.glob(str(root / "study_runs_smoke" / "*" / "*"))
        if os.path.basename(p) in ("checkpoint.pt", "config.json", "metrics.jsonl", "zeroshot.json")
    }
    return kinds | {
        ("report", os.path.basename(p)) for p in glob.glob(str(root / "report_smoke" / "*"))
    }  # the smoke scale's own report folder


@pytest.mark.slow
def test_submitit_runs_steps_side_by_side_in_dependency_order(smoke_clone, synthetic_data, tmp_path):
    data = ["--data-dir", str(synthetic_data)]
    (tmp_path / "submitit").mkdir()
    proc = run_script("study.py", *SMOKE, *data, "--launcher", "submitit", cwd=tmp_path / "submitit")
    assert proc.returncode == 0 and "submitted 6 jobs; 0 failed" in proc.stdout, proc.stdout[-3000:] + proc.stderr[-3000:]
    records = {
        r["name"]: r
        for r in (json.load(open(p)) for p in glob.glob(str(tmp_path / "submitit" / "study_logs" / "steps" / "*.json")))
    }
    needs = {
        st.name: st.needs
        for st in study.plan(
            study.Args(
                runs_dir=str(tmp_path / "submitit" / "study_runs_smoke"), objectives="c-gpt,mtm", tasks="pretrain,zeroshot"
            )
        )
    }
    assert set(records) == set(needs) and all(r["returncode"] == 0 for r in records.values())
    for name, r in records.items():  # nothing started before the steps it needs had ended
        assert all(records[d]["end"] <= r["start"] for d in needs[name]), name
    a, b = records["pretrain c-gpt on all"], records["pretrain mtm on all"]
    assert a["start"] < b["end"] and b["start"] < a["end"]  # the two pre-trainings ran at the same time
    # the same kinds of outputs as the local launcher, one step after another (the module's smoke study, run in a clone)
    local = smoke_clone["clone"]
    assert outputs(tmp_path / "submitit") == outputs(local) and ("report", "tables.md") in outputs(local)
    assert ("study-c-gpt-multi-e0.05", "checkpoint.pt") in outputs(local) and not (local / "runs").exists()
    # a second submission finds everything done and submits nothing
    again = run_script("study.py", *SMOKE, *data, "--launcher", "submitit", cwd=tmp_path / "submitit")
    assert again.returncode == 0 and "submitted 0 jobs" in again.stdout and "every step is done" in again.stdout, again.stdout[
        -2000:
    ]


@pytest.mark.slow
def test_submitit_does_not_start_what_a_failed_step_is_needed_for(synthetic_data, tmp_path):
    cmd = commands(
        study.Args(
            runs_dir="study_runs_smoke",
            data_dir=str(synthetic_data),
            scale="smoke",
            objectives="c-gpt,mtm",
            tasks="pretrain,zeroshot",
        )
    )
    # a partial pre-training whose checkpoint cannot be read
    fake_pretrain(tmp_path / "study_runs_smoke", cmd["pretrain c-gpt on all"], 4, 10)
    proc = run_script("study.py", *SMOKE, "--data-dir", str(synthetic_data), "--launcher", "submitit", cwd=tmp_path)
    assert proc.returncode == 1, proc.stdout[-3000:] + proc.stderr[-3000:]
    out = proc.stdout
    assert "FAILED  pretrain c-gpt on all" in out and "study_logs/" in out and "command: " in out and "--resume" in out
    assert "skipped zero-shot c-gpt (all): it needs pretrain c-gpt on all" in out and "skipped report" in out
    ran = {json.load(open(p))["name"] for p in glob.glob(str(tmp_path / "study_logs" / "steps" / "*.json"))}
    assert ran == {"pretrain c-gpt on all", "pretrain mtm on all", "zero-shot mtm (all)"}  # the rest went on
    assert "1 failed, 3 not started" in out


@pytest.mark.slow
def test_a_preempted_job_stops_its_command_with_ctrl_c_and_asks_to_be_requeued(tmp_path):
    import pickle
    import signal
    import subprocess
    import sys
    import time

    job = study_submitit.StepJob(
        study.Args(runs_dir=str(tmp_path / "runs")),
        "pretrain c-gpt on all",
        str(tmp_path),
        (study.plan, study.job_command, study.missing_output),
    )
    script = (
        "import time\ntry:\n    open('ready', 'w').close()\n    time.sleep(60)\nexcept KeyboardInterrupt:\n"
        "    open('saved', 'w').write('checkpoint')\n    raise SystemExit(130)\n"
    )
    job._proc = subprocess.Popen(
        [sys.executable, "-c", script], cwd=tmp_path, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL)
    )  # as StepJob starts it
    deadline = time.time() + 60
    while not (tmp_path / "ready").exists() and time.time() < deadline:  # the child is in its sleep, however slow its start
        time.sleep(0.05)
    resubmission = job.checkpoint()
    # it saved, as a pre-training does on Ctrl-C
    assert job._proc.returncode == 130 and (tmp_path / "saved").read_text() == "checkpoint"
    again = resubmission.function
    assert isinstance(again, study_submitit.StepJob) and again.name == job.name and again._proc is None
    assert pickle.loads(pickle.dumps(job)).name == job.name  # the running process does not travel with the job


def flag(cmd, name):
    """The value `name` takes in a command: the one after it, else its script's default (a string either way; None: no such option)."""
    if name in cmd:
        return cmd[cmd.index(name) + 1]
    value = study.command_args(cmd).get(name[2:].replace("-", "_"))
    return None if value is None else str(value)


def test_each_kind_of_policy_gets_its_downstream_budget(tmp_path):
    demo = {
        st.name: st.command
        for st in study.plan(
            study.Args(runs_dir=str(tmp_path / "runs"), domains="hopper", tasks="pretrain,bc,td3bc,bc-budget")
        )
    }
    mlp, probe, full = (
        demo["downstream_bc hopper: mlp"],
        demo["downstream_bc hopper: c-bert (all, probe)"],
        demo["downstream_bc hopper: c-bert (all, full)"],
    )
    assert (
        flag(mlp, "--seeds") == "20"
        and flag(probe, "--num-steps") == "20000"
        and flag(full, "--num-steps") == str(study.BC_STEPS)
    )
    # all 16 settings
    assert flag(full, "--seeds") == "3" and flag(full, "--num-eval-envs") == "16" and "--no-sensor-failure" not in full
    # one recipe for the transformers, the script's defaults; the MLP keeps the paper's
    assert "--lr-schedule" not in full and flag(full, "--lr-schedule") == "cosine" and flag(full, "--grad-clip") == "1.0"
    assert flag(mlp, "--lr-schedule") == "constant" and flag(mlp, "--grad-clip") == "0" and flag(mlp, "--adam-betas") == "0.9"
    # a transformer's TD3-BC: the script's defaults, its policies saved
    td3bc = demo["downstream_td3bc hopper: c-bert (all, full)"]
    assert flag(td3bc, "--num-steps") == "6000" and flag(td3bc, "--seeds") == "3" and "--save-model" in td3bc
    paper = {
        st.name: st.command for st in study.plan(study.Args(runs_dir=str(tmp_path / "runs"), domains="hopper", scale="paper"))
    }
    assert flag(paper["downstream_td3bc hopper: c-bert (all, full)"], "--num-steps") == "140000"
    assert (
        flag(paper["downstream_bc hopper: mlp"], "--num-steps") == "80000"
        and flag(paper["downstream_bc hopper: mlp"], "--seeds") == "5"
    )
    # the downstream budget check: one seed at twice the study's BC steps, the standard task only, C-BERT full and no pre-training
    long_full = demo["downstream_bc hopper budget: c-bert (all, full)"]
    assert flag(long_full, "--num-steps") == str(2 * study.BC_STEPS) and flag(long_full, "--seeds") == "1"
    assert "--no-sensor-failure" in long_full and flag(demo["downstream_bc hopper budget: scratch"], "--baseline") == "scratch"
    assert not [n for n in demo if n.startswith("downstream_bc hopper budget: c-bert (all, probe")]
    assert flag(paper["downstream_bc hopper budget: c-bert (all, full)"], "--num-steps") == "160000"
    assert not [
        st
        for st in study.plan(study.Args(runs_dir=str(tmp_path / "runs"), domains="hopper", tasks="bc"))
        if st.name.startswith("downstream_bc hopper budget")
    ]
    # the MLP's control: the transformers' steps and batch, its own recipe
    equal = demo["downstream_bc hopper: mlp at the transformers' budget"]
    assert (flag(equal, "--num-steps"), flag(equal, "--batch-size"), flag(equal, "--seeds")) == (
        str(study.BC_STEPS),
        "64",
        "3",
    )
    assert flag(equal, "--lr-schedule") == "constant"


def test_the_local_launcher_runs_steps_that_appear_on_the_way(monkeypatch, tmp_path):
    ran = []

    def plan(args):  # the zero-shot step appears once the pre-training is done, as it does when another process finished it
        done = "pretrain" in ran
        return [
            study.Step("pretrain", ["python", "pretrain"], "done" if done else "todo", [], "pretrain"),
            *(
                [study.Step("zero-shot", ["python", "zero-shot"], "done" if "zero-shot" in ran else "todo", [], "zeroshot")]
                if done
                else []
            ),
            study.Step("report", ["python", "report"], "always", [], "report"),
        ]

    monkeypatch.setattr(study, "plan", plan)
    monkeypatch.setattr(study.subprocess, "run", lambda cmd: ran.append(cmd[1]) or study.subprocess.CompletedProcess(cmd, 0))
    study.run_local(study.Args(runs_dir=str(tmp_path / "runs")))
    assert ran == ["pretrain", "zero-shot", "report"]


def test_the_local_launcher_waits_for_what_a_step_needs_and_runs_the_report_last(monkeypatch, tmp_path):
    ran = []

    def plan(
        args,
    ):  # in plan order the transformer step comes first, but it needs the check; "stuck" needs a step that cannot run here
        state = lambda name: "done" if name in ran else "todo"  # noqa: E731
        return [
            study.Step("mtm", ["python", "mtm"], state("mtm"), ["check"], "downstream"),
            study.Step("gone", ["python", "gone"], "blocked", [], "downstream"),
            study.Step("stuck", ["python", "stuck"], "todo", ["gone"], "downstream"),
            study.Step("check", ["python", "check"], state("check"), [], "downstream"),
            study.Step("report", ["python", "report"], "always", ["mtm", "stuck", "check"], "report"),
        ]

    monkeypatch.setattr(study, "plan", plan)
    monkeypatch.setattr(study.subprocess, "run", lambda cmd: ran.append(cmd[1]) or study.subprocess.CompletedProcess(cmd, 0))
    study.run_local(study.Args(runs_dir=str(tmp_path / "runs")))
    assert ran == ["check", "mtm", "report"]


def test_a_domains_checked_steps_need_the_budget_check_and_the_run_it_compares_with(tmp_path):
    """The check's verdict reads C-BERT full's seed 1 at the study's steps and the check's run at twice them: every step whose steps
    it decides waits for both, so no launcher trains them at a budget the check then changes."""
    steps = {
        st.name: st.needs
        for st in study.plan(
            study.Args(runs_dir=str(tmp_path / "runs"), domains="hopper,walker2d", tasks="pretrain,bc,bc-budget")
        )
    }
    for d in ("hopper", "walker2d"):
        verdict = [f"downstream_bc {d} budget: c-bert (all, full)", f"downstream_bc {d}: c-bert (all, full)"]
        assert steps[f"downstream_bc {d}: mtm (all, full)"] == ["pretrain mtm on all", *verdict]
        assert steps[f"downstream_bc {d}: mlp at the transformers' budget"] == verdict
        assert (
            steps[f"downstream_bc {d}: c-bert (all, full)"] == ["pretrain c-bert on all"]
            and steps[f"downstream_bc {d}: mlp"] == []
        )
    assert steps["downstream_bc hopper: scratch"] == [
        "pretrain c-bert on all",
        "downstream_bc hopper budget: c-bert (all, full)",
        "downstream_bc hopper: c-bert (all, full)",
    ]
    assert steps["downstream_bc hopper: c-bert (all, probe)"] == ["pretrain c-bert on all"]  # the probe keeps its own steps
    unchecked = {
        st.name: st.needs
        for st in study.plan(study.Args(runs_dir=str(tmp_path / "runs"), domains="walker2d", tasks="pretrain,bc"))
    }
    assert unchecked["downstream_bc walker2d: mtm (all, full)"] == [
        "pretrain mtm on all"
    ]  # no check planned: nothing to wait for


def test_a_step_that_succeeds_without_its_output_fails_once_with_one_line(monkeypatch, tmp_path):
    calls = []

    def plan(args):  # the pre-training's command "succeeds" and writes nothing: the step stays todo
        return [
            study.Step("pretrain x", ["python", "pretrain"], "todo", [], "pretrain"),
            study.Step("report", ["python", "report"], "always", ["pretrain x"], "report"),
        ]

    monkeypatch.setattr(study, "plan", plan)
    monkeypatch.setattr(study.subprocess, "run", lambda cmd: calls.append(cmd[1]) or study.subprocess.CompletedProcess(cmd, 0))
    try:
        study.run_local(study.Args(runs_dir=str(tmp_path / "elsewhere")))
        raise AssertionError("run_local went on")
    except SystemExit as e:
        message = str(e)
    assert (
        calls == ["pretrain"]
        and "succeeded but its output is not where the study looks" in message
        and str(tmp_path / "elsewhere") in message
    )
    assert "\n" not in message


@pytest.fixture(scope="module")
def smoke_clone(synthetic_data, tmp_path_factory):
    """A copy of the repository with the demo study's outputs, asked for the other scales' plans (--dry-run), then running the smoke
    study (SMOKE, the local launcher): the module's one local smoke study, for the clone test and the submitit comparison."""
    import hashlib
    import shutil

    root = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    clone = tmp_path_factory.mktemp("smoke") / "clone"
    shutil.copytree(
        root,
        clone,
        ignore=shutil.ignore_patterns(".git", ".venv*", "__pycache__", "wandb", "study_runs_*", "report_*", "runs"),
    )

    def digest():
        files = sorted(
            p
            for d in ("study_runs", "report")
            for p in glob.glob(str(clone / d / "**" / "*"), recursive=True)
            if os.path.isfile(p)
        )
        return {os.path.relpath(p, clone): hashlib.sha256(open(p, "rb").read()).hexdigest() for p in files}

    before = digest()
    dry_runs = {
        (scale, tuple(where)): run_script("study.py", "--scale", scale, "--dry-run", *where, cwd=clone)
        for scale in ("paper", "smoke")
        for where in ([], ["--runs-dir", "study_runs"])
    }  # its own folder, or pointed at the demo's runs
    proc = run_script("study.py", *SMOKE, "--data-dir", str(synthetic_data), cwd=clone)
    return {"clone": clone, "before": before, "after": digest(), "dry_runs": dry_runs, "proc": proc}


@pytest.mark.slow
def test_a_smoke_study_in_a_clone_with_the_demo_outputs_leaves_them_unchanged(smoke_clone):
    """A clone that holds the demo study: the other scales count none of its runs as done, and a smoke study writes only its own folders."""
    clone = smoke_clone["clone"]
    assert any("checkpoint.pt" in p for p in smoke_clone["before"])  # the demo study's outputs are there
    for (scale, where), proc in smoke_clone["dry_runs"].items():  # asked before the smoke study ran: nothing is done
        assert proc.returncode == 0, proc.stderr[-2000:]
        assert " steps, 0 done already" in proc.stdout and "\n[ 1/" in proc.stdout and " done    " not in proc.stdout, (
            scale,
            where,
            proc.stdout[:3000],
        )
    proc = smoke_clone["proc"]
    assert proc.returncode == 0, proc.stdout[-2000:] + proc.stderr[-2000:]
    assert (
        glob.glob(str(clone / "study_runs_smoke" / "*__study-c-gpt-multi-e0.05__*" / "checkpoint.pt"))
        and (clone / "report_smoke" / "tables.md").exists()
    )
    assert smoke_clone["after"] == smoke_clone["before"]  # byte for byte


def test_the_launcher_does_not_import_the_study():
    import ast

    tree = ast.parse(open(study_submitit.__file__).read())
    imported = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names} | {
        n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom)
    }
    assert "study" not in imported  # study.py hands the launcher what it needs: the import runs one way


def test_the_curve_goes_on_to_32_epochs_and_its_first_flat_budget_is_the_studys(tmp_path):
    """Validation CE down 2% or more from 8 to 16 epochs: not flat, so 32 is planned before any BC run of the curve exists. Until the curve
    settles, the study pre-trains at the largest budget the curve runs; once a doubling is flat, at that doubling's first budget."""
    runs = tmp_path / "runs"
    args = study.Args(runs_dir=str(runs), domains="hopper", tasks="pretrain,pretrain-budget,bc")
    epochs = lambda name: flag(commands(args)[name], "--epochs")  # noqa: E731
    # nothing measured: the largest the curve runs
    assert epochs("pretrain c-bert on all") == epochs("pretrain mtm on all") == "16"
    assert [n for n in commands(args) if n.startswith("pretrain c-bert budget")] == [
        "pretrain c-bert budget 4 epochs",
        "pretrain c-bert budget 8 epochs",
    ]

    def pretrain(e, val, stamp):
        cmd = study.pretrain_command(study.with_folders(args), "c-bert", "all", e)
        metrics = json.dumps({"step": 100, "val/loss": val}) + "\n"
        return fake_run(
            runs,
            f"all__study-c-bert-multi-e{e}__1__{stamp}",
            cmd,
            config={"total_steps": 100},
            **{"checkpoint.pt": b"x", "metrics.jsonl": metrics},
        )

    def bc(e, run, held_out, seeds, stamp):  # a finished BC run on that checkpoint, the curve's one seed or the study's three
        cmd = commands(args)[
            f"downstream_bc hopper budget {e} epochs: c-bert (all, full)"
            if seeds == 1
            else "downstream_bc hopper: c-bert (all, full)"
        ]
        cmd = cmd[: cmd.index("--checkpoint") + 1] + [str(run / "checkpoint.pt")] + cmd[cmd.index("--checkpoint") + 2 :]
        scores = {
            "domain": "hopper",
            "scores": [
                {"seed": s, "task": "standard", "held_out_mse": held_out if s == 1 else 1.0} for s in range(1, seeds + 1)
            ],
        }
        recorded = study.command_args(cmd) | {"num_steps": int(flag(cmd, "--num-steps"))}  # as the script records it
        fake_run(
            runs, f"hopper__x-e{e}__c-bert-full__1__{stamp}", cmd, **{"scores.json": json.dumps(scores | {"args": recorded})}
        )

    bc(4, pretrain(4, 3.80, 1), 0.105, 3, 2)  # the 4-epoch point's BC: seed 1 of a study run (3 seeds)
    bc(8, pretrain(8, 3.50, 3), 0.095, 1, 4)
    assert epochs("pretrain c-bert on all") == "16" and study.curve_flat(args, 4, 8) is False
    steps = {st.name: st for st in study.plan(args)}
    # recognised by what it ran: the study's run holds seed 1
    assert steps["downstream_bc hopper budget 4 epochs: c-bert (all, full)"].state == "done"
    sixteen = pretrain(16, 3.45, 5)  # -1.4%: CE alone cannot rule it flat; BC is not there, so the answer waits
    assert study.curve_flat(args, 8, 16) is None and "pretrain c-bert budget 32 epochs" not in commands(args)
    (sixteen / "metrics.jsonl").write_text(json.dumps({"step": 100, "val/loss": 3.40}) + "\n")  # -2.9%
    assert study.curve_flat(args, 8, 16) is False
    assert (
        epochs("pretrain c-bert on all") == epochs("pretrain c-gpt on all") == "32"
        and epochs("pretrain c-bert budget 16 epochs") == "16"
    )
    assert "pretrain c-bert budget 32 epochs" not in commands(args)  # the study's own run is the curve's 32
    bc(16, sixteen, 0.094, 1, 6)
    bc(32, pretrain(32, 3.39, 7), 0.093, 3, 8)  # -0.3% CE, -1.1% BC: 16 is flat
    assert study.curve_flat(args, 16, 32) is True
    assert (
        epochs("pretrain c-bert on all") == epochs("pretrain mtm on all") == "16"
        and epochs("pretrain c-bert budget 32 epochs") == "32"
    )
    assert study.plan(args)[[st.name for st in study.plan(args)].index("pretrain c-bert on all")].run == str(sixteen)


def test_a_domain_whose_budget_check_says_double_trains_its_transformers_twice_the_steps(tmp_path):
    """Issue 40: C-BERT full, seed 1, at twice the BC steps ends 5% or more below the study's run (seed 1 of it, unfinished, counts): that
    domain's transformer BC runs, and the MLP at the transformers' budget, take the doubled steps; another domain keeps the study's. Under 5%: not."""
    runs = tmp_path / "runs"
    args = study.Args(runs_dir=str(runs), domains="hopper,halfcheetah", tasks="pretrain,bc,bc-budget,sensor-protocol")
    first = commands(args)
    steps = lambda plan, name: flag(plan[name], "--num-steps")  # noqa: E731
    # nothing measured: the study's steps
    assert steps(first, "downstream_bc halfcheetah: c-bert (all, full)") == str(study.BC_STEPS)

    def seed1(name, held_out, stamp, finished):  # a run of that step whose seed 1 is measured
        cmd = first[name]
        record = {"scores": [{"seed": 1, "task": "standard", "held_out_mse": held_out}]}
        files = (
            {
                "scores.json": json.dumps(
                    record
                    | {"domain": "halfcheetah", "args": study.command_args(cmd) | {"num_steps": int(flag(cmd, "--num-steps"))}}
                )
            }
            if finished
            else {"seed1.json": json.dumps(record)}
        )
        return fake_run(
            runs,
            f"halfcheetah__x__c-bert-full__1__{stamp}",
            cmd,
            config={"args": study.command_args(cmd) | {"num_steps": int(flag(cmd, "--num-steps"))}},
            **files,
        )

    seed1("downstream_bc halfcheetah: c-bert (all, full)", 0.100, 1, finished=False)  # seeds 2-3 not run: its seed 1 is enough
    # -4%: the study's steps stand
    check = seed1("downstream_bc halfcheetah budget: c-bert (all, full)", 0.096, 2, finished=True)
    checkpoint = flag(first["downstream_bc halfcheetah: c-bert (all, full)"], "--checkpoint")
    assert [study.bc_held_out(str(runs), checkpoint, "halfcheetah", n) for n in (study.BC_STEPS, 2 * study.BC_STEPS)] == [
        0.100,
        0.096,
    ]  # both found
    assert study.bc_held_out(str(runs), checkpoint, "hopper") is None and not study.bc_doubled(
        args, study.BUDGETS["demo"], "halfcheetah", checkpoint
    )
    assert steps(commands(args), "downstream_bc halfcheetah: c-bert (all, full)") == str(study.BC_STEPS)
    (check / "scores.json").write_text((check / "scores.json").read_text().replace("0.096", "0.094"))  # -6%: twice the steps
    plan = {st.name: st for st in study.plan(args)}
    for name in (
        "downstream_bc halfcheetah: c-bert (all, full)",
        "downstream_bc halfcheetah: mtm (all, full)",
        "downstream_bc halfcheetah: mlp at the transformers' budget",
        "sensor mean halfcheetah: c-bert (all, full)",
    ):
        assert flag(plan[name].command, "--num-steps") == str(2 * study.BC_STEPS), name
        assert flag(plan[name].command, "--val-interval") == str(study.BC_STEPS // 15), name
    assert plan["downstream_bc halfcheetah: c-bert (all, full)"].state == "todo"  # the 6000-step run is not this step's
    # the MLP at its own budget: unchanged
    assert flag(plan["downstream_bc halfcheetah: mlp"].command, "--num-steps") == "20000"
    for name in (
        "downstream_bc hopper: c-bert (all, full)",
        "downstream_bc hopper: mlp at the transformers' budget",
        "downstream_bc hopper: scratch",
    ):
        assert flag(plan[name].command, "--num-steps") == str(study.BC_STEPS), name


def test_every_domain_gets_hoppers_table1_steps(tmp_path):
    """Issue 40: halfcheetah, walker2d and ant run hopper's Table 1 policies with hopper's recipe; only --domain and the MLP's tuned depth differ."""

    def strip(cmd):  # the command without the two flags that may differ
        return [
            x
            for i, x in enumerate(cmd)
            if x not in ("--domain", "--mlp-layers") and cmd[i - 1] not in ("--domain", "--mlp-layers")
        ]

    plan = {
        st.name: st for st in study.plan(study.Args(runs_dir=str(tmp_path / "runs"), domains="all", tasks="pretrain,bc,td3bc"))
    }
    kinds = (
        "downstream_bc {}: c-bert (all, full)",
        "downstream_bc {}: mtm (all, full)",
        "downstream_bc {}: mlp",
        "downstream_td3bc {}: mlp",
    )
    for kind in kinds:
        hopper = plan[kind.format("hopper")].command
        for domain in ("halfcheetah", "walker2d", "ant"):
            st = plan[kind.format(domain)]
            assert flag(st.command, "--domain") == domain and flag(st.command, "--seeds") == (
                "20" if kind == "downstream_bc {}: mlp" else "3"
            )
            assert (
                flag(st.command, "--num-eval-envs") == "16"
                and "--no-sensor-failure" not in st.command
                and "--no-dynamics-change" not in st.command
            )
            if "mlp" in kind and st.command[1] == "downstream_bc.py":
                assert flag(st.command, "--mlp-layers") == (
                    str(study.MLP_LAYERS[domain]) if domain in study.MLP_LAYERS else None
                )
            else:
                assert st.needs == plan[kind.format("hopper")].needs  # the same multi-domain checkpoints (none for the MLP)
            assert strip(st.command) == strip(hopper), (domain, kind)


def standard_scores_json(own, window=(), reference=0.1):
    """A finished downstream run's scores.json: seed k's standard-task score own[k - 1] (and with other actions in its windows,
    window[k - 1]), both references' standard-task score `reference`."""
    rows = lambda scores: [{"task": "standard", "variant": "standard", "seed": k, "score": x} for k, x in enumerate(scores, 1)]  # noqa: E731
    refs = {r: {"standard/standard": {"score": reference}} for r in ("zero_action", "dataset_mean_action")}
    return json.dumps({"scores": rows(own), "window_actions_scores": rows(window), "references": refs})


def test_a_transformers_td3bc_runs_on_hopper_first_and_elsewhere_once_it_clears_the_references(tmp_path):
    runs = tmp_path / "runs"
    args = study.Args(runs_dir=str(runs), domains="hopper,walker2d", tasks="pretrain,td3bc")
    for i, obj in enumerate(("c-bert", "mtm")):
        fake_pretrain(runs, commands(args)[f"pretrain {obj} on all"], 10, 10, stamp=100 + i)
    gate = "downstream_td3bc hopper: c-bert (all, full)"
    others = [
        f"downstream_td3bc {d}: {p} (all, full)" for d, p in (("hopper", "mtm"), ("walker2d", "c-bert"), ("walker2d", "mtm"))
    ]
    steps = {st.name: st for st in study.plan(args)}
    assert steps[gate].needs == ["pretrain c-bert on all"] and steps[gate].state == "todo"
    assert all(gate in steps[n].needs and steps[n].state == "todo" for n in others)
    assert steps["downstream_td3bc walker2d: mlp"].needs == []  # the raw MLP's TD3-BC waits for nothing
    # hopper's C-BERT scores 0.25 against the references' 0.1: less than TD3BC_MARGIN apart, the others are not run
    run = fake_run(
        runs, "hopper__gate__c-bert-full__1__1", steps[gate].command, **{"scores.json": standard_scores_json([0.25] * 3)}
    )
    steps = {st.name: st for st in study.plan(args)}
    assert steps[gate].state == "done" and all(steps[n].state == "blocked" and "0.250" in steps[n].note for n in others)
    (run / "scores.json").write_text(standard_scores_json([0.1 + study.TD3BC_MARGIN + 0.05] * 3))
    steps = {st.name: st for st in study.plan(args)}
    assert all(steps[n].state == "todo" for n in others)


def test_the_copycat_diagnostic_then_masked_past_actions_on_walker2d_and_where_it_shows_a_gap(tmp_path):
    runs = tmp_path / "runs"
    args = study.Args(runs_dir=str(runs), domains="hopper,walker2d", tasks="pretrain,bc,copycat")
    for i, obj in enumerate(("c-bert", "mtm")):
        fake_pretrain(runs, commands(args)[f"pretrain {obj} on all"], 10, 10, stamp=100 + i)
    cmds, policies, done = commands(args), {f"policy_seed{k}.pt": b"x" for k in (1, 2, 3)}, {}
    for d in ("hopper", "walker2d"):
        for p in ("c-bert (all, full)", "mlp"):
            folder = f"{d}__bc__{p.split()[0]}__1__{len(done)}"
            done[d, p] = fake_run(runs, folder, cmds[f"downstream_bc {d}: {p}"], **{"scores.json": "{}"}, **policies)
    steps = {st.name: st for st in study.plan(args)}
    for d in (
        "hopper",
        "walker2d",
    ):  # each saved C-BERT policy driven with the saved MLP's actions, or the dataset mean, in its windows
        for writer, source in (("mlp", str(done[d, "mlp"])), ("mean", "mean")):
            st = steps[f"copycat {writer} {d}: c-bert (all, full)"]
            assert st.command[-4:] == ["--load-model", str(done[d, "c-bert (all, full)"]), "--window-actions", source]
            assert "--no-sensor-failure" in st.command and "--no-dynamics-change" in st.command and st.state == "todo"
            assert (
                flag(st.command, "--exp-name").startswith(f"study-copycat-{writer}-bc-c-bert-")
                and study.check_kind(st.name) == "copycat"
            )
    # walker2d: C-BERT masked and dropped out, MTM masked, at once; hopper: masked once its diagnostic shows a gap
    walker = steps["downstream_bc walker2d past-actions mask: c-bert (all, full)"]
    bc = cmds["downstream_bc walker2d: c-bert (all, full)"]
    assert walker.needs == ["pretrain c-bert on all"] and walker.command[-2:] == ["--past-actions", "mask"]
    assert [c for c in walker.command[:-2] if not c.startswith("study-")] == [c for c in bc if not c.startswith("study-")]
    assert steps["downstream_bc walker2d past-actions dropout: c-bert (all, full)"].command[-2:] == [
        "--past-actions",
        "dropout",
    ]
    assert steps["downstream_bc walker2d past-actions mask: mtm (all, full)"].needs == ["pretrain mtm on all"]
    assert "downstream_bc hopper past-actions dropout: c-bert (all, full)" not in steps
    hopper = [f"downstream_bc hopper past-actions mask: {o} (all, full)" for o in ("c-bert", "mtm")]
    assert all("copycat mlp hopper: c-bert (all, full)" in steps[n].needs and steps[n].state == "todo" for n in hopper)
    diagnostic = steps["copycat mlp hopper: c-bert (all, full)"].command
    scores = {"scores.json": standard_scores_json([0.5, 0.6, 0.7], [0.55, 0.6, 0.65])}  # the MLP's actions: +0.05 at most
    run = fake_run(runs, "hopper__diagnostic__c-bert-full__1__9", diagnostic, **scores)
    steps = {st.name: st for st in study.plan(args)}
    assert all(steps[n].state == "blocked" and "0.050" in steps[n].note for n in hopper)
    (run / "scores.json").write_text(standard_scores_json([0.5, 0.6, 0.7], [0.5, 0.9, 0.7]))  # seed 2: +0.3
    steps = {st.name: st for st in study.plan(args)}
    assert all(steps[n].state == "todo" for n in hopper)
    # the diagnostic feeds the report's checks, not the paper's tables
    checks, report = steps["report checks"].command, steps["report"].command
    assert str(run) in checks[checks.index("--copycat-dirs") :] and str(run) not in report


def test_every_domain_gets_every_policy_and_elsewhere_table1s_sensor_protocols(tmp_path):
    tasks = "pretrain,bc,single-domain,sensor-protocol"
    steps = {st.name for st in study.plan(study.Args(runs_dir=str(tmp_path / "runs"), domains="hopper,ant", tasks=tasks))}
    for policy in ("c-bert (all, probe)", "c-bert (all, last-layer)", "c-bert (ant, full)", "scratch", "c-smart (all, full)"):
        assert f"downstream_bc ant: {policy}" in steps
    # outside the detail domains the sensor protocols read Table 1's saved policies alone
    assert {n.split(": ", 1)[1] for n in steps if n.startswith("sensor mean ant: ")} == set(study.SENSOR_ELSEWHERE)
    assert "sensor mean hopper: c-bert (all, probe)" in steps and "sensor mask hopper: c-bert (hopper, full)" in steps
