"""sparse_dice_rl.py: the DICE-RL backbone against slow references, resume, and a smoke run on lift."""

import copy
from pathlib import Path

import numpy as np
import pytest
import torch

import sparse_dice_rl as rl
from conftest import assert_timeouts_are_done, read_rows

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
            rep.next_nids(),
        )
        cache = (rng.normal(size=(num_envs, cache_k, rl.NOISE_DIM)),) if cache_k else ()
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


def windows(rep, rows):
    t, e = np.arange(rows).repeat(rep.num_envs), np.tile(np.arange(rep.num_envs), rows)
    return rep.n_step_window(t, e, 5, 0.99)


@pytest.mark.parametrize("saves", [[80], [30, 45, 80], [10, 75, 80, 80]])  # one save; several; none new
def test_replay_segments_round_trip_and_append_only(tmp_path, saves):
    """Saves at the given row counts: each writes only the rows added since the one before (or those still
    in the ring), and loading the last list of segments restores the same windows (ring wrapped: 80 > 50)."""
    rep, _ = filled_replay(0, num_envs=2, capacity=50, cache_k=3)
    rng, segments, written = np.random.default_rng(1), [], []
    for total in saves:
        while rep.total < total:
            rep.add(rng.normal(size=(2, 5)), rng.uniform(-1, 1, (2, rl.NOISE_DIM)), rng.normal(size=2),
                    rng.random(2) < 0.25, rep.next_nids(), rng.normal(size=(2, 3, rl.NOISE_DIM)))  # fmt: skip
        before = {p.name for p in tmp_path.glob("rows_*.npy")}
        segments = rep.write_segment(tmp_path, segments)
        new = {p.name for p in tmp_path.glob("rows_*.npy")} - before
        written.append(sum(np.load(tmp_path / n).shape[0] for n in new))
        rl.ChunkReplay.prune(tmp_path, segments)
    expected = np.diff([0] + [min(s, 50) if i == 0 else s for i, s in enumerate(saves)])
    expected = [min(int(x), 50) for x in expected]  # a save never writes more than the ring holds
    assert written == expected
    assert {p.name for p in tmp_path.glob("*")} == {s[0] for s in segments}  # pruned; no temp files
    copy_ = rl.ChunkReplay(100, 2, 5, 3)
    copy_.load_segments(tmp_path, segments, rep.total)
    assert copy_.total == rep.total and copy_.rows == rep.rows == 50
    a, b = windows(rep, 40), windows(copy_, 40)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k])


def test_replay_segments_refuse_a_missing_or_foreign_file(tmp_path):
    rep, _ = filled_replay(20, num_envs=2, capacity=50, cache_k=3)
    segments = rep.write_segment(tmp_path, [])
    with pytest.raises(rl.CheckpointError, match="does not match this run's replay layout"):
        rl.ChunkReplay(100, 2, 6, 3).load_segments(tmp_path, segments, 20)  # another state size
    with pytest.raises(rl.CheckpointError, match="do not cover rows 0..25"):
        rl.ChunkReplay(100, 2, 5, 3).load_segments(tmp_path, segments, 25)
    (tmp_path / segments[0][0]).unlink()
    with pytest.raises(rl.CheckpointError, match="is missing or unreadable"):
        rl.ChunkReplay(100, 2, 5, 3).load_segments(tmp_path, segments, 20)


def test_replay_row_is_under_2_6_kb_with_the_cache():
    """The paper's layout: 137-D state, 16 cached base chunks (float16), noises regenerated, not stored."""
    rep = rl.ChunkReplay(16, 8, 137, 16)
    measured = sum(getattr(rep, k).nbytes for k in rep.record.names) / (rep.capacity * rep.num_envs)
    assert measured == rl.ChunkReplay.bytes_per_chunk(137, 16) == 548 + 224 + 4 + 1 + 8 + 1792


