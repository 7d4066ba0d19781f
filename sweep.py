"""The paper's protocol in one command: tasks x reward recipes x seeds, on this machine or a SLURM cluster.

    python sweep.py --tasks lift --recipes sparse hire gcr --recipe-args "hire=--encoder pixel_patches" -- --cpu-scale
    python sweep.py --tasks stack_three threading --backend slurm --partition gpu --time-min 2880
    python sweep.py --tasks lift --backend sbatch-script            # writes ROOT/submit.sh and two array scripts
    python sweep.py --report                                        # table (Markdown, CSV) and figure (PNG)

Recipes are the RL scripts `{recipe}_dice_rl.py` beside this file (sparse, hire, gcr, ...). Every run has a
stable name `{task}__{recipe}__{seed}` and a fixed directory `--root/NAME` holding its checkpoint
(`checkpoint.pt`, replay segments beside it), its TensorBoard events (`--log-dir`) and its output
(`log.txt`), so a sweep can be re-invoked at any time: a finished run (its checkpoint reached its total
iterations) is skipped, a broken one (killed, preempted, timed out) continues from its last checkpoint with
`--resume`, a run that never wrote a checkpoint starts again. Arguments after `--` go to every RL run;
`--recipe-args RECIPE=ARGS` to one recipe's runs only.

Stages: first each task's prerequisites (the default dataset and base policy, made once per task through
the RL scripts' `prepare_prerequisites` by bc_pretrain.prepare: collect_demos.py, bc_pretrain.py), then the
RL runs.
- `--backend local` (default): a pool of `--workers` concurrent runs on this machine.
- `--backend slurm` (submitit): one job array per stage, the RL array depending on the prerequisites
  array (`afterok`); a preempted or timed-out job is requeued and continues from its checkpoint
  (submitit's checkpointing: `RLRun.checkpoint`). Without `--wait` it submits and returns.
- `--backend sbatch-script`: plain sbatch array scripts (and `submit.sh` chaining them) for clusters where
  submitit cannot run on the login node; each array task runs `python sweep.py ... --only NAME`.

`--report` reads the runs' `charts/success_rate` (report.py) and writes ROOT/report.md, report.csv and
success.png.
"""

import contextlib
import functools
import importlib.util
import io
import os
import shlex
import shutil
import signal
import subprocess
import sys
import threading
import time
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal, Optional

import tyro

HERE = Path(__file__).resolve().parent


@dataclass
class Args:
    tasks: tuple[str, ...] = ("lift",)
    """tasks (the TASKS table of the RL scripts)"""
    recipes: tuple[str, ...] = ()
    """reward recipes, i.e. RL scripts {recipe}_dice_rl.py (default: every one beside sweep.py)"""
    seeds: tuple[int, ...] = (1, 2, 3)
    """seeds; the paper averages its curves over 3"""
    root: str = "runs/sweep"
    """directory of the sweep: one subdirectory per run, the report and the scripts"""
    recipe_args: tuple[str, ...] = ()
    """extra flags of one recipe's runs, as RECIPE=ARGS (e.g. "hire=--encoder pixel_patches")"""
    backend: Literal["local", "slurm", "sbatch-script"] = "local"
    """where the runs go: this machine, SLURM through submitit, or plain sbatch array scripts"""
    workers: int = 1
    """local: runs at a time (each RL run needs ~1 GB per env worker; the 2-core machine: 1)"""
    dry_run: bool = False
    """print each run's state and command; run nothing"""
    report: bool = False
    """only write the report of the runs under --root (report.py)"""
    marks: tuple[int, ...] = ()
    """report: env-step marks of the table (default: 0 and quarters of the shortest run, rounded)"""
    metric: str = "success"
    """report: success, or a stage the runs log (e.g. stack_three's A_on_B; report.py --help)"""
    only: Optional[str] = None
    """run this one run (NAME) in the foreground, as the sbatch array tasks do"""
    only_prepare: Optional[str] = None
    """make this task's prerequisites in the foreground, as the sbatch prerequisites array does"""
    partition: Optional[str] = None
    """slurm: partition"""
    account: Optional[str] = None
    """slurm: account"""
    gpus_per_job: int = 1
    """slurm: GPUs per RL job (the prerequisites job gets the same)"""
    cpus_per_job: int = 10
    """slurm: CPU cores per job (the paper's 8 env workers plus the learner)"""
    mem_gb: int = 64
    """slurm: memory per job"""
    time_min: int = 24 * 60
    """slurm: time limit per job in minutes; a job that reaches it is requeued and resumes"""
    max_parallel: int = 0
    """slurm: at most this many array tasks at once (0: no limit)"""
    slurm_extra: tuple[str, ...] = ()
    """slurm: further sbatch options as KEY=VALUE (e.g. qos=high constraint=a100)"""
    cluster: Optional[str] = None
    """submitit cluster (default: slurm when sbatch is found); "local" runs the jobs here (tests)"""
    wait: bool = False
    """slurm: wait for the jobs and print their outcome (default: submit and return)"""


