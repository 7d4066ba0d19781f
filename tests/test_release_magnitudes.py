"""The magnitudes the paper's runs trained with, against references written here from the releases' formulas
(facts read in the DICE-RL and HiRE releases, not their code): the actor loss's BC and Q terms, the shaped
n-step target, the buffers' capacities and what fills B- before the first update, the noises of the losses."""

import dataclasses

import numpy as np
import pytest
import torch

import hire_dice_rl as hp
import robometer_dice_rl as rm
import sparse_dice_rl as rl

T_A, N_STEP, GAMMA = 8, 5, 0.99


# ---------------------------------------------------------------- the actor loss (distill_residual_rl.py)
def test_actor_loss_is_the_releases_per_element_bc_and_batch_mean_q():
    torch.manual_seed(0)
    actor, critics = rl.ResidualActor(20, 32), rl.EnsembleCritic(3, 20, 32)
    torch.nn.init.normal_(actor.net[-1].weight, std=0.01)
    b, k = 6, 4
    s = torch.randn(b, 20)
    z = torch.randn(b, k, rl.NOISE_DIM)
    base_a = torch.rand(b, k, rl.NOISE_DIM) * 1.6 - 0.8  # residuals stay inside [-1, 1]: no clipping
    online = torch.tensor([True, True, False, True, False, False])
    loss, loss_q, loss_bc = rl.actor_loss(actor, critics, {"s": s}, z, base_a, online, 50.0)
    with torch.no_grad():
        cand, mu = rl.candidate_chunks(actor, s, z, base_a)
        q = critics(s[:, None].expand(-1, k, -1), cand).min(0).values  # [B, K]
        a_minus_base = (cand - base_a).reshape(b, k, T_A, 7)  # the release's (a - a_base) per step and dim
    torch.testing.assert_close(cand - base_a, mu)  # nothing clipped: the residual is a - a_base
    mask = online.float()
    q_term = -(q.mean(1) * mask).mean()  # masked per row, then the mean over the WHOLE batch
    q_scale = (q.abs() * mask[:, None]).sum() / (mask.sum() * k)  # mean |Q| over the online rows
    bc = (a_minus_base**2).mean(-1).mean(-1).mean(1).mean()  # dims, steps, samples, rows
    torch.testing.assert_close(loss_q, q_term / q_scale)
    torch.testing.assert_close(loss_bc, bc)
    torch.testing.assert_close(loss, q_term / q_scale + 50.0 * bc)
    # f_online = 1/2 here: the factor a mean over the online rows alone would have lost
    torch.testing.assert_close(loss_q, -(mask.mean()) * q[online].mean() / q[online].abs().mean())