def test_philox_matches_random123_known_answers():
    """Random123's tests/kat_vectors, philox4x32 10 (counter words, key words -> output words)."""
    cases = [
        ((0, 0, 0, 0), (0, 0), (0x6627E8D5, 0xE169C58D, 0xBC57AC4C, 0x9B00DBD8)),
        ((0xFFFFFFFF,) * 4, (0xFFFFFFFF,) * 2, (0x408F276D, 0x41C83B0E, 0xA20BC7C6, 0x6D5451FD)),
        ((0x243F6A88, 0x85A308D3, 0x13198A2E, 0x03707344), (0xA4093822, 0x299F31D0),
         (0xD16CFE09, 0x94FDCCEB, 0x5001E420, 0x24126EA1)),
    ]  # fmt: skip
    for counter, key, expected in cases:
        out = rl.philox4x32([torch.tensor([c]) for c in counter], key)
        assert tuple(int(w) for w in out) == expected


def test_chunk_noises_are_standard_normal_and_addressable():
    nid = torch.arange(4000)
    z = rl.chunk_noises(7, nid, 16)  # 3.6 M numbers
    assert z.shape == (4000, 16, rl.NOISE_DIM) and z.dtype == torch.float32
    assert abs(z.mean().item()) < 3e-3 and abs(z.std().item() - 1) < 3e-3
    assert abs((z**4).mean().item() - 3) < 0.02  # a normal's kurtosis
    flat = z.reshape(-1, 4)  # neighbouring words are not correlated
    assert abs(torch.corrcoef(flat.T)[0, 1:].abs().max().item()) < 5e-3
    pick = torch.tensor([[3, 0], [15, 15]])
    torch.testing.assert_close(rl.chunk_noises(7, nid[[5, 9]], pick), z[[5, 9]][torch.arange(2)[:, None], pick],
                               rtol=0, atol=0)  # fmt: skip
    assert not torch.equal(rl.chunk_noises(8, nid[:2], 16), z[:2])  # the seed is the key
    assert not torch.equal(z[0, 0], z[0, 1]) and not torch.equal(z[0], z[1])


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
            norms.append((mu**2).mean().item())  # per element of the 8 x 7 chunk (the releases)
            if online[b]:
                qs.append(min(critics(batch["s"][b], a)[i].item() for i in range(3)))
    ref_q = -(3 / 6) * np.mean(qs) / np.mean(np.abs(qs))  # the online fraction 3/6 scales the Q term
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
    """The noises regenerated from a row's id are the ones it was acted with, so reading pi_b(s, z) from
    the cache equals recomputing pi_b from the regenerated noises."""
    import bc_pretrain as bc

    torch.manual_seed(4)
    cfg = dict(policy="diffusion", cameras=["agentview"], image_size=16, crop=16, dropout=0.0, denoised_clip=1.0, resnet_width=8,
               unet_base=16, ddpm_steps=50, ddim_steps=10, flow_steps=20)  # fmt: skip
    base = bc.BasePolicy(cfg).eval()
    state_dim = base.state_dim
    rep = rl.ChunkReplay(40, 2, state_dim, 16, cache_dtype=np.float32)
    acted = {}
    for _ in range(20):
        s, nid = torch.randn(2, state_dim), torch.from_numpy(rep.next_nids())
        z = rl.chunk_noises(1, nid, 16)
        _, base_a = rl.act(base, rl.ResidualActor(state_dim, 8), None, s, z, random_z=True)
        acted.update({int(n): z[i] for i, n in enumerate(nid)})
        rep.add(s.numpy(), np.random.rand(2, rl.NOISE_DIM), np.random.rand(2), np.random.rand(2) < 0.2, nid.numpy(),
                base_a.numpy())  # fmt: skip
    batch = rl.to_torch(rep.sample(8, 5, 0.99, np.random.default_rng(0)))
    args = rl.Args(base_action_cache=True, num_candidates=16, seed=1)
    lrn = rl.Learner(rl.Args(hidden_dim=16, num_critics=3), state_dim)
    torch.nn.init.normal_(lrn.actor.net[-1].weight, std=0.01)
    z_next, base_next = rl.next_noises(batch, args, base, torch.Generator().manual_seed(1))
    z_a, base_cur = rl.actor_noises(batch, args, base, None)
    for i, n in enumerate(batch["nid"].tolist()):  # exactly the acting noises, regenerated
        assert torch.equal(z_a[i], acted[n])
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
                    np.array([t % 7 == 6] * 2), rep.next_nids())  # fmt: skip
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
        total_iterations=30, base_action_cache=True, chunk_starts="per-chunk",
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