@dataclass
class Run:
    """One RL run of the grid."""

    task: str
    recipe: str
    seed: int
    root: Path
    argv: list = field(default_factory=list)  # the flags passed through to the RL script

    @property
    def name(self):
        return f"{self.task}__{self.recipe}__{self.seed}"

    @property
    def dir(self):
        return self.root / self.name

    @property
    def checkpoint(self):
        return self.dir / "checkpoint.pt"

    @property
    def script(self):
        return HERE / f"{self.recipe}_dice_rl.py"


class SweepError(ValueError):
    """A sweep that cannot run as given: the message says what to change."""


def available_recipes():
    return sorted(p.name[: -len("_dice_rl.py")] for p in HERE.glob("*_dice_rl.py"))


def parse_recipe_args(items, recipes):
    out = {r: [] for r in recipes}
    for item in items:
        recipe, sep, flags = item.partition("=")
        if not sep or recipe not in out:
            raise SweepError(
                f"--recipe-args {item!r}: give RECIPE=ARGS with RECIPE one of {', '.join(recipes)}"
            )
        out[recipe] += shlex.split(flags)
    return out


def expand(args, extra):
    """The grid: tasks x recipes x seeds, in that order, each run with its flags (extra, then its recipe's)."""
    recipes = list(args.recipes or sorted(available_recipes(), key=lambda r: (r != "sparse", r)))
    known = available_recipes()
    for r in recipes:
        if r not in known:
            raise SweepError(
                f"unknown recipe {r!r}: the RL scripts here are {', '.join(known)} (*_dice_rl.py)"
            )
    if not args.tasks or not args.seeds:
        raise SweepError("--tasks and --seeds need at least one value each")
    per_recipe = parse_recipe_args(args.recipe_args, recipes)
    root = Path(args.root)
    runs = [
        Run(t, r, s, root, [*extra, *per_recipe[r]]) for t in args.tasks for r in recipes for s in args.seeds
    ]
    names = [run.name for run in runs]
    if len(set(names)) != len(names):
        raise SweepError("a task, recipe or seed is given twice: every run needs its own name")
    return runs


def check_tasks(tasks):
    known = load_script(HERE / "sparse_dice_rl.py").TASKS  # the simulated tasks (the RL scripts' table)
    for t in tasks:
        if t not in known:
            raise SweepError(f"unknown task {t!r}: one of {', '.join(known)}")


def flag_value(argv, name):
    """The value of --name in argv (either spelling, `--x v` or `--x=v`), else None."""
    spellings = {f"--{name}", f"--{name.replace('-', '_')}"}
    value = None
    for i, a in enumerate(argv):
        key, eq, v = a.partition("=")
        if key in spellings:
            value = v if eq else (argv[i + 1] if i + 1 < len(argv) else None)
    return value


def run_state(run):
    """(state, iteration): "new" (no checkpoint), "done" (it reached its total iterations: the run's own,
    or --total-iterations among its flags), or "resume" (a checkpoint short of it)."""
    if not run.checkpoint.is_file():
        return "new", 0
    import torch

    try:
        ckpt = torch.load(run.checkpoint, map_location="cpu", weights_only=False)
        iteration, total = ckpt["iteration"], ckpt["meta"]["args"]["total_iterations"]
    except Exception as e:  # the RL scripts write checkpoints atomically: this is not one of theirs
        raise SweepError(
            f"{run.checkpoint} is not a readable RL checkpoint ({type(e).__name__}): move it away to restart {run.name}"
        ) from None
    wanted = flag_value(run.argv, "total-iterations")
    total = int(wanted) if wanted is not None else total
    return ("done" if iteration >= total else "resume"), iteration


