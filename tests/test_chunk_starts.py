"""Every-step chunk starts (the release's replay, `--chunk-starts every-step`): the rows ChunkStarts writes on
scripted episodes whose frames carry their step, the n-step windows the replay builds from them, and the
n-step shaped target at every start step against the release's (the reference of test_release_magnitudes)."""

import numpy as np
import pytest
from test_release_magnitudes import GAMMA, N_STEP, release_targets, traces

import hire_dice_rl as hp
import sparse_dice_rl as rl

T_A = rl.CHUNK
FRAME = (1, 1, 1, 3)  # the frames' pixels are never read: proprio[:2] = (step in the episode, episode id)


class StepRecipe:
    """A recipe that reads each frame's (step, episode) and returns reward(start step, end step, r_sparse)
    for a chunk; it checks that every lane's chain of calls stays inside one episode."""

    def __init__(self, num_envs, reward):
        self.prev, self.reward, self.calls = np.full((num_envs, 2), -1.0), reward, 0

    def reset(self, obs, mask):
        idx = np.flatnonzero(mask)
        self.prev[idx] = obs["proprio"][idx, :2]

    def __call__(self, next_obs, r_sparse, terminated, truncated, idx=None):
        idx = np.arange(len(self.prev)) if idx is None else idx
        end = next_obs["proprio"][:, :2]
        assert (end[:, 1] == self.prev[idx, 1]).all(), "a lane's chunk crossed an episode boundary"
        assert (end[:, 0] > self.prev[idx, 0]).all()
        r = np.array([self.reward(a, b, rs) for a, b, rs in zip(self.prev[idx, 0], end[:, 0], r_sparse)])
        self.prev[idx] = end
        self.calls += len(idx)
        return r.astype(np.float32)


def drive(lengths, iterations, reward, successes=None):
    """Scripted envs: env e runs episodes of lengths[e] (then an endless one), episode k a success when
    successes[e][k]. Every frame's proprio is (step, episode id); the chunk's actions are their step
    numbers; states are (step, episode id). -> (rows of every add, episodes {id: (length, success)})."""
    num_envs = len(lengths)
    starts = rl.ChunkStarts(num_envs, T_A, 2)
    recipe = StepRecipe(num_envs * T_A, reward)
    queue = [list(x) + [10**6] for x in lengths]
    wins = [list(x) for x in (successes or [[k % 2 == 0 for k in range(len(x))] for x in lengths])]
    episode, chunk_no, episodes = np.arange(num_envs) * 100, np.zeros(num_envs, int), {}

    def frames(step_of):  # step_of [E, n] -> obs arrays
        prop = np.zeros((*step_of.shape, rl.PROPRIO_DIM), np.float32)
        prop[..., 0], prop[..., 1] = step_of, episode.reshape(-1, *([1] * (step_of.ndim - 1)))
        return prop

    reset = {"rgb": np.zeros((num_envs, *FRAME), np.uint8), "proprio": frames(np.zeros(num_envs))}
    recipe.reset(*starts.lane_zero(reset, np.ones(num_envs, bool)))
    adds = []
    for _ in range(iterations):
        length = np.array([queue[e][0] for e in range(num_envs)])
        first = T_A * chunk_no
        steps = np.minimum(T_A, length - first)
        done = first + steps == length
        win = np.array([bool(wins[e][0]) if wins[e] else False for e in range(num_envs)])
        terminated, truncated = done & win, done & ~win
        step_of = first[:, None] + np.minimum(np.arange(T_A), steps[:, None] - 1) + 1  # padded: the last
        prop = frames(step_of)
        obs = {
            "rgb": np.zeros((num_envs, *FRAME), np.uint8),
            "proprio": prop[:, -1],
            "rgb_steps": np.zeros((num_envs, T_A, *FRAME), np.uint8),
            "proprio_steps": prop,
        }
        s = frames(first)[:, :2]
        chunk = np.repeat(first[:, None] + np.arange(T_A), 7, axis=1).astype(np.float32)
        step_s = np.concatenate([prop[:, :-1, :2], np.zeros((num_envs, 1, 2), np.float32)], 1)
        rows, lane0 = starts(recipe, s, chunk, step_s, obs, terminated, truncated, steps)
        np.testing.assert_array_equal(lane0, rows[2][::T_A])
        adds.append(rows)
        for e in np.flatnonzero(done):
            episodes[int(episode[e])] = (int(length[e]), bool(win[e]))
            queue[e].pop(0)
            wins[e] = wins[e][1:]
            episode[e] += 1
        chunk_no = np.where(done, 0, chunk_no + 1)
        fresh = {"rgb": np.zeros((num_envs, *FRAME), np.uint8), "proprio": frames(np.zeros(num_envs))}
        recipe.reset(*starts.lane_zero(fresh, done))
    return adds, episodes, num_envs