def test_run_killed_between_replay_segment_and_checkpoint_resumes_exactly(trained, tmp_path, monkeypatch):
    """b is killed after the second save wrote its replay segment and before its checkpoint landed: the
    checkpoint of iteration 15 stays consistent, and resuming it ends exactly where the uninterrupted a does;
    each save wrote only its 15 new rows, and the orphaned segment was replaced, not doubled."""
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    rl.train(tiny_args(trained[0], total_iterations=30, output=str(a)))
    save = rl.save_atomic

    def killed_at_second_checkpoint(obj, path):
        if obj["iteration"] == 30:
            raise KeyboardInterrupt  # as a SIGINT / SIGKILL would, after the segment of rows 15..30
        save(obj, path)

    monkeypatch.setattr(rl, "save_atomic", killed_at_second_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        rl.train(tiny_args(trained[0], total_iterations=30, output=str(b)))
    monkeypatch.setattr(rl, "save_atomic", save)
    segments = tmp_path / "b_replay"
    assert torch.load(b, weights_only=False)["iteration"] == 15
    assert sorted(p.name for p in segments.iterdir()) == ["rows_0000000000_0000000015.npy",
                                                        "rows_0000000015_0000000030.npy"]  # fmt: skip
    rl.train(tiny_args(trained[0], total_iterations=30, resume=str(b)))  # continues into b and b_replay
    ca, cb = torch.load(a, weights_only=False), torch.load(b, weights_only=False)
    assert ca["iteration"] == cb["iteration"] == 30 and ca["env_steps"] == cb["env_steps"]
    assert [s[1:] for s in cb["replay"]["segments"]] == [(0, 15), (15, 30)]
    assert sorted(p.name for p in segments.iterdir()) == [s[0] for s in cb["replay"]["segments"]]
    ra, rb = read_rows(a), read_rows(b)
    assert set(ra) == {"states", "actions", "rewards", "dones", "nids", "base"} and len(ra["states"]) == 30
    for k in ra:
        np.testing.assert_array_equal(ra[k], rb[k])
    for part in ("actor", "critics", "target"):
        for k, v in ca["learner"][part].items():
            assert torch.equal(v, cb["learner"][part][k]), f"{part}.{k} differs after resume"


def test_every_step_run_resumes_exactly_with_its_pending_rows(trained, tmp_path, short_lift, monkeypatch):
    """--chunk-starts every-step on the simulator (40-step episodes: timeouts): 8 lanes per env, every start
    step of every episode one row, holes only after a done; a run killed at its second save and resumed
    from the first (its held-back rows of an episode's last chunk inside the checkpoint) ends exactly where
    the uninterrupted one does."""
    kw = dict(chunk_starts="every-step", base_action_cache=False, total_iterations=14, save_every=7)
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    rl.train(tiny_args(trained[0], output=str(a), **kw))
    save = rl.save_atomic

    def killed_at_second_checkpoint(obj, path):
        if obj["iteration"] == 14:
            raise KeyboardInterrupt
        save(obj, path)

    monkeypatch.setattr(rl, "save_atomic", killed_at_second_checkpoint)
    with pytest.raises(KeyboardInterrupt):
        rl.train(tiny_args(trained[0], output=str(b), **kw))
    monkeypatch.setattr(rl, "save_atomic", save)
    rl.train(tiny_args(trained[0], resume=str(b), **kw))
    ca, cb = torch.load(a, weights_only=False), torch.load(b, weights_only=False)
    ra, rb = read_rows(a), read_rows(b)
    assert ra["states"].shape[:2] == (14, rl.CHUNK) and set(ra) >= {"invalid"}
    for k in ra:
        np.testing.assert_array_equal(ra[k], rb[k])
    for part in ("actor", "critics", "target"):
        for k, v in ca["learner"][part].items():
            assert torch.equal(v, cb["learner"][part][k]), f"{part}.{k} differs after resume"
    assert list(ca["recent"]) == [0.0, 0.0], "the counts below assume two 40-step timeouts"
    holes, dones = ra["invalid"], ra["dones"]
    assert holes[0, 1:].all() and not holes[:, 0].any()  # the first chunk: lane 0 only
    assert (dones[:-1][holes[1:]]).all(), "a hole follows a done"
    assert (~holes).sum() == 14 * rl.CHUNK - (rl.CHUNK - 1)  # 40 = 5 chunks: the final starts fill the slots
    assert dones[:, 0].sum() == 2 and dones[~holes].sum() == 2 * rl.CHUNK  # each lane ends each episode once


def test_the_log_line_before_the_first_update_says_so(capsys):
    timers = dict(env=1.0, policy=2.0, update=0.0, reward=0.0)
    rl.print_row(10, 320, 40.0, timers, {}, "train success 0.00", 100)
    before = capsys.readouterr().out
    assert "no update yet" in before and "nan" not in before
    rl.print_row(40, 1280, 40.0, timers, {"losses/critic_loss": 0.25, "losses/residual_rms": 0.01}, "x", 100)
    after = capsys.readouterr().out
    assert "critic 0.2500 | residual rms 0.0100" in after and "no update yet" not in after


def test_a_full_disk_keeps_the_previous_file_and_says_so(tmp_path):
    if not Path("/dev/full").exists():
        pytest.skip("needs /dev/full")
    path = tmp_path / "checkpoint.pt"
    rl.save_atomic({"iteration": 1}, path)

    def write_to_a_full_disk(f):
        f.write(b"partial")
        with open("/dev/full", "wb") as full:
            full.write(b"x" * 2**16)  # the kernel answers ENOSPC, as a full disk does

    with pytest.raises(rl.CheckpointError, match=f"disk full at {path}"):
        rl.write_atomic(path, write_to_a_full_disk)
    assert torch.load(path, weights_only=False) == {"iteration": 1}
    assert list(tmp_path.iterdir()) == [path]  # the temp file is gone


def test_train_loop_stores_timeouts_as_done(trained, tmp_path, short_lift):
    out = tmp_path / "short.pt"
    rl.train(tiny_args(trained[0], total_iterations=12, output=str(out)))
    assert_timeouts_are_done(out, short_lift)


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


def test_episode_recorder_keeps_each_episodes_stages_at_its_end():
    """Stage fractions count each evaluation episode once, with the flags of its last step (gymnasium's
    `_name` mask entries and idle workers ignored), and the summary line leaves success out."""
    rec = rl.EpisodeRecorder(first_seed=7)
    frame = {"rgb": np.zeros((2, 1, 4, 4, 3), np.uint8)}

    def info(grasp, placed):
        return {
            "stages": {"grasp_A": np.array(grasp), "_grasp_A": np.ones(2, bool), "A_on_B": np.array(placed)}
        }

    rec(frame, {}, [7, 8])  # the first reset carries no info
    rec(frame, info([True, False], [False, False]), [7, 8])
    rec(frame, info([True, True], [True, False]), [7, 8])  # episode 7 ends here, worker 0 takes seed 9
    rec(frame, info([False, True], [False, True]), [9, 8])  # episode 8 ends here; worker 1 goes idle
    rec(frame, info([False, False], [False, False]), [9, None])
    assert rec.stages == {
        7: {"grasp_A": True, "A_on_B": True},
        8: {"grasp_A": True, "A_on_B": True},
        9: {"grasp_A": False, "A_on_B": False},
    }
    assert rec.stage_fractions() == pytest.approx({"grasp_A": 2 / 3, "A_on_B": 2 / 3})
    assert rl.stage_summary({"grasp_A": 0.5, "success": 0.25}) == " | stages reached: grasp_A 0.50"
    assert rl.stage_summary({}) == ""


def test_the_loop_applies_every_schedule_as_its_formula(trained, tmp_path):
    """Read back from a tiny run's TensorBoard log and checkpoint, against the schedules' formulas: the
    expert share of every iteration, the critic's learning rate of every update logged (cosine restarts,
    counted in critic updates), the actor/target update ratio, and the random-z warm-up (its chunks are the
    first candidate's; afterwards the max_q_min choice among the 16)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, logs = tmp_path / "rl.pt", tmp_path / "tb"
    kw = dict(num_envs=2, total_iterations=14, log_every=1, save_every=14, random_z_iterations=4, actor_every=3,
              expert_share_iterations=6, lr_warmup=2, lr_period=5, log_dir=str(logs), output=str(out))  # fmt: skip
    args = tiny_args(trained[0], **kw)
    rl.train(args)
    acc = EventAccumulator(str(logs), size_guidance={"scalars": 0})
    acc.Reload()
    iterations = [int(e.value) for e in acc.Scalars("charts/iteration")]
    assert iterations == list(range(1, 15))
    shares = [e.value for e in acc.Scalars("charts/expert_share")]  # logged after iteration i - 1 ran
    assert shares == pytest.approx([rl.expert_share(i - 1, 0.5, 0.1, 6) for i in iterations], abs=1e-7)
    lrs = [e.value for e in acc.Scalars("charts/learning_rate")]  # the last update's: 2 per iteration
    expected = [rl.cosine_restart_lr(2 * k - 1, args.lr, args.min_lr, 2, 5) for k in range(1, len(lrs) + 1)]
    assert len(lrs) >= 3 and lrs == pytest.approx(expected, rel=1e-6)
    learner = torch.load(out, weights_only=False)["learner"]
    assert (
        learner["critic_updates"] == 2 * len(lrs)
        and learner["actor_updates"] == learner["critic_updates"] // 3
    )
    base, _ = rl.load_base_policy(trained[0])
    rows = read_rows(out)
    picks = []
    for t in range(8):  # no update before iteration 9 (the replay holds one batch of complete windows then)
        s, nid = torch.from_numpy(rows["states"][t]), torch.from_numpy(rows["nids"][t])
        cand = rl.base_chunks(base, s, rl.chunk_noises(args.seed, nid, 16)).clamp(
            -1, 1
        )  # the actor is still 0
        dist = (cand - torch.from_numpy(rows["actions"][t])[:, None]).abs().amax(-1)  # [E, 16]
        assert (dist.min(1).values < 1e-5).all()  # every executed chunk is one of its 16 candidates
        picks += dist.argmin(1).tolist()
    assert picks[:8] == [0] * 8 and any(p != 0 for p in picks[8:])  # warm-up: candidate 0, then max_q_min


def test_a_resumed_run_keeps_the_evaluation_of_its_checkpoint_iteration(trained, tmp_path):
    """The evaluation at a checkpoint's iteration is written before the save, at the checkpoint's env step;
    the resumed run does not repeat it, so its TensorBoard purge must keep it (and drop only later events)."""
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out, logs = tmp_path / "rl.pt", tmp_path / "tb"
    kw = dict(num_envs=1, eval_every=3, eval_episodes=1, save_every=3, log_dir=str(logs), output=str(out))
    rl.train(tiny_args(trained[0], total_iterations=3, **kw))  # ends with its evaluation at iteration 3
    at_3 = torch.load(out, weights_only=False)["env_steps"]
    rl.train(tiny_args(trained[0], total_iterations=6, resume=str(out), **kw))
    acc = EventAccumulator(str(logs), size_guidance={"scalars": 0})
    acc.Reload()
    steps = [e.step for e in acc.Scalars("charts/success_rate")]
    assert steps == [at_3, torch.load(out, weights_only=False)["env_steps"]], steps
    assert [e.step for e in acc.Scalars("stages/grasp_cube")] == steps