def run_command(run, state):
    """The RL command of a run in its state: a new run writes its checkpoint and events into its directory;
    a resumed one continues its checkpoint (the script keeps the run's own settings and directory)."""
    cmd = [sys.executable, str(run.script)]
    if state == "resume":
        return cmd + ["--resume", str(run.checkpoint), *run.argv]
    cmd += ["--task", run.task, "--seed", str(run.seed), "--output", str(run.checkpoint)]
    return cmd + ["--log-dir", str(run.dir), *run.argv]


def clear_partial(run):
    """A run that never wrote a checkpoint starts again: its old events and replay segments would mix in."""
    for p in run.dir.glob("events.out.tfevents.*"):
        p.unlink()
    replay = run.dir / "checkpoint_replay"
    if replay.is_dir():
        for p in replay.iterdir():
            p.unlink()


def execute_run(run, proc_holder=None):
    """Run one RL run to its end in the foreground (skip, resume or start), its output appended to
    NAME/log.txt. Returns (name, outcome, return code)."""
    state, iteration = run_state(run)
    if state == "done":
        print(f"{run.name}: finished (iteration {iteration}), skipped", flush=True)
        return run.name, "skipped", 0
    run.dir.mkdir(parents=True, exist_ok=True)
    if state == "new":
        clear_partial(run)
    cmd = run_command(run, state)
    what = f"resuming at iteration {iteration}" if state == "resume" else "starting"
    print(f"{run.name}: {what} -> {run.dir / 'log.txt'}", flush=True)
    with open(run.dir / "log.txt", "a") as log:
        log.write(f"$ {shlex.join(cmd)}\n")
        log.flush()
        proc = subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=child_env())
        if proc_holder is not None:
            proc_holder.append(proc)
        try:
            rc = proc.wait()
        except BaseException:  # Ctrl-C, SIGTERM, an array task's requeue signal: stop the RL run too
            stop(proc)
            raise
    if rc != 0:
        lines = [x for x in (run.dir / "log.txt").read_text(errors="replace").splitlines() if x.strip()]
        print(f"{run.name}: failed (exit status {rc}): {lines[-1] if lines else ''}", flush=True)
        return run.name, "failed", rc
    print(f"{run.name}: finished", flush=True)
    return run.name, "finished", 0


def child_env():
    """The environment of the RL scripts and makers: submitit's jobs without GPUs set CUDA_VISIBLE_DEVICES to
    "", on which robosuite's EGL device lookup fails (int("")): such a value is dropped."""
    env = dict(os.environ)
    if env.get("CUDA_VISIBLE_DEVICES") == "":
        del env["CUDA_VISIBLE_DEVICES"]
    return env


def stop(proc, timeout=120):
    """Stop an RL process as Ctrl-C does: SIGTERM, which the RL scripts turn into KeyboardInterrupt (they
    close their env workers; the last checkpoint stays whole). Not SIGINT: a batch shell's background job,
    and the processes it starts, ignore it."""
    if proc.poll() is None:
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()


@functools.cache
def load_script(path):
    loaded = sys.modules.get(Path(path).stem)  # already imported (tests): the same module, not a second copy
    if loaded is not None and Path(getattr(loaded, "__file__", "")).resolve() == Path(path).resolve():
        return loaded
    spec = importlib.util.spec_from_file_location(Path(path).stem, path)
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # tyro reads the Args docstrings through inspect, which needs it registered
    spec.loader.exec_module(mod)
    return mod


def prepare_task(run, cwd=None):
    """A task's prerequisites, made by its first run's RL script with that run's flags (so --cpu-scale,
    --policy, --collect-args, --bc-args apply); the script's lock makes them once."""
    if cwd is not None:
        os.chdir(cwd)
    os.environ.clear()
    os.environ.update(child_env())  # the makers inherit it
    mod = load_script(run.script)
    args = mod.parse_args(["--task", run.task, *run.argv])
    mod.finalize_args(args)
    print(f"{run.task}: prerequisites (dataset, base policy) via {run.script.name}", flush=True)
    mod.prepare_prerequisites(args)
    return run.task


def first_runs(runs):
    """One run per task: the one whose script prepares that task."""
    out = {}
    for run in runs:
        out.setdefault(run.task, run)
    return list(out.values())