LENGTHS = [[21, 16, 5, 40, 8], [8, 33, 12, 1, 17]]  # mid-chunk ends, chunk-aligned ends, shorter than a chunk


def test_every_start_step_is_one_row_with_its_own_chunk():
    adds, episodes, num_envs = drive(LENGTHS, 40, lambda a, b, rs: 1000.0 * a + b)
    seen = {}
    for s, a, r, done, hole in adds:
        for v in np.flatnonzero(~hole):
            t, ep = int(s[v, 0]), int(s[v, 1])
            assert v % T_A == t % T_A, "a chunk starting at step t lives in lane t mod T_a"
            if ep not in episodes:  # the episode still running at the end
                continue
            length, _ = episodes[ep]
            commanded = -(-length // T_A) * T_A  # the last chunk is commanded whole, the rest repeats its end
            want = np.minimum(t + np.arange(T_A), commanded - 1)
            np.testing.assert_array_equal(a[v].reshape(T_A, 7), np.repeat(want[:, None], 7, 1))
            assert r[v] == 1000.0 * t + min(t + T_A, length), "its reward is on its own start and end frames"
            assert done[v] == (t + T_A >= length)
            assert (ep, t) not in seen
            seen[ep, t] = True
    for ep, (length, _) in episodes.items():  # every step of every finished episode starts one chunk
        assert sorted(t for e, t in seen if e == ep) == list(range(length)), ep


def test_the_replay_windows_follow_each_lane_and_never_read_a_hole():
    adds, episodes, num_envs = drive(LENGTHS, 40, lambda a, b, rs: 1.0)
    replay = rl.ChunkReplay(10**4, num_envs * T_A, 2, 0, holes=True)
    for k, (s, a, r, done, hole) in enumerate(adds):
        s = np.where(hole[:, None], -1.0, s)  # a hole read anywhere shows as step -1
        replay.add(s, a, r, done, replay.next_nids(), None, hole)
    n = replay.num_valid(N_STEP)
    t, e = np.meshgrid(np.arange(n), np.arange(replay.num_envs), indexing="ij")
    t, e = t.ravel(), e.ravel()
    ok = ~replay.invalid[replay.phys(t), e]
    w = replay.n_step_window(t[ok], e[ok], N_STEP, GAMMA)
    for i in range(len(w["s"])):
        start, ep = w["s"][i]
        assert start >= 0
        if ep not in episodes:
            continue
        length = episodes[ep][0]
        chunks = min(N_STEP, -(-(length - int(start)) // T_A))  # until the chunk that holds the end
        assert w["done"][i] == (start + chunks * T_A >= length)
        assert w["ret"][i] == pytest.approx(sum(GAMMA**m for m in range(chunks)))
        if not w["done"][i]:
            np.testing.assert_array_equal(w["s_next"][i], [start + N_STEP * T_A, ep])
    batch = replay.sample(2000, N_STEP, GAMMA, np.random.default_rng(0))
    assert (batch["s"][:, 0] >= 0).all(), "a hole was sampled"


@pytest.mark.parametrize("name", ["ramp", "walk0", "walk1"])
def test_n_step_shaping_at_every_start_equals_the_releases(name):
    """The default shaping on every-step rows: at every start step away from the episode's end (not only the
    chunk boundaries) the n-step shaping averages the release's to within 10 %; the sparse part is exact up
    to the release's rounding of the success's discount."""
    phi, success = next((p, ok) for n, p, ok in traces() if n == name)
    steps, w = len(phi) - 1, 0.8
    sparse = np.zeros(steps + 1)
    sparse[-1] = float(success)
    c, g = hp.shaping_constants("release", GAMMA, T_A, N_STEP)
    targets = {}
    for part in ("shaping", "sparse"):

        def reward(a, b, rs, part=part):
            r = float(hp.shaped_reward(rs, phi[int(a)], phi[int(b)], 0.0, w * c, g, "hire"))
            return r - rs if part == "shaping" else rs

        adds, _, num_envs = drive([[steps]], (steps + T_A) // T_A + 2, reward, [[success]])
        replay = rl.ChunkReplay(10**4, num_envs * T_A, 2, 0, holes=True)
        for s, a, r, done, hole in adds:
            replay.add(s, a, r, done, replay.next_nids(), None, hole)
        t, e = np.meshgrid(np.arange(replay.rows), np.arange(T_A), indexing="ij")
        ok = ~replay.invalid[t.ravel(), e.ravel()]
        win = replay.n_step_window(t.ravel()[ok], e.ravel()[ok], N_STEP, GAMMA)
        targets[part] = {int(s[0]): ret for s, ret in zip(win["s"], win["ret"]) if s[1] == 0}
    release = release_targets(phi, sparse, w)
    assert sorted(targets["shaping"]) == list(range(steps)), "a target from every start step"
    for t in release:  # the success discounted by the chunks to the one that holds it; the release's sum
        # counts it in the chunk that ends on it, at offset k = T - T_a - t, discounted gamma^(k // T_a):
        # one gamma less where T - t is not a multiple of T_a
        extra = GAMMA if (steps - t) % T_A else 1.0
        assert targets["sparse"][t] == pytest.approx(extra * release[t][1], abs=1e-6)
    inner = [t for t in release if t + (N_STEP + 1) * T_A <= steps]
    mine = np.array([targets["shaping"][t] for t in inner])
    theirs = np.array([release[t][0] for t in inner])
    print(
        f"{name}: mean n-step shaping over {len(inner)} start steps {mine.mean():+.5f} vs release "
        f"{theirs.mean():+.5f}; largest per-start error {np.abs(mine - theirs).max():.5f} against a mean "
        f"size {np.abs(theirs).mean():.5f}"
    )
    assert abs(mine.mean() - theirs.mean()) <= 0.1 * abs(theirs.mean())


def test_paper_scale_starts_every_step_and_cpu_scale_per_chunk():
    for mod in (hp, rl):
        assert mod.fill_task_defaults(mod.Args(task="stack_three")).chunk_starts == "every-step"
        cpu = mod.Args(task="lift", cpu_scale=True)
        mod.finalize_args(cpu)
        assert cpu.chunk_starts == "per-chunk"
    bad = rl.fill_task_defaults(rl.Args(task="lift", base_action_cache=True))
    with pytest.raises(rl.ArgumentError, match="--no-base-action-cache"):
        rl.check_args(bad)


def test_hire_lanes_keep_their_own_potential_and_feed_the_buffers_from_lane_zero(trained, tmp_path):
    """Every lane's shaping uses its own last Phi; only lane 0 (the executed chunks) feeds B+_on, B- and the
    gate's episode sums, so every-step starts put no more frames into the buffers than per-chunk ones."""
    import torch

    base, ckpt = hp.load_base_policy(trained[0], task="lift")
    expert = hp.ExpertDemos(ckpt["meta"]["dataset"], "lift", None, base, ckpt["meta"]["render"])
    args = hp.Args(
        task="lift", encoder="pixel_patches", feature_cache=str(tmp_path), neg_frames_per_failure=2
    )
    args = hp.fill_task_defaults(args)
    assert args.chunk_starts == "every-step"
    lanes = 2 * T_A
    recipe = hp.RewardRecipe(args, lanes, base, expert)
    rng = np.random.default_rng(0)
    first = rng.integers(0, 256, (lanes, 2, 32, 32, 3), dtype=np.uint8)
    recipe.reset({"rgb": first}, np.ones(lanes, bool))
    idx = np.array([3, T_A, T_A + 5])  # env 0 lane 3, env 1 lanes 0 and 5: a success, a timeout, a timeout
    end = rng.integers(0, 256, (3, 2, 32, 32, 3), dtype=np.uint8)
    term, trunc = np.array([True, False, False]), np.array([False, True, True])
    phi0, phi1 = recipe.potential(recipe.encode(first[idx])), recipe.potential(recipe.encode(end))  # B- empty
    r = recipe({"rgb": end}, term.astype(np.float32), term, trunc, idx)
    c, g = hp.shaping_constants(args.shaping_scale, args.gamma, T_A, args.n_step)
    want = hp.shaped_reward(torch.as_tensor(term, dtype=torch.float32), phi0, phi1, 0.0, c, g, "hire")
    np.testing.assert_allclose(r, want.numpy(), rtol=1e-5, atol=1e-6)
    assert len(recipe.pos_buffer.online) == 0, "lane 3's success is not an executed chunk's"
    torch.testing.assert_close(recipe.neg_buffer.ordered(), recipe.encode(np.stack([first[T_A], end[1]])))
    assert len(recipe.shaping_sums) == 1
