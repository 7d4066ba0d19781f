"""sparse_dice_rl.py: the DICE-RL backbone against slow references, resume, and a smoke run on lift."""

import copy

import numpy as np
import pytest
import torch

import sparse_dice_rl as rl
from conftest import assert_timeouts_are_done

torch.set_num_threads(1)


def filled_replay(rows, num_envs, capacity, seed=0, cache_k=0, cache_dtype=np.float16):
    """A replay with random rows (rewards, ~25 % dones), written past its capacity when rows > capacity."""
    rng = np.random.default_rng(seed)
    rep = rl.ChunkReplay(capacity * num_envs, num_envs, 5, cache_k, cache_dtype)
    log = []
    for _ in range(rows):
        row = (
            rng.normal(size=(num_envs, 5)).astype(np.float32),
            rng.uniform(-1, 1, (num_envs, rl.NOISE_DIM)).astype(np.float32),
            rng.normal(size=num_envs).astype(np.float32),
            rng.random(num_envs) < 0.25,
        )
        cache = (rng.normal(size=(num_envs, cache_k, rl.NOISE_DIM)),) * 2 if cache_k else ()
        rep.add(*row, *cache)
        log.append(row)
    return rep, log[-rep.rows :]


def slow_n_step(log, t, e, n, gamma):
    """Obviously-correct n-step target over the kept rows `log` (oldest first)."""
    ret, k = 0.0, 0
    while k < n:
        ret += gamma**k * log[t + k][2][e]
        k += 1
        if log[t + k - 1][3][e]:
            return ret, gamma**k, True, None
    return ret, gamma**k, False, log[t + k][0][e]


@pytest.mark.parametrize("rows, capacity", [(30, 50), (80, 50)])  # without and with ring wrap-around
def test_n_step_windows_match_slow_reference(rows, capacity):
    rep, log = filled_replay(rows, num_envs=3, capacity=capacity)
    t = np.arange(rep.num_valid(5)).repeat(3)
    e = np.tile(np.arange(3), rep.num_valid(5))
    out = rep.n_step_window(t, e, 5, 0.9)
    assert out["done"].any() and (~out["done"]).any()  # both kinds of window occur
    for i in range(len(t)):
        ret, disc, done, s_next = slow_n_step(log, t[i], e[i], 5, 0.9)
        assert out["ret"][i] == pytest.approx(ret, abs=1e-5) and out["disc"][i] == pytest.approx(disc)
        assert out["done"][i] == done
        np.testing.assert_array_equal(out["s"][i], log[t[i]][0][e[i]])
        if not done:
            np.testing.assert_array_equal(out["s_next"][i], s_next)


def test_replay_state_dict_round_trip_keeps_logical_order():
    rep, log = filled_replay(80, num_envs=2, capacity=50, cache_k=3)
    copy_ = rl.ChunkReplay(100, 2, 5, 3)
    copy_.load_state_dict(rep.state_dict())
    t, e = np.arange(40).repeat(2), np.tile([0, 1], 40)
    a, b = rep.n_step_window(t, e, 5, 0.99), copy_.n_step_window(t, e, 5, 0.99)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_ensemble_critic_members_are_independent_mlps():
    torch.manual_seed(0)
    critics = rl.EnsembleCritic(3, 5, 16)
    s, a = torch.randn(4, 6, 5), torch.randn(4, 6, rl.NOISE_DIM)
    q = critics(s, a)
    assert q.shape == (3, 4, 6)
    for i in range(3):  # member i by hand: 3 x (linear, layer norm with its affine, GELU), linear
        x = torch.cat([s, a], -1)
        for layer in range(3):
            lin, norm = critics.net[3 * layer], critics.net[3 * layer + 1]
            x = x @ lin.weight[i] + lin.bias[i, 0]
            x = torch.nn.functional.gelu(
                torch.nn.functional.layer_norm(x, (16,)) * norm.weight[i, 0] + norm.bias[i, 0]
            )
        out = critics.net[-1]
        torch.testing.assert_close(q[i], (x @ out.weight[i] + out.bias[i, 0])[..., 0])
    q[0].sum().backward()  # member 0's loss moves only member 0's weights
    assert critics.net[0].weight.grad[1:].abs().max() == 0 and critics.net[0].weight.grad[0].abs().max() > 0


def test_max_q_min_selection_matches_loops():
    torch.manual_seed(1)
    critics = rl.EnsembleCritic(4, 5, 8)
    s, cand = torch.randn(3, 5), torch.randn(3, 7, rl.NOISE_DIM)
    pick = rl.select_max_q_min(critics, s, cand)
    for b in range(3):
        scores = [min(critics(s[b], cand[b, k])[i].item() for i in range(4)) for k in range(7)]
        assert pick[b].item() == int(np.argmax(scores))