# ---------------------------------------------------------------- backends
def run_local(runs, workers):
    for run in first_runs(runs):
        if any(run_state(r)[0] != "done" for r in runs if r.task == run.task):
            prepare_task(run)
    procs, start, done = [], time.time(), []
    lock = threading.Lock()

    def one(run):
        result = execute_run(run, procs)
        with lock:
            done.append(result)
            elapsed, n = time.time() - start, len(done)
            eta = elapsed / n * (len(runs) - n)
            print(
                f"sweep: {n}/{len(runs)} runs | {elapsed / 60:.1f} min | ETA {eta / 60:.1f} min", flush=True
            )
        return result

    pool = ThreadPoolExecutor(max_workers=workers)
    try:
        results = list(pool.map(one, runs))
    except BaseException:  # Ctrl-C / SIGTERM: stop the runs; their last checkpoints resume them
        for p in procs:
            if p.poll() is None:
                p.send_signal(signal.SIGTERM)  # all at once, then wait for each
        for p in procs:
            stop(p)
        pool.shutdown(wait=False, cancel_futures=True)
        raise
    pool.shutdown()
    return results


class RLRun:
    """A submitit job: one RL run, re-entered after a requeue (then its checkpoint resumes it).

    submitit calls `checkpoint` when SLURM signals a preemption or the time limit: the RL process is stopped
    (its last periodic checkpoint stays whole), and a fresh RLRun of the same run is resubmitted; when it
    starts, execute_run finds the checkpoint and passes --resume."""

    def __init__(self, run, cwd):
        self.run, self.cwd, self.procs = run, cwd, []

    def __call__(self):
        os.chdir(self.cwd)
        name, outcome, rc = execute_run(self.run, self.procs)
        if outcome == "failed":
            raise RuntimeError(f"{name} failed (exit status {rc}); see {self.run.dir / 'log.txt'}")
        return name, outcome

    def checkpoint(self, *args, **kwargs):
        import submitit

        for p in self.procs:
            stop(p)
        return submitit.helpers.DelayedSubmission(RLRun(self.run, self.cwd))

    def __getstate__(self):  # the running process stays behind; a resubmission starts without one
        return dict(run=self.run, cwd=self.cwd, procs=[])


def slurm_parameters(args):
    extra = dict(item.split("=", 1) for item in args.slurm_extra)
    if args.account:
        extra["account"] = args.account
    params = dict(
        timeout_min=args.time_min,
        cpus_per_task=args.cpus_per_job,
        mem_gb=args.mem_gb,
        slurm_signal_delay_s=300,  # five minutes to stop the run before the limit; the requeue resumes it
        slurm_additional_parameters=extra,
    )
    if args.gpus_per_job:
        params["gpus_per_node"] = args.gpus_per_job
    if args.partition:
        params["slurm_partition"] = args.partition
    if args.max_parallel:
        params["slurm_array_parallelism"] = args.max_parallel
    return params


def run_slurm(runs, args):
    try:
        import submitit
    except ImportError:
        raise SweepError(
            "--backend slurm needs submitit: pip install submitit (or use --backend sbatch-script)"
        )
    if args.cluster is None and shutil.which("sbatch") is None:
        raise SweepError(
            "--backend slurm: no sbatch here (not a SLURM login node); use --backend local, "
            "--backend sbatch-script to write scripts for the cluster, or --cluster local to try the jobs here"
        )
    cwd = os.getcwd()
    # the jobs unpickle sweep.py's functions by module name: make it importable where they start
    os.environ["PYTHONPATH"] = os.pathsep.join(filter(None, [str(HERE), os.environ.get("PYTHONPATH")]))
    folder = Path(args.root) / "slurm" / "%j"
    executor = submitit.AutoExecutor(folder=folder, cluster=args.cluster)
    if executor.cluster == "slurm":
        executor.update_parameters(**slurm_parameters(args))
    else:
        executor.update_parameters(timeout_min=args.time_min)
    executor.update_parameters(name="sweep_prepare")
    pending = [r for r in runs if run_state(r)[0] != "done"]
    tasks = {r.task for r in pending}
    prep = [r for r in first_runs(runs) if r.task in tasks]
    # jobs pickle their callable by reference: from the module `sweep`, not from __main__ when run as a script
    jobs_module = importlib.import_module("sweep")
    as_module = lambda r: jobs_module.Run(r.task, r.recipe, r.seed, r.root, list(r.argv))  # noqa: E731
    with executor.batch():  # one job array per stage
        prep_jobs = [executor.submit(jobs_module.prepare_task, as_module(run), cwd) for run in prep]
    for job, run in zip(prep_jobs, prep):
        print(f"{run.task}: prerequisites job {job.job_id}", flush=True)
    if executor.cluster != "slurm":
        for job, run in zip(prep_jobs, prep):  # a local executor has no dependencies: wait for the stage
            try:
                job.result()
            except Exception:
                raise SweepError(
                    f"{run.task}: the prerequisites job failed; see {job.paths.stderr}"
                ) from None
    elif prep_jobs:
        deps = ":".join(sorted({j.job_id.split("_")[0] for j in prep_jobs}))
        extra = dict(slurm_parameters(args)["slurm_additional_parameters"], dependency=f"afterok:{deps}")
        executor.update_parameters(slurm_additional_parameters=extra)
    executor.update_parameters(name="sweep_rl")
    with executor.batch():
        jobs = [executor.submit(jobs_module.RLRun(as_module(run), cwd)) for run in pending]
    for job, run in zip(jobs, pending):
        print(f"{run.name}: job {job.job_id} -> {run.dir / 'log.txt'}", flush=True)
    for run in runs:
        if run not in pending:
            print(f"{run.name}: finished, skipped", flush=True)
    if args.wait or executor.cluster != "slurm":
        failed = 0
        for job, run in zip(jobs, pending):
            try:
                print(f"{run.name}: {job.result()[1]}", flush=True)
            except Exception:
                failed += 1
                print(f"{run.name}: failed; see {run.dir / 'log.txt'} and {job.paths.stderr}", flush=True)
        return failed
    return 0


