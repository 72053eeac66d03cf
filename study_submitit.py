"""study.py's submitit launcher: every step that is not done becomes its own job (SLURM where sbatch exists, submitit's local
executor elsewhere), submitted once the steps it needs are done; `python study.py --launcher submitit` uses it.

A job plans the study again where it runs (so it names the checkpoint its pre-training wrote), runs its step's command line,
and records when it started and ended; on preemption or the time limit it stops the command with Ctrl-C and is requeued.
This module does not import study.py: study.py hands it the plan, the job command builder and the output check (the jobs
unpickle those functions by reference to the study module).
"""

import fcntl
import glob
import json
import os
import signal
import subprocess
import time


def slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


class StepJob:
    """One study step as a submitit job: plans again where it runs (the checkpoints it needs exist by then),
    prints and runs the step's command line, and records when it started and ended. On preemption or the
    time limit it stops the command with Ctrl-C (a pre-training saves its checkpoint) and asks to be
    requeued; the requeued job resumes (submitit's checkpointing protocol)."""

    def __init__(self, args, name: str, cwd: str, study, gpus=None):
        """`study`: (plan, job_command, missing_output) of study.py; gpus: the local executor's share."""
        self.args, self.name, self.cwd, self.study, self.gpus, self._proc = args, name, cwd, study, gpus, None

    def __getstate__(self):  # the running process does not travel with a requeued job
        return {k: v for k, v in self.__dict__.items() if k != "_proc"} | {"_proc": None}

    def __call__(self):
        os.chdir(self.cwd)
        plan, job_command, missing_output = self.study
        step = next(s for s in plan(self.args) if s.name == self.name)
        cmd = job_command(step, getattr(self.args, step.stage).gpus if self.gpus is None else len(self.gpus))
        import submitit

        record = {
            "name": self.name,
            "command": " ".join(cmd[1:]),
            "start": time.time(),
            "job_id": submitit.JobEnvironment().job_id,
        }
        print(f"[{self.name}]\n$ {record['command']}", flush=True)
        env = os.environ if self.gpus is None else dict(os.environ, CUDA_VISIBLE_DEVICES=",".join(map(str, self.gpus)))
        # Ctrl-C must reach the command even where this job inherited it ignored (a study started with `nohup ... &`)
        self._proc = subprocess.Popen(cmd, env=env, preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL))
        record.update(returncode=self._proc.wait(), end=time.time())
        os.makedirs(os.path.join(self.args.log_dir, "steps"), exist_ok=True)
        with open(os.path.join(self.args.log_dir, "steps", slug(self.name) + ".json"), "w") as f:
            json.dump(record, f)
        if record["returncode"] != 0:
            raise RuntimeError(f"step {self.name!r} failed with exit code {record['returncode']}: {record['command']}")
        if problem := missing_output(self.args, self.name):  # a failed job: the launcher does not submit it again
            raise RuntimeError(problem)
        return record

    def checkpoint(self):
        import submitit

        if self._proc is not None and self._proc.poll() is None:
            self._proc.send_signal(signal.SIGINT)  # a pre-training writes its checkpoint on Ctrl-C
            try:
                self._proc.wait(timeout=120)
            except subprocess.TimeoutExpired:
                self._proc.kill()
        return submitit.helpers.DelayedSubmission(StepJob(self.args, self.name, self.cwd, self.study, self.gpus))


def job_alive(executor, job_id: str) -> bool:
    """Is a job that an earlier submission claimed still queued or running?"""
    if executor.cluster == "slurm":
        import submitit

        return submitit.SlurmJob(folder=executor.folder, job_id=job_id).state in (
            "PENDING",
            "RUNNING",
            "REQUEUED",
            "CONFIGURING",
            "COMPLETING",
            "SUSPENDED",
            "RESIZING",
            "UNKNOWN",
        )
    try:
        os.kill(int(job_id), 0)  # local jobs: the controller process
        return True
    except (OSError, ValueError):
        return False


def local_gpus() -> list:
    """This machine's GPUs, for the local executor (CUDA_VISIBLE_DEVICES is not read: jobs get indices)."""
    try:
        return list(range(subprocess.run(["nvidia-smi", "-L"], capture_output=True, text=True).stdout.count("GPU ")))
    except OSError:
        return []