def test_residual_actor_starts_at_the_base_policy_and_actions_are_clipped():
    actor = rl.ResidualActor(5, 8)
    s, z, base_a = torch.randn(2, 5), torch.randn(2, 3, rl.NOISE_DIM), 2 * torch.randn(2, 3, rl.NOISE_DIM)
    a, mu = rl.candidate_chunks(actor, s, z, base_a)
    assert mu.abs().max() == 0 and torch.equal(a, base_a.clamp(-1, 1))


def test_actor_loss_masks_expert_rows_and_normalises_q():
    torch.manual_seed(2)
    actor, critics = rl.ResidualActor(5, 8), rl.EnsembleCritic(3, 5, 8)
    torch.nn.init.normal_(actor.net[-1].weight)  # a non-zero residual
    batch = {"s": torch.randn(6, 5)}
    z, base_a = torch.randn(6, 4, rl.NOISE_DIM), torch.rand(6, 4, rl.NOISE_DIM) - 0.5
    online = torch.tensor([True, True, False, True, False, False])
    loss, loss_q, loss_bc = rl.actor_loss(actor, critics, batch, z, base_a, online, bc_weight=50.0)
    # reference, one state and one noise at a time
    qs, norms = [], []
    for b in range(6):
        for k in range(4):
            mu = actor(batch["s"][b], z[b, k])
            a = (base_a[b, k] + mu).clamp(-1, 1)
            norms.append((mu**2).sum().item())
            if online[b]:
                qs.append(min(critics(batch["s"][b], a)[i].item() for i in range(3)))
    ref_q = -np.mean(qs) / np.mean(np.abs(qs))
    assert loss_q.item() == pytest.approx(ref_q, rel=1e-4) and loss_bc.item() == pytest.approx(
        np.mean(norms), 1e-4
    )
    assert loss.item() == pytest.approx(ref_q + 50 * np.mean(norms), rel=1e-4)
    # scaling the critics' output does not change the normalised Q term (TD3+BC-style normalisation)
    scaled = copy.deepcopy(critics)
    with torch.no_grad():
        scaled.net[-1].weight.mul_(7.0), scaled.net[-1].bias.mul_(7.0)
    assert rl.actor_loss(actor, scaled, batch, z, base_a, online, 50.0)[1].item() == pytest.approx(
        ref_q, rel=1e-4
    )


def test_critic_target_and_loss_match_reference():
    torch.manual_seed(3)
    actor, critics = rl.ResidualActor(5, 8), rl.EnsembleCritic(3, 5, 8)
    target = rl.EnsembleCritic(3, 5, 8)
    b = 4
    batch = dict(s=torch.randn(b, 5), s_next=torch.randn(b, 5), a=torch.rand(b, rl.NOISE_DIM) * 2 - 1)
    batch.update(ret=torch.randn(b), disc=torch.tensor([0.99, 0.98, 0.97, 0.95]))
    batch["done"] = torch.tensor([False, True, False, False])
    z, base_a = torch.randn(b, 4, rl.NOISE_DIM), torch.rand(b, 4, rl.NOISE_DIM) - 0.5
    loss, _ = rl.critic_loss(critics, target, actor, batch, z, base_a)
    ref = 0.0
    for i in range(3):
        for r in range(b):
            nxt = [
                min(
                    target(
                        batch["s_next"][r], (base_a[r, j] + actor(batch["s_next"][r], z[r, j])).clamp(-1, 1)
                    )
                )
                for j in range(4)
            ]
            y = batch["ret"][r] + batch["disc"][r] * (0.0 if batch["done"][r] else torch.stack(nxt).mean())
            ref = ref + (critics(batch["s"][r], batch["a"][r])[i] - y) ** 2 / b
    assert loss.item() == pytest.approx(ref.item(), rel=1e-4)


def test_expert_share_schedule_and_cosine_restarts():
    share = [rl.expert_share(i, 0.5, 0.1, 10_000) for i in (0, 5_000, 10_000, 20_000)]
    assert share == pytest.approx([0.5, 0.3, 0.1, 0.1])
    lr = [rl.cosine_restart_lr(u, 1e-4, 1e-6, 10, 1000) for u in range(3000)]
    assert (
        lr[0] == pytest.approx(1e-5)
        and lr[9] == pytest.approx(1e-4)
        and lr[999] == pytest.approx(1e-6, rel=0.01)
    )
    assert lr[1000:2000] == lr[:1000] and lr[2000:] == lr[:1000]  # restarts every 1000 updates
    assert all(a >= b for a, b in zip(lr[9:1000], lr[10:1000]))  # decays after the warm-up