PREPARE_TEMPLATE = """#!/bin/bash
# Prerequisites (dataset, base policy) of each task of the sweep; written by sweep.py --backend sbatch-script.
#SBATCH --job-name=sweep_prepare
#SBATCH --array=0-{last}
#SBATCH --output={logs}/prepare_%a_%j.out
{sbatch}
TASKS=({tasks})
cd {cwd}
exec {python} {sweep} {flags} --only-prepare "${{TASKS[$SLURM_ARRAY_TASK_ID]}}"{extra}
"""

RUNS_TEMPLATE = """#!/bin/bash
# The RL runs of the sweep, one array task each; written by sweep.py --backend sbatch-script. A task that is
# preempted or reaches its time limit is requeued (signal 5 min before the limit) and resumes its checkpoint;
# SIGTERM stops the run (a background job of a batch shell ignores SIGINT).
#SBATCH --job-name=sweep_rl
#SBATCH --array=0-{last}{parallel}
#SBATCH --output={logs}/rl_%a_%j.out
#SBATCH --requeue
#SBATCH --signal=B:USR1@300
{sbatch}
RUNS=({runs})
cd {cwd}
{python} {sweep} {flags} --only "${{RUNS[$SLURM_ARRAY_TASK_ID]}}"{extra} &
PID=$!
trap 'kill -TERM $PID; wait $PID; scontrol requeue "${{SLURM_ARRAY_JOB_ID}}_${{SLURM_ARRAY_TASK_ID}}"' USR1
wait $PID
wait $PID
"""

SUBMIT_TEMPLATE = """#!/bin/bash
# Submit the sweep: the RL array starts once every prerequisites task has succeeded.
set -e
PREPARE=$(sbatch --parsable {prepare})
sbatch --dependency=afterok:${{PREPARE%%;*}} {rl}
"""


def sbatch_lines(args):
    opts = dict(time=args.time_min, **{"cpus-per-task": args.cpus_per_job, "mem": f"{args.mem_gb}G"})
    if args.gpus_per_job:
        opts["gres"] = f"gpu:{args.gpus_per_job}"
    if args.partition:
        opts["partition"] = args.partition
    if args.account:
        opts["account"] = args.account
    opts.update(item.split("=", 1) for item in args.slurm_extra)
    return "\n".join(f"#SBATCH --{k}={v}" for k, v in opts.items())


def grid_flags(args):
    """The sweep.py flags that rebuild the same grid inside an array task."""
    flags = ["--root", args.root, "--tasks", *args.tasks, "--seeds", *map(str, args.seeds)]
    if args.recipes:
        flags += ["--recipes", *args.recipes]
    if args.recipe_args:
        flags += ["--recipe-args", *args.recipe_args]
    return flags


