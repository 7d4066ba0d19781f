"""A light mutation check: plant known bugs one at a time and run the tests that must catch each.

    python benchmarks/mutants.py              # every mutant (about 7 minutes on 2 CPU cores)
    python benchmarks/mutants.py --only 1 4   # some of them, by number

Each entry is (file, original text, mutant text, test selection, what the bug does). The repository's
tracked files are copied to a temporary directory once; for each mutant the original text (which must
occur exactly once) is replaced, the selected tests run there with this Python, and the file is restored.
A mutant is *killed* when the selection fails, *survived* when it passes; the selection is first run on
the unmodified copy, and a mutant must still compile, so a killed mutant is a test that fails for the
planted bug; a selection that runs past --timeout counts as a timeout, not a kill. Exit status 1 when
any mutant survives or times out, or any entry no longer matches its file. Not part of the default test run.
"""

import argparse
import shlex
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


@dataclass(frozen=True)
class Mutant:
    file: str
    original: str
    mutant: str
    tests: str
    bug: str


def T(path):  # noqa: N802 - short helper for test ids
    return f"tests/{path}"


LOOP_ADD = "            return (s, chunk, r, terminated | truncated, None), r"
LOOP_ADD_BAD = "            return (s, chunk, r, terminated, None), r"
MUTANTS = [
    # ---- wiring between tested functions (the cases that once survived)
    Mutant("sparse_dice_rl.py", LOOP_ADD, LOOP_ADD_BAD,
           T("test_sparse_dice_rl.py::test_train_loop_stores_timeouts_as_done"),
           "replay stores terminated, not done: timeouts bootstrap, windows cross episodes"),
    Mutant("hire_dice_rl.py", LOOP_ADD, LOOP_ADD_BAD,
           T("test_hire_dice_rl.py::test_hire_train_loop_stores_timeouts_as_done"), "same, in HiRE's loop"),
    Mutant("gcr_dice_rl.py", LOOP_ADD, LOOP_ADD_BAD,
           T("test_gcr_dice_rl.py::test_gcr_train_loop_stores_timeouts_as_done"), "same, in GCR's loop"),
    Mutant("sparse_dice_rl.py", "torch.arange(args.batch_size, device=device) < args.batch_size - n_exp",
           "torch.arange(args.batch_size, device=device) >= n_exp",
           T("test_sparse_dice_rl.py::test_batch_online_mask_is_the_rows_provenance"),
           "the last rows marked online: the actor's Q term sees expert rows"),
    Mutant("real_yam.py",
           "            robot.arm.command(safe_command(q_l, q_f, limits, robot.kinematics.ee_pos)[0])",
           "            robot.arm.command(q_l)",
           T("test_real_yam_robot.py::test_teleop_sends_only_filtered_commands"),
           "syncing sends the leader's joints unfiltered"),
    Mutant("real_yam.py",
           '        events += [f"step {i}: {e}" for e in ev]\n        robot.arm.command(q_cmd)',
           '        events += [f"step {i}: {e}" for e in ev]\n        robot.arm.command(q_l)',
           T("test_real_yam_robot.py::test_teleop_sends_only_filtered_commands"),
           "teleop recording sends the leader's joints unfiltered"),
    Mutant("bc_pretrain.py", "x = x + (grid[k + 1] - grid[k]) * self.network(x, grid[k].expand(b), s)",
           "x = x + (grid[k + 1] - grid[k]) * self.network(x, grid[k + 1].expand(b), s)",
           T("test_bc_pretrain.py::test_flow_sampler_evaluates_each_step_at_its_start"),
           "flow sampler evaluates the field at the end of each step"),
    Mutant("bc_pretrain.py", "policy.network(x_t, t, s), a - noise)", "policy.network(x_t, t, s), noise - a)",
           T("test_bc_pretrain.py::test_training_losses_match_the_formulas"), "flow-matching target sign flipped"),
    Mutant("hire_dice_rl.py", "[1.0 - pos_online_weight, pos_online_weight],",
           "[pos_online_weight, 1.0 - pos_online_weight],",
           T("test_hire_dice_rl.py::test_potential_matches_float64_loop"), "the B+ mixture weights swapped (rho)"),
    Mutant("gcr_dice_rl.py", "    vip_gamma: float = 0.98", "    vip_gamma: float = 0.95",
           T("test_gcr_dice_rl.py::test_defaults_are_the_papers"), "VIP's discount default changed"),
    Mutant("sparse_dice_rl.py", "    tau: float = 0.01", "    tau: float = 0.005",
           T("test_sparse_dice_rl.py::test_defaults_are_the_papers"), "Polyak rate default changed"),
    # ---- our own: the train loop, the replay, recipes, safety and storage, the demo writer, the tasks
    Mutant("sparse_dice_rl.py", "done = terminated | truncated  #", "done = terminated  #",
           T("test_sparse_dice_rl.py::test_train_loop_stores_timeouts_as_done"), "a timeout is not a done"),
    Mutant("hire_dice_rl.py", "            self.recent.append(float(terminated[i]))", "            self.recent.append(float(done[i]))",
           T("test_hire_dice_rl.py::test_hire_train_loop_stores_timeouts_as_done"),
           "timeouts counted as successes: w_dense = 1 - SR collapses"),
    Mutant("hire_dice_rl.py", "self.w_dense = 1.0 - float(np.mean(recent)) if recent else 1.0",
           "self.w_dense = float(np.mean(recent)) if recent else 1.0",
           T("test_hire_dice_rl.py") + " -k 'recipe or shaping or shaped'", "w_dense = SR instead of 1 - SR"),
    Mutant("hire_dice_rl.py", "return ((n_step - 1) * chunk_len + 1) / (n_step * chunk_len), gamma**chunk_len",
           "return 1.0 / chunk_len, gamma**chunk_len",
           T("test_release_magnitudes.py") + " -k n_step_shaping", "the release's shaping weight divided by T_a again"),
    Mutant("gcr_dice_rl.py", "        return self.gcr.expert_reward(r_sparse)", "        return np.asarray(r_sparse, np.float32)",
           T("test_gcr_dice_rl.py") + " -k 'reward_formula or expert_chunks'", "expert chunks not scaled by 10 like online ones"),
    Mutant("sparse_dice_rl.py", "expert_replay.sample(n_exp, args.n_step, args.gamma, rng, closed=True)",
           "expert_replay.sample(n_exp, args.n_step, args.gamma, rng, closed=False)",
           T("test_sparse_dice_rl.py::test_batch_online_mask_is_the_rows_provenance"),
           "the demos' last chunks (their successes) never sampled"),
    Mutant("sparse_dice_rl.py", 'chunk_noises(args.seed, batch["nid_next"], pick)', 'chunk_noises(args.seed, batch["nid"], pick)',
           T("test_sparse_dice_rl.py::test_base_action_cache_and_fresh_noises_give_the_same_losses"),
           "the critic target regenerates the noises of s, not of s'"),
    Mutant("sparse_dice_rl.py", "first = max([lo] + [seg[2] for seg in segments])", "first = lo",
           T("test_sparse_dice_rl.py") + " -k segments", "every save rewrites the whole replay"),
    Mutant("sparse_dice_rl.py", "(0x9E3779B9, 0xBB67AE85)", "(0x9E3779B9, 0xBB67AE86)",
           T("test_sparse_dice_rl.py") + " -k philox", "a Philox key-schedule constant off by one"),
    Mutant("sparse_dice_rl.py", "disc = np.where(alive, disc * gamma, disc)", "disc = disc * gamma",
           T("test_sparse_dice_rl.py::test_n_step_windows_match_slow_reference"),
           "the discount keeps shrinking after a done"),
    Mutant("hire_dice_rl.py", "torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), tau)",
           "torch._foreach_lerp_(list(target.parameters()), list(source.parameters()), 1 - tau)",
           T("test_shared_blocks.py"), "HiRE's copy of Polyak averaging moves the target by 1 - tau"),
    Mutant("collect_demos.py", "    dones[-1] = 1\n", "",
           T("test_demos.py::test_convert_robosuite_raw_demos"), "a converted demo that ends without success has no final done"),
    Mutant("collect_demos.py", "success[1:].astype(np.float64), dones, model_xml", "success[:-1].astype(np.float64), dones, model_xml",
           T("test_demos.py::test_layout_is_robomimic"), "rewards r(s) instead of r(s')"),
    Mutant("collect_demos.py", "n_valid = int(round(valid_fraction * len(self.names)))", "n_valid = 0",
           T("test_demos.py::test_layout_is_robomimic"), "no validation split"),
    Mutant("collect_demos.py", "\n                check_object_geometry(env, ours, model_xml, demo, args.convert, args.use_model_file)\n", "\n",
           T("test_demos.py::test_convert_reports_geom_names_and_refuses_other_geometry"),
           "--convert replays files of another task build silently"),
    Mutant("real_yam.py", "    capped = cap_joint_step(q6, q_now7[:6], limits)", "    capped = q6",
           T("test_real_yam_robot.py") + " -k safe_command", "the safety filter no longer caps the step"),
    Mutant("real_yam.py", '        arrays["label"] = np.array(str(label))', '        arrays["label"] = np.array("success")',
           T("test_real_yam_robot.py") + " -k 'store or teleop'", "every stored episode labelled a success"),
    Mutant("robosuite_tasks.py", "< self.tripod.ring_size[1])", "< self.tripod.ring_size[0])",
           T("test_mimicgen_tasks.py") + " -k threading_success", "threading's success radius is the ring's thickness"),
    Mutant("robosuite_tasks.py", "return _relative_pose(*self._gripper_pose(), self._obj_pos(key), self._obj_mat(key))[what]",
           "return _relative_pose(self._eef_xpos, self._eef_mat(), self._obj_pos(key), self._obj_mat(key))[what]",
           T("test_mimicgen_tasks.py") + " -k object_state", "object poses in the grip-site frame, not the eef observations'"),
    Mutant("robosuite_tasks.py", 'PIECE_2_PATTERN = [_SLOT3, _SLOT3, _FULL3, _KNOB3]', 'PIECE_2_PATTERN = [_SLOT3, _FULL3, _FULL3, _KNOB3]',
           T("test_mimicgen_tasks.py") + " -k objects", "piece_2's slot one layer shallower"),
    Mutant("bc_pretrain.py", "{**CPU_SCALE, **CPU_SCALE_TASKS.get(args.task, {})}.items()", "CPU_SCALE.items()",
           T("test_bc_pretrain.py") + " -k cpu_scale", "--cpu-scale trains stack_three's dead base policy"),
    Mutant("collect_demos.py", "self.reached[name] |= holds", "self.reached[name] = holds",
           T("test_tasks.py") + " -k stage", "a stage counts only if it holds at the episode's last step"),
    Mutant("hire_dice_rl.py", "(gamma * (1 - done) * phi_next - phi)", "(gamma * phi_next - phi)",
           T("test_hire_dice_rl.py") + " -k end_state", "Phi of the episode's end state enters: a bonus for looking successful"),
    Mutant("hire_dice_rl.py", "if sum(w for _, w in parts) <= 0:", "if False:",
           T("test_hire_dice_rl.py") + " -k kappa_neg_defaults", "rho = 1 before the first success: B+ empty, Phi's success term 0"),
    # ---- the release's effective magnitudes (issue 34) and the GPU start-up (issue 33)
    Mutant("sparse_dice_rl.py", "    loss_bc = (mu**2).mean()", "    loss_bc = (mu**2).sum(-1).mean()",
           T("test_release_magnitudes.py") + " -k actor_loss", "the BC term sums the 56 chunk elements (56x tighter)"),
    Mutant("sparse_dice_rl.py", "    loss_q = -(q * w).mean() / q_abs", "    loss_q = -(q * w).sum() / w.sum() / q_abs",
           T("test_release_magnitudes.py") + " -k actor_loss", "the Q term loses the online fraction"),
    Mutant("hire_dice_rl.py", 'terminal_potential: Literal["zero", "keep"] = "keep"', 'terminal_potential: Literal["zero", "keep"] = "zero"',
           T("test_release_magnitudes.py") + " -k defaults", "the terminal potential dropped by default"),
    Mutant("hire_dice_rl.py", "self.eval_frames = args.neg_frames_per_failure if args.eval_feeds_buffers else 0",
           "self.eval_frames = 0", T("test_release_magnitudes.py") + " -k 'evaluation and not base_policy'",
           "evaluation episodes feed no buffer"),
    Mutant("hire_dice_rl.py", "endings = recorder.endings(results) if self.recipe.eval_frames else []", "endings = []",
           T("test_release_magnitudes.py") + " -k base_policy_evaluation",
           "the loop never hands the evaluation's endings over: B- empty at the first update"),
    Mutant("hire_dice_rl.py", '"neg_capacity": (128, {"tool_hang": 1024})', '"neg_capacity": (128, {})',
           T("test_release_magnitudes.py") + " -k defaults", "tool_hang's B- holds 128 frames, not the release's 1024"),
    Mutant("sparse_dice_rl.py", '"base_action_cache": (False, {}),', '"base_action_cache": (True, {}),',
           T("test_release_magnitudes.py") + " -k defaults", "the base-action cache on at paper scale"),
    Mutant("sparse_dice_rl.py", '        device = torch.device("cuda", torch.cuda.current_device())', "        pass",
           T("test_cuda_startup.py"), "--device cuda stays unindexed: set_device refuses it on a GPU"),
    Mutant("sparse_dice_rl.py", 'groups = [g | {"fused": fused} for g in d[k]["param_groups"]] if "optim"',
           'groups = d[k]["param_groups"] if "optim"',
           T("test_device.py") + " -k fused", "a CPU checkpoint resumed on CUDA drops fused Adam"),
    # issue 34, item 6: chunk starts
    Mutant("sparse_dice_rl.py", '"chunk_starts": ("every-step", {}),', '"chunk_starts": ("per-chunk", {}),',
           T("test_chunk_starts.py") + " -k paper_scale", "paper scale stores one chunk start per executed chunk"),
    Mutant("sparse_dice_rl.py", 'lanes = CHUNK if args.chunk_starts == "every-step" else 1  # replay',
           'lanes = 1  # replay', T("test_sparse_dice_rl.py") + " -k every_step",
           "--chunk-starts every-step stores one chunk start per executed chunk"),
    Mutant("sparse_dice_rl.py", 'hole[held], out_done[held] = self.pending["hole"][held], True',
           "hole[held], out_done[held] = True, True", T("test_chunk_starts.py") + " -k own_chunk",
           "an episode's last starts are dropped"),
    Mutant("sparse_dice_rl.py", "out_a[:, j] = np.concatenate([self.prev_a[:, j * A :], chunk[:, : j * A]], 1)",
           "out_a[:, j] = chunk", T("test_chunk_starts.py") + " -k own_chunk",
           "a lane's chunk stores the executed chunk's actions, not its own"),
    Mutant("hire_dice_rl.py", "            if i % self.lanes:\n                continue\n", "",
           T("test_chunk_starts.py") + " -k lane_zero", "every lane feeds B+_on and B- (each frame 8 times)"),
]  # fmt: skip