def test_polyak_moves_the_target_by_tau():
    a, b = torch.nn.Linear(3, 2), torch.nn.Linear(3, 2)
    before = copy.deepcopy(a.state_dict())
    rl.polyak(a, b, 0.01)
    for k in before:
        torch.testing.assert_close(a.state_dict()[k], 0.99 * before[k] + 0.01 * b.state_dict()[k])


def test_base_action_cache_and_fresh_noises_give_the_same_losses():
    """Given the same noises, reading (z, pi_b(s, z)) from the cache equals recomputing pi_b."""
    import bc_pretrain as bc

    torch.manual_seed(4)
    cfg = dict(policy="diffusion", cameras=["agentview"], image_size=16, crop_ratio=1.0, resnet_width=8,
               unet_base=16, ddpm_steps=50, ddim_steps=10, flow_steps=20)  # fmt: skip
    base = bc.BasePolicy(cfg).eval()
    state_dim = base.state_dim
    rep = rl.ChunkReplay(40, 2, state_dim, 16, cache_dtype=np.float32)
    gen = torch.Generator().manual_seed(0)
    for _ in range(20):
        s = torch.randn(2, state_dim)
        _, z, base_a = rl.act(base, rl.ResidualActor(state_dim, 8), None, s, gen, 16, random_z=True)
        rep.add(
            s.numpy(), np.random.rand(2, rl.NOISE_DIM), np.random.rand(2), np.random.rand(2) < 0.2, z, base_a
        )
    batch = rl.to_torch(rep.sample(8, 5, 0.99, np.random.default_rng(0)))
    args = rl.Args(base_action_cache=True, num_candidates=16)
    lrn = rl.Learner(rl.Args(hidden_dim=16, num_critics=3), state_dim)
    torch.nn.init.normal_(lrn.actor.net[-1].weight, std=0.01)
    z_next, base_next = rl.next_noises(batch, args, base, torch.Generator().manual_seed(1))
    z_a, base_cur = rl.actor_noises(batch, args, base, None)
    # the fresh-noise path, fed the same noises, recomputes pi_b
    fresh_next, fresh_cur = (
        rl.base_chunks(base, batch["s_next"], z_next),
        rl.base_chunks(base, batch["s"], z_a),
    )
    torch.testing.assert_close(fresh_next, base_next, atol=1e-5, rtol=0)
    online = torch.ones(8, dtype=torch.bool)
    pairs = [
        (rl.critic_loss(lrn.critics, lrn.target, lrn.actor, batch, z_next, base_next)[0],
         rl.critic_loss(lrn.critics, lrn.target, lrn.actor, batch, z_next, fresh_next)[0]),
        (rl.actor_loss(lrn.actor, lrn.critics, batch, z_a, base_cur, online, 50.0)[0],
         rl.actor_loss(lrn.actor, lrn.critics, batch, z_a, fresh_cur, online, 50.0)[0]),
    ]  # fmt: skip
    for cached, fresh in pairs:
        assert cached.item() == pytest.approx(fresh.item(), rel=1e-5)
    # and float16 storage (the default) stays within 1e-3 of the exact chunks
    assert np.abs(base_next.numpy().astype(np.float16).astype(np.float32) - fresh_next.numpy()).max() < 1e-3


@pytest.mark.parametrize("share", [0.0, 0.25, 0.5, 1.0])
def test_batch_online_mask_is_the_rows_provenance(share):
    """online[i] is True exactly for the rows drawn from the online replay (tagged by their states)."""

    def replay(sign):
        rep = rl.ChunkReplay(40, 2, 3, 0)
        for t in range(20):
            rep.add(np.full((2, 3), sign * (t + 1), np.float32), np.zeros((2, rl.NOISE_DIM)), np.zeros(2),
                    np.array([t % 7 == 6] * 2))  # fmt: skip
        return rep

    args = rl.Args(batch_size=12, n_step=5, gamma=0.99, device="cpu")
    batch, online = rl.sample_batch(replay(+1.0), replay(-1.0), share, args, np.random.default_rng(0))
    from_online = batch["s"][:, 0] > 0
    assert torch.equal(online, from_online) and int(online.sum()) == 12 - round(share * 12)
    if share == 1.0:  # demo windows are closed: the demos' last chunks (their successes) are drawn too
        args.batch_size = 400
        batch, _ = rl.sample_batch(replay(+1.0), replay(-1.0), share, args, np.random.default_rng(1))
        assert -batch["s"][:, 0].min() == 20