def write_sbatch_scripts(runs, args, extra):
    root = Path(args.root)
    root.mkdir(parents=True, exist_ok=True)
    common = dict(
        sbatch=sbatch_lines(args),
        logs=shlex.quote(str((root / "slurm").resolve())),
        cwd=shlex.quote(os.getcwd()),
        python=shlex.quote(sys.executable),
        sweep=shlex.quote(str(HERE / "sweep.py")),
        flags=shlex.join(grid_flags(args)),
        extra=f" -- {shlex.join(extra)}" if extra else "",
    )
    tasks = list(dict.fromkeys(r.task for r in runs))
    parallel = f"%{args.max_parallel}" if args.max_parallel else ""
    files = {
        "prepare.sbatch": PREPARE_TEMPLATE.format(last=len(tasks) - 1, tasks=shlex.join(tasks), **common),
        "rl.sbatch": RUNS_TEMPLATE.format(
            last=len(runs) - 1, parallel=parallel, runs=shlex.join(r.name for r in runs), **common
        ),
    }
    files["submit.sh"] = SUBMIT_TEMPLATE.format(
        prepare=shlex.quote(str((root / "prepare.sbatch").resolve())),
        rl=shlex.quote(str((root / "rl.sbatch").resolve())),
    )
    (root / "slurm").mkdir(exist_ok=True)
    for name, text in files.items():
        (root / name).write_text(text)
        (root / name).chmod(0o755)
    print(
        f"wrote {root / 'prepare.sbatch'}, {root / 'rl.sbatch'} ({len(runs)} runs); submit with: bash {root / 'submit.sh'}"
    )
    return [root / n for n in files]


# ---------------------------------------------------------------- entry point
def split_argv(argv):
    """sweep.py's own flags, and the RL flags after `--`."""
    if "--" in argv:
        i = argv.index("--")
        return argv[:i], argv[i + 1 :]
    return argv, []


def parse_args(argv):
    """tyro.cli(Args), with tyro's boxed parse error (a flag that does not parse, an unknown flag) turned into
    one `error: ...` line, exit status 2 as tyro's; --help unchanged."""
    captured = io.StringIO()
    try:
        with contextlib.redirect_stderr(captured):
            return tyro.cli(Args, args=argv)
    except SystemExit as e:
        text, message = captured.getvalue(), []
        for line in text.splitlines()[1:]:  # the box's first section is the message, the rest is help
            inner = line.strip().strip("│╰╯").strip()
            if not inner or inner.startswith("─"):
                break
            message.append(inner)
        if e.code in (0, None) or not message:  # --help, or a layout this does not know: tyro's own output
            sys.stderr.write(text)
            raise
        print(f"error: {' '.join(message)} (`python sweep.py --help` lists the flags)", file=sys.stderr)
        raise SystemExit(2) from None


def main(argv=None):
    own, extra = split_argv(sys.argv[1:] if argv is None else list(argv))
    args = parse_args(own)
    if args.report:
        import report

        return report.main(report.Args(root=args.root, marks=args.marks, metric=args.metric))
    if args.workers < 1:
        raise SweepError(f"--workers {args.workers}: must be >= 1")
    check_tasks(args.tasks)
    runs = expand(args, extra)
    if args.only_prepare is not None:
        match = [r for r in first_runs(runs) if r.task == args.only_prepare]
        if not match:
            raise SweepError(f"--only-prepare {args.only_prepare}: not a task of this sweep")
        prepare_task(match[0])
        return 0
    if args.only is not None:
        match = [r for r in runs if r.name == args.only]
        if not match:
            raise SweepError(
                f"--only {args.only}: not a run of this sweep ({', '.join(r.name for r in runs)})"
            )
        return 0 if execute_run(match[0])[1] != "failed" else 1
    if args.dry_run:
        for run in runs:
            state, it = run_state(run)
            print(
                f"{run.name}: {state}{f' at iteration {it}' if state == 'resume' else ''}: "
                f"{shlex.join(run_command(run, state))}"
            )
        return 0
    if args.backend == "sbatch-script":
        write_sbatch_scripts(runs, args, extra)
        return 0
    if args.backend == "slurm":
        return 1 if run_slurm(runs, args) else 0
    results = run_local(runs, args.workers)
    failed = [name for name, outcome, _ in results if outcome == "failed"]
    print(
        f"sweep: {len(results) - len(failed)}/{len(results)} runs finished or skipped"
        + (f"; failed: {', '.join(failed)} (re-invoke the sweep to resume them)" if failed else "")
    )
    return 1 if failed else 0


if __name__ == "__main__":
    signal.signal(signal.SIGTERM, signal.default_int_handler)  # SIGTERM stops the sweep as Ctrl-C does
    try:
        sys.exit(main())
    except (SweepError, ValueError) as e:
        sys.exit(f"error: {e}")
    except KeyboardInterrupt:
        sys.exit(
            "interrupted: the runs stopped; re-invoke the same sweep to resume them from their checkpoints"
        )