def launch_submitit(args, plan, job_command, missing_output):
    """Submit each step that is not done once the steps it needs are done, at most `max_jobs` at a time; report
    failures with their log and command, never start a failed step's dependents, and let the rest go on. `plan(args)` lists the
    study's steps, `job_command(step, gpus)` is what a job of a step runs, `missing_output(args, name)` checks a step that succeeded."""
    import submitit

    os.makedirs(os.path.join(args.log_dir, "claims"), exist_ok=True)
    # the jobs unpickle study_submitit.StepJob and study.Args: they must find these modules
    here = os.path.dirname(os.path.abspath(__file__))
    os.environ["PYTHONPATH"] = os.pathsep.join([here] + [p for p in os.environ.get("PYTHONPATH", "").split(os.pathsep) if p])
    executor = submitit.AutoExecutor(
        folder=os.path.join(args.log_dir, "%j"), cluster=None if args.cluster == "auto" else args.cluster
    )
    extra = dict(kv.split("=", 1) for kv in args.slurm_extra)
    gpus = local_gpus() if executor.cluster != "slurm" else []  # local jobs get GPUs of their own, never one another's
    limit = args.max_jobs or (2 if executor.cluster != "slurm" and not gpus else 0)
    busy = {}  # local job -> its GPUs
    names = [step.name for step in plan(args)]
    running, failed, skipped, elsewhere, submitted = {}, {}, set(), {}, 0
    print(
        f"submitit ({executor.cluster}): {len(names)} steps, at most {limit or 'any number of'} jobs at a time; logs in {args.log_dir}/"
    )
    while True:
        steps = {step.name: step for step in plan(args)}
        for name, job in list(running.items()):
            if job.done():
                del running[name]
                busy.pop(name, None)
                try:
                    job.result()
                    print(f"done    {name}  (job {job.job_id})", flush=True)
                except Exception as e:  # noqa: BLE001 - submitit raises the job's error, whatever it was
                    failed[name] = job
                    print(
                        f"FAILED  {name}  (job {job.job_id})\n        log: {job.paths.stdout} and {job.paths.stderr}\n"
                        f"        command: {' '.join(steps[name].command[1:])}\n        {str(e).strip().splitlines()[-1] if str(e).strip() else ''}",
                        flush=True,
                    )
        outputs = [
            p
            for pattern in ("*/zeroshot.json", "*/scores.json", "*/metrics.jsonl")
            for p in glob.glob(os.path.join(args.runs_dir, pattern))
        ]

        def fresh(name):  # a report written after every run output it reads
            report = os.path.join(args.report_dir, name)
            return os.path.exists(report) and all(os.path.getmtime(report) >= os.path.getmtime(p) for p in outputs)

        fresh_reports = {"report": fresh("tables.md"), "report checks": fresh("checks.md")}
        elsewhere = {
            n: j for n, j in elsewhere.items() if job_alive(executor, j)
        }  # claimed by another submission, still running
        done = {
            n
            for n, step in steps.items()
            if (step.state == "done" or fresh_reports.get(n)) and n not in running and n not in elsewhere
        }
        waiting = False
        with open(os.path.join(args.log_dir, "claims", ".lock"), "w") as lock:
            fcntl.flock(lock, fcntl.LOCK_EX)  # one submission at a time decides what to claim
            for name in names:
                needs = steps[name].needs
                if name in done or name in running or name in failed or name in skipped or name in elsewhere:
                    waiting |= name in elsewhere
                    continue
                if steps[name].state == "blocked":  # it cannot run from this checkout (study.py says why)
                    skipped.add(name)
                    print(f"skipped {name}: {steps[name].note}", flush=True)
                    continue
                if any(d in failed or d in skipped for d in needs):
                    skipped.add(name)
                    print(f"skipped {name}: it needs {', '.join(d for d in needs if d in failed or d in skipped)}", flush=True)
                    continue
                waiting = True
                if not all(d in done for d in needs) or (limit and len(running) >= limit):
                    continue
                claim = os.path.join(args.log_dir, "claims", slug(name) + ".json")
                if os.path.exists(claim) and job_alive(executor, json.load(open(claim))["job_id"]):
                    elsewhere[name] = json.load(open(claim))["job_id"]
                    print(f"running elsewhere {name} (job {elsewhere[name]}): waiting for it", flush=True)
                    continue
                res = getattr(args, steps[name].stage)
                gpu_args = {"gpus_per_node": res.gpus}
                if executor.cluster != "slurm":
                    free = [g for g in gpus if all(g not in used for used in busy.values())]
                    if gpus and res.gpus and len(free) < min(res.gpus, len(gpus)):
                        continue  # waits for GPUs
                    busy[name] = free[: min(res.gpus, len(gpus))]
                    gpu_args = {"gpus_per_node": 0}  # the job hands its GPUs to the step itself (CUDA_VISIBLE_DEVICES)
                executor.update_parameters(
                    name=f"pasta-{slug(name)}"[:64],
                    timeout_min=int(res.hours * 60),
                    cpus_per_task=res.cpus,
                    mem_gb=res.mem_gb,
                    slurm_partition=args.slurm_partition,
                    slurm_additional_parameters=extra,
                    **gpu_args,
                )
                job = executor.submit(StepJob(args, name, os.getcwd(), (plan, job_command, missing_output), busy.get(name)))
                with open(claim, "w") as f:
                    json.dump({"job_id": job.job_id, "cluster": executor.cluster, "submitted": time.time()}, f)
                running[name] = job
                submitted += 1
                print(f"submit  {name}  (job {job.job_id})", flush=True)
        if not running and not waiting:
            break
        time.sleep(args.poll_seconds)
    left = [n for n in names if n not in done]
    print(
        f"submitted {submitted} jobs; {len(failed)} failed, {len(skipped)} not started because a step they need failed"
        + (f"; not done: {', '.join(left)}" if left else "; every step is done")
    )
    return 1 if failed else 0