def copy_repo(dst):
    """The repository's tracked and untracked-but-not-ignored files, copied to dst."""
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard"], cwd=ROOT, capture_output=True, text=True, check=True
    ).stdout.split()
    for f in files:
        src = ROOT / f
        if src.is_file():
            (dst / f).parent.mkdir(parents=True, exist_ok=True)
            shutil.copy2(src, dst / f)


def run_tests(copy, selection, timeout):
    """rc of pytest on the selection in the copy, None on timeout (no shell between: a timeout or an
    interrupt kills pytest itself, not a shell that would leave it running)."""
    cmd = [sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *shlex.split(selection)]
    try:
        return subprocess.run(cmd, cwd=copy, capture_output=True, timeout=timeout).returncode
    except subprocess.TimeoutExpired:
        return None


def stop_on_sigterm(signum, frame):
    """SIGTERM (a batch system's stop) ends the run like Ctrl-C: the temporary copy is removed."""
    raise SystemExit(128 + signum)


def main():
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--only", type=int, nargs="*", help="mutant numbers (1-based) to run")
    parser.add_argument("--timeout", type=int, default=600, help="seconds per test run")
    args = parser.parse_args()
    signal.signal(signal.SIGTERM, stop_on_sigterm)
    chosen = [(i, m) for i, m in enumerate(MUTANTS, 1) if not args.only or i in args.only]
    with tempfile.TemporaryDirectory(prefix="mutants-") as tmp:
        copy = Path(tmp)
        copy_repo(copy)
        selections = sorted({m.tests for _, m in chosen})
        start = time.time()
        baseline = [run_tests(copy, s, args.timeout) for s in selections]
        broken = [s for s, rc in zip(selections, baseline) if rc != 0]  # None (timeout) included
        print(
            f"baseline: {len(selections) - len(broken)}/{len(selections)} selections pass ({time.time() - start:.0f} s)"
        )
        if broken:
            sys.exit(f"error: these selections fail without any mutant, fix them first: {broken}")
        killed = survived = stale = timeouts = 0
        for i, m in chosen:
            path = copy / m.file
            text = path.read_text()
            if text.count(m.original) != 1:
                stale += 1
                print(
                    f"[{i:2d}/{len(MUTANTS)}] STALE    {m.file}: the original text occurs {text.count(m.original)} times"
                )
                continue
            path.write_text(text.replace(m.original, m.mutant))
            try:  # a mutant that does not compile would be "killed" by any test: it is a broken entry
                compile(path.read_text(), str(path), "exec")
            except SyntaxError as e:
                path.write_text(text)
                stale += 1
                print(f"[{i:2d}/{len(MUTANTS)}] INVALID  {m.file}: the mutant does not compile ({e.msg})")
                continue
            t0 = time.time()
            rc = run_tests(copy, m.tests, args.timeout)
            path.write_text(text)
            # a timeout proves nothing (a loaded machine, not the planted bug): counted apart, as a failure
            verdict = "TIMEOUT" if rc is None else "killed" if rc != 0 else "SURVIVED"
            killed += verdict == "killed"
            survived += verdict == "SURVIVED"
            timeouts += verdict == "TIMEOUT"
            print(
                f"[{i:2d}/{len(MUTANTS)}] {verdict:<8} {time.time() - t0:5.1f} s  {m.file}: {m.bug}",
                flush=True,
            )
    print(
        f"{killed} killed, {survived} survived, {timeouts} timed out, {stale} stale or invalid of {len(chosen)} "
        f"mutants ({time.time() - start:.0f} s)"
    )
    sys.exit(1 if survived or stale or timeouts else 0)


if __name__ == "__main__":
    main()