# ---------------------------------------------------------------- the shaped n-step target
def release_targets(phi, sparse, w):
    """The release's n-step reward of the chunk starting at every step t: per-step PBRS w (g Phi_i - Phi_{i-1})
    / T_a plus the sparse reward (step i = 1..T, Phi_T kept), chunk reward = the sum over its T_a steps, and
    the n-step target sums the chunks starting at t + k, k = 0 .. (n - 1) T_a (discount gamma^(k // T_a)),
    ending with the first chunk that reaches the episode's end. -> {t: (shaping part, sparse part)}."""
    steps = len(phi) - 1
    shaping = w * (GAMMA * phi[1:] - phi[:-1]) / T_A  # shaping[i - 1]: step i
    out = {}
    for t in range(steps - T_A + 1):
        shaped = sparse_part = 0.0
        for k in range((N_STEP - 1) * T_A + 1):
            u = t + k
            if u + T_A > steps:
                break
            disc = GAMMA ** (k // T_A)
            shaped += disc * shaping[u : u + T_A].sum()
            sparse_part += disc * sparse[u + 1 : u + T_A + 1].sum()
            if u + T_A == steps:  # this chunk holds the done
                break
        out[t] = shaped, sparse_part
    return out


def project_targets(phi, sparse, w, scale):
    """This project's n-step reward at every chunk start t = 0, T_a, ..: R = sum_m gamma^m r_m over the next
    (at most n) non-overlapping chunks, r_m from shaped_reward (the end state's Phi kept). -> {t: parts}."""
    steps = len(phi) - 1
    c, g = hp.shaping_constants(scale, GAMMA, T_A, N_STEP)
    out = {}
    for t in range(0, steps - T_A + 1, T_A):
        shaped = sparse_part = 0.0
        for m in range(N_STEP):
            a, b = t + m * T_A, min(t + (m + 1) * T_A, steps)
            r_sparse = float(sparse[a + 1 : b + 1].sum())
            r = float(hp.shaped_reward(r_sparse, phi[a], phi[b], 0.0, w * c, g, "hire"))
            shaped, sparse_part = shaped + GAMMA**m * (r - r_sparse), sparse_part + GAMMA**m * r_sparse
            if b == steps:
                break
        out[t] = shaped, sparse_part
    return out


@pytest.fixture(scope="module")
def lift_trace(trained, tmp_path_factory):
    """Phi at every simulator step of one lift episode of the session's tiny base policy (a 200-step
    timeout; pixel_patches, B+_off from the session's scripted demos, B- empty), recorded here."""
    base, ckpt = hp.load_base_policy(trained[0], task="lift")
    render = ckpt["meta"]["render"]
    expert = hp.ExpertDemos(ckpt["meta"]["dataset"], "lift", None, base, render)
    cache = str(tmp_path_factory.mktemp("cache"))
    recipe = hp.RewardRecipe(
        hp.fill_task_defaults(hp.Args(task="lift", encoder="pixel_patches", feature_cache=cache)),
        1,
        base,
        expert,
    )
    view = {k: render[k] for k in ("cameras", "image_size", "fast_render")}
    env = hp.make_env("lift", 0, chunk=1, **view)()
    obs, _ = env.reset(seed=0)
    frames, gen, ended = [obs["rgb"]], torch.Generator().manual_seed(0), False
    while not ended:
        with torch.no_grad():
            s = base.features(obs["rgb"][None], obs["proprio"][None])
            chunk = base.sample(s, torch.randn(1, T_A, 7, generator=gen)).reshape(T_A, 7)
        for a in chunk:
            obs, _, terminated, truncated, _ = env.step(a.numpy())
            frames.append(obs["rgb"])
            if terminated or truncated:
                ended = True
                break
    env.close()
    phi = recipe.potential(recipe.encode(np.stack(frames))).double().numpy()
    assert len(phi) > (N_STEP + 2) * T_A and np.ptp(phi) > 0, "too short or flat to test anything"
    return phi, bool(terminated)


def traces():
    """(name, Phi per step, success): a ramp and smooth random walks (the recorded lift trace: lift_trace)."""
    rng = np.random.default_rng(0)
    yield "ramp", np.linspace(-0.2, 0.6, 201), False
    for i in range(3):
        walk = np.convolve(np.cumsum(rng.normal(0, 1, 241)), np.ones(15) / 15, mode="same")
        yield f"walk{i}", 0.05 + 0.1 * (walk - walk.min()) / np.ptp(walk), bool(i % 2)


@pytest.mark.parametrize("name", ["lift", "ramp", "walk0", "walk1", "walk2"])
def test_n_step_shaping_equals_the_releases_effective_one(name, request, capsys):
    """Averaged over the chunk starts away from the episode's end, the default shaping gives the release's
    n-step shaping to within 10 % (the appendix formula misses it by far); the sparse part agrees exactly."""
    if name == "lift":
        phi, success = request.getfixturevalue("lift_trace")
    else:
        phi, success = next((p, ok) for n, p, ok in traces() if n == name)
    steps = len(phi) - 1
    sparse = np.zeros(steps + 1)
    sparse[-1] = float(success)
    w = 0.8
    release = release_targets(phi, sparse, w)
    for scale, close in (("release", True), ("appendix", False)):
        ours = project_targets(phi, sparse, w, scale)
        for t, (_, sparse_part) in ours.items():
            assert sparse_part == pytest.approx(release[t][1], abs=1e-12)  # every start, ends included
        inner = [t for t in ours if t + (N_STEP + 1) * T_A <= steps]
        mine = np.array([ours[t][0] for t in inner])
        theirs = np.array([release[t][0] for t in inner])
        err = np.abs(mine - theirs)
        print(
            f"{name} {scale}: mean n-step shaping {mine.mean():+.5f} vs release {theirs.mean():+.5f}, "
            f"largest per-start error {err.max():.5f} against a mean size {np.abs(theirs).mean():.5f}"
        )
        agrees = abs(mine.mean() - theirs.mean()) <= 0.1 * abs(theirs.mean())
        assert agrees == close, (scale, mine.mean(), theirs.mean())
    print(capsys.readouterr().out)


def test_robometer_weight_counts_a_one_step_reward_as_the_overlapping_sums_do():
    """A reward given on one simulator step i enters each release target whose window holds it, on average
    ((n-1) T_a + 1) / n times (once per overlapping chunk holding step i); this project's targets hold it
    once: the RoboMeter scale."""
    steps, i = 400, 203
    windows = [t for t in range(steps - T_A + 1) if t < i <= t + N_STEP * T_A]  # release starts holding i
    counts = [sum(t + k < i <= t + k + T_A for k in range((N_STEP - 1) * T_A + 1)) for t in windows]
    args = rm.Args(task="lift")
    assert np.mean(counts) == pytest.approx(((args.n_step - 1) * T_A + 1) / args.n_step)


# ---------------------------------------------------------------- defaults: buffers, terminal, noises
def test_defaults_are_the_releases():
    paper = hp.fill_task_defaults(hp.Args(task="stack_three"))
    assert paper.terminal_potential == "keep" and paper.shaping_scale == "release"
    assert paper.eval_feeds_buffers and paper.pos_offline_max == 0 and paper.neg_capacity == 128
    assert hp.fill_task_defaults(hp.Args(task="tool_hang")).neg_capacity == 1024
    for mod in (hp, rl):  # fresh noises at every gradient step, as the releases; the cache at --cpu-scale
        assert mod.fill_task_defaults(mod.Args(task="stack_three")).base_action_cache is False
    cpu = hp.Args(task="lift", cpu_scale=True)
    hp.finalize_args(cpu)
    assert cpu.base_action_cache is True and cpu.pos_offline_max == 4096


def test_evaluation_episodes_feed_the_buffers(trained, tmp_path):
    """on_evaluation with the evaluation's endings: a success's last frame enters B+_on, a failure's last K
    frames B-; with --no-eval-feeds-buffers nothing does."""
    base, ckpt = hp.load_base_policy(trained[0], task="lift")
    expert = hp.ExpertDemos(ckpt["meta"]["dataset"], "lift", None, base, ckpt["meta"]["render"])
    args = hp.fill_task_defaults(
        hp.Args(task="lift", encoder="pixel_patches", feature_cache=str(tmp_path), neg_frames_per_failure=2)
    )
    rng = np.random.default_rng(1)
    endings = [(ok, rng.integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8)) for ok in (False, True, False)]
    for feeds in (True, False):
        recipe = hp.RewardRecipe(dataclasses.replace(args, eval_feeds_buffers=feeds), 1, base, expert)
        assert recipe.eval_frames == (2 if feeds else 0)
        recipe.on_evaluation([], True, None, 0, endings if recipe.eval_frames else [])
        assert (len(recipe.neg_buffer), len(recipe.pos_buffer.online)) == ((4, 1) if feeds else (0, 0))
        if feeds:  # the success's last frame, the failures' frames oldest first
            torch.testing.assert_close(recipe.pos_buffer.online.ordered(), recipe.encode(endings[1][1][-1:]))
            torch.testing.assert_close(
                recipe.neg_buffer.ordered(), recipe.encode(np.concatenate([endings[0][1], endings[2][1]]))
            )


@pytest.mark.parametrize("feeds", [True, False])
def test_base_policy_evaluation_fills_b_minus_before_the_first_update(trained, tmp_path, short_lift, feeds):
    """One iteration after the base policy's evaluation (one failed 5-chunk episode): no training episode has
    ended, so what B- holds at the first update came from that evaluation."""
    out = tmp_path / "hire.pt"
    args = hp.Args(
        task="lift", base_policy=str(trained[0]), num_envs=1, num_eval_envs=1, batch_size=8,
        updates_per_iteration=1, hidden_dim=16, num_critics=2, random_z_iterations=2, eval_every=0,
        eval_episodes=1, log_every=1, buffer_size=1000, expert_share_iterations=5, total_iterations=1,
        encoder="pixel_patches", feature_cache=str(tmp_path / "cache"), output=str(out),
        eval_feeds_buffers=feeds,
    )  # fmt: skip
    _, evals = hp.train(args)
    ckpt = torch.load(out, weights_only=False)
    assert evals[0][2] == 0.0, "the tiny base policy succeeded: the test shows nothing"
    assert ckpt["recipe"]["potential"]["neg"]["total_added"] == (1 if feeds else 0)