def test_defaults_are_the_papers():
    """DICE-RL hyperparameters as the paper's appendix table gives them (resolved for a MimicGen task)."""
    args = rl.Args(task="stack_three", device="cpu")
    rl.finalize_args(args)
    paper = dict(hidden_dim=1024, num_critics=10, num_candidates=16, num_envs=8, updates_per_iteration=20,
                 batch_size=256, actor_every=2, tau=0.01, lr=1e-4, weight_decay=1e-5, n_step=5, gamma=0.99,
                 buffer_size=2_000_000, eval_every=200, eval_episodes=100)  # fmt: skip
    assert {k: getattr(args, k) for k in paper} == paper
    assert rl.CHUNK == 8 and rl.NOISE_DIM == 56


# ---------------------------------------------------------------- the script on the real simulator
def tiny_args(base_path, **kw):
    return rl.Args(**dict(
        task="lift", base_policy=str(base_path), num_envs=1, num_eval_envs=1, batch_size=8,
        updates_per_iteration=2, hidden_dim=32, num_critics=3, random_z_iterations=2, eval_every=0,
        eval_episodes=0, log_every=10, save_every=15, buffer_size=1000, expert_share_iterations=5,
        total_iterations=30,
    ) | kw)  # fmt: skip


def test_smoke_run_writes_a_checkpoint_that_evaluates(trained, tmp_path, capsys):
    out = tmp_path / "rl.pt"
    path, evals = rl.train(
        tiny_args(trained[0], num_envs=2, total_iterations=10, eval_episodes=1, output=str(out))
    )
    ckpt = torch.load(out, weights_only=False)
    assert ckpt["iteration"] == 10 and ckpt["env_steps"] == 10 * 2 * 8 and len(evals) == 2  # base + final
    assert ckpt["meta"]["render"]["image_size"] == 32 and ckpt["meta"]["num_demos"] == 1
    assert ckpt["learner"]["critic_updates"] > 0  # updates started once the replay held one batch
    rate = rl.evaluate_checkpoint(rl.Args(task="lift", evaluate=True, checkpoint=str(out), eval_episodes=1,
                                          num_eval_envs=1))  # fmt: skip
    assert "success rate: " in capsys.readouterr().out and 0.0 <= rate <= 1.0


def test_resumed_run_equals_uninterrupted_run(trained, tmp_path):
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    rl.train(tiny_args(trained[0], total_iterations=30, output=str(a)))
    rl.train(tiny_args(trained[0], total_iterations=15, output=str(b)))
    rl.train(tiny_args(trained[0], total_iterations=30, output=str(b), resume=str(b)))
    ca, cb = torch.load(a, weights_only=False), torch.load(b, weights_only=False)
    assert ca["iteration"] == cb["iteration"] == 30 and ca["env_steps"] == cb["env_steps"]
    for k in ("states", "actions", "rewards", "dones", "z", "base"):
        np.testing.assert_array_equal(ca["replay"][k], cb["replay"][k])
    for part in ("actor", "critics", "target"):
        for k, v in ca["learner"][part].items():
            assert torch.equal(v, cb["learner"][part][k]), f"{part}.{k} differs after resume"


def test_train_loop_stores_timeouts_as_done(trained, tmp_path, short_lift):
    out = tmp_path / "short.pt"
    rl.train(tiny_args(trained[0], total_iterations=12, output=str(out)))
    assert_timeouts_are_done(torch.load(out, weights_only=False), short_lift)


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(task="nope"), "unknown task 'nope'"),
        (dict(task="stack_three"), "task='lift'"),
        (dict(batch_size=64), "fewer than the 32 expert rows"),
    ],
)
def test_bad_input_is_one_clear_error(trained, kw, message):
    with pytest.raises((ValueError, rl.CheckpointError, rl.DatasetError), match=message):
        rl.train(tiny_args(trained[0], **kw))


def test_dataset_of_another_task_is_refused(trained, tmp_path):
    import h5py

    other = tmp_path / "other.hdf5"
    with h5py.File(other, "w") as f:
        f.create_group("data").attrs["env_args"] = '{"env_name": "StackThree_D0"}'
    with pytest.raises(rl.DatasetError, match="holds StackThree_D0 demos"):
        rl.train(tiny_args(trained[0], dataset=str(other)))
