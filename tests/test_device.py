"""The device path (--device, checkpoints across devices), the loop's overlap of env steps and updates, and
the speed-ups that must not change results: frozen critic weights in the actor pass, the blocked potential.

CUDA cases are skipped on machines without CUDA; benchmarks/gpu_check.sh runs them on an accelerator."""

import copy

import numpy as np
import pytest
import torch

import hire_dice_rl as hire
import sparse_dice_rl as rl
from conftest import read_rows
from test_sparse_dice_rl import tiny_args as sparse_tiny_args

torch.set_num_threads(1)
cuda = pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA (benchmarks/gpu_check.sh)")


def tiny_args(base_path, **kw):
    """test_sparse_dice_rl's tiny lift run, shorter: updates start at iteration 9 (batch 4, one env)."""
    return sparse_tiny_args(base_path, **dict(batch_size=4, total_iterations=12, save_every=100) | kw)


def random_batch(state_dim, b=8, k=16, seed=0, device="cpu"):
    g = torch.Generator().manual_seed(seed)
    batch = {
        "s": torch.randn(b, state_dim, generator=g),
        "s_next": torch.randn(b, state_dim, generator=g),
        "a": torch.rand(b, rl.NOISE_DIM, generator=g) * 2 - 1,
        "ret": torch.rand(b, generator=g),
        "disc": torch.full((b,), 0.99**2),
        "done": torch.rand(b, generator=g) < 0.3,
    }
    for key in ("base", "base_next"):
        batch[key] = torch.rand(b, k, rl.NOISE_DIM, generator=g) * 2 - 1
    for key in ("nid", "nid_next"):
        batch[key] = torch.randint(0, 2**40, (b,), generator=g)
    return {key: v.to(device) for key, v in batch.items()}


# ---------------------------------------------------------------- --device
def test_resolve_device_names_and_one_line_errors():
    assert rl.resolve_device("cpu") == torch.device("cpu")
    assert rl.resolve_device("auto").type == ("cuda" if torch.cuda.is_available() else "cpu")
    with pytest.raises(ValueError, match="use auto, cpu, cuda or cuda:N"):
        rl.resolve_device("tpu")
    with pytest.raises(ValueError, match="use auto, cpu, cuda or cuda:N"):
        rl.resolve_device("cuda:x")
    if not torch.cuda.is_available():
        with pytest.raises(ValueError, match="no CUDA device; use --device cpu"):
            rl.resolve_device("cuda")
    else:
        with pytest.raises(ValueError, match="CUDA device"):
            rl.resolve_device(f"cuda:{torch.cuda.device_count()}")


def test_glibc_accepts_the_allocator_settings():
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("glibc only")
    assert rl.keep_freed_memory() is True


@pytest.mark.skipif(torch.cuda.is_available(), reason="auto is CUDA here")
def test_device_cpu_and_auto_give_identical_runs(trained, tmp_path):
    out = {}
    for name in ("cpu", "auto"):
        out[name] = tmp_path / f"{name}.pt"
        rl.train(tiny_args(trained[0], device=name, output=str(out[name])))
    a, b = (torch.load(out[n], weights_only=False) for n in ("cpu", "auto"))
    assert a["learner"]["critic_updates"] > 0
    for part in ("actor", "critics", "target"):
        for k, v in a["learner"][part].items():
            assert torch.equal(v, b["learner"][part][k]), f"{part}.{k}"
    rows = [read_rows(out[n]) for n in ("cpu", "auto")]
    np.testing.assert_array_equal(rows[0]["rewards"], rows[1]["rewards"])


def test_overlap_stales_the_replay_by_exactly_one_chunk(trained, tmp_path):
    """Overlapped, an iteration's updates run before its chunk is stored: they start one iteration later."""
    counts = {}
    for overlap in (True, False):
        path = tmp_path / f"{overlap}.pt"
        rl.train(tiny_args(trained[0], overlap_env=overlap, output=str(path)))
        counts[overlap] = torch.load(path, weights_only=False)["learner"]["critic_updates"]
    assert counts[False] - counts[True] == 2  # updates_per_iteration
    assert counts[True] > 0


def test_learner_checkpoint_loads_on_a_fresh_learner_with_map_location(tmp_path):
    args = rl.Args(
        base_action_cache=True, bc_weight=50.0, hidden_dim=16, num_critics=3, device="cpu", actor_every=1
    )
    lrn = rl.Learner(args, 20)
    lrn.update(random_batch(20), torch.ones(8, dtype=torch.bool), None, torch.Generator().manual_seed(0))
    torch.save(lrn.state_dict(), tmp_path / "l.pt")
    fresh = rl.Learner(args, 20)
    fresh.load_state_dict(torch.load(tmp_path / "l.pt", map_location="cpu", weights_only=False))
    for a, b in zip(
        lrn.actor_optim.state_dict()["state"].values(), fresh.actor_optim.state_dict()["state"].values()
    ):
        assert torch.equal(a["exp_avg"], b["exp_avg"])
    for k, v in lrn.critics.state_dict().items():
        assert torch.equal(v, fresh.critics.state_dict()[k])


def test_learner_resume_keeps_this_devices_fused_adam(tmp_path):
    """A checkpoint of an unfused (CPU) optimiser resumed where Adam is fused (CUDA) stays fused: the
    saved settings would otherwise replace the new ones. Fused Adam also runs on the CPU, so this is real."""
    args = rl.Args(
        base_action_cache=True, bc_weight=50.0, hidden_dim=16, num_critics=3, device="cpu", actor_every=1
    )
    gen = torch.Generator().manual_seed(0)
    lrn = rl.Learner(args, 20)
    lrn.update(random_batch(20), torch.ones(8, dtype=torch.bool), None, gen)
    fused = rl.Learner(args, 20)
    for optim in (fused.actor_optim, fused.critic_optim):
        for group in optim.param_groups:
            group["fused"] = True  # as a CUDA learner builds it
    fused.load_state_dict(lrn.state_dict())
    for optim in (fused.actor_optim, fused.critic_optim):
        assert all(g["fused"] for g in optim.param_groups)
        assert all(s["step"].dtype == torch.float32 for s in optim.state.values())
    fused.update(random_batch(20, seed=1), torch.ones(8, dtype=torch.bool), None, gen)  # the fused step runs
    back = rl.Learner(args, 20)
    back.load_state_dict(fused.state_dict())  # and a fused checkpoint resumes unfused on the CPU
    assert not any(g["fused"] for g in back.actor_optim.param_groups)


def test_batches_cross_to_the_device_in_their_storage_dtype():
    """to_torch: the float16 base-action cache arrives as float32 with the same values; float64 -> float32."""
    cache = np.random.default_rng(0).uniform(-1, 1, (4, 16, 56)).astype(np.float16)
    out = rl.to_torch({"base": cache, "ret": np.ones(4), "done": np.zeros(4, bool)})
    assert out["base"].dtype == torch.float32 and torch.equal(out["base"], torch.from_numpy(cache).float())
    assert out["ret"].dtype == torch.float32 and out["done"].dtype == torch.bool


def test_bc_random_state_round_trips_and_reads_old_checkpoints():
    import bc_pretrain as bc

    cpu = torch.device("cpu")
    state = bc.torch_rng_state(cpu)
    assert state["cuda"] is None  # a CPU run has no device stream; on CUDA it is saved beside the CPU's
    first = torch.rand(5)
    bc.set_torch_rng_state(state, cpu)
    assert torch.equal(torch.rand(5), first)
    bc.set_torch_rng_state(state["cpu"], cpu)  # a checkpoint from before: the CPU state alone
    assert torch.equal(torch.rand(5), first)


def test_float32_store_is_chosen_without_bf16_units_and_is_exact(monkeypatch, tmp_path):
    """feature_dtype reads the CPU's flags; a float32 store gives Phi's products in one float32 GEMM."""
    cpuinfo, meminfo = tmp_path / "cpuinfo", tmp_path / "meminfo"
    meminfo.write_text("MemTotal: 1000 kB\nMemAvailable: 4000000 kB\n")
    real_path = hire.Path
    files = {"/proc/cpuinfo": cpuinfo, "/proc/meminfo": meminfo}
    monkeypatch.setattr(hire, "Path", lambda p: real_path(files.get(str(p), p)))
    for flags, store, dtype in [
        ("fpu avx2 fma", 0, torch.float32),
        ("fpu avx2 avx512_bf16", 0, torch.bfloat16),
        ("fpu avx2 amx_bf16 amx_tile", 0, torch.bfloat16),
        ("fpu avx2 fma", 4 * 10**9, torch.bfloat16),  # 4 GB of float32 store, 4 GB free: bf16 after all
    ]:
        cpuinfo.write_text(f"processor: 0\nflags\t\t: {flags}\n")
        assert hire.feature_dtype(torch.device("cpu"), store)[0] == dtype, flags
    g = torch.Generator().manual_seed(3)
    x = torch.nn.functional.normalize(torch.randn(4, 300, generator=g), dim=1)
    refs = torch.nn.functional.normalize(x[:1] + 0.2 * torch.randn(9, 300, generator=g), dim=1)
    fifo = hire.FeatureFIFO(16, 300, dtype=torch.float32)
    fifo.add(refs)
    got = hire.similarity(x, fifo.features())
    assert fifo.features().dtype == torch.float32
    assert (got.double() - x.double() @ refs.double().T).abs().max() < 1e-6


# ---------------------------------------------------------------- speed-ups that keep results
def test_actor_pass_accumulates_no_critic_weight_gradients():
    """One update with an actor step: every critic parameter receives exactly one gradient (the critic
    loss's); the actor still gets its gradient through the critics."""
    lrn = rl.Learner(
        rl.Args(base_action_cache=True, bc_weight=50.0, hidden_dim=16, num_critics=3, actor_every=1), 20
    )
    torch.nn.init.normal_(lrn.actor.net[-1].weight, std=0.01)
    calls = {id(p): 0 for p in lrn.critics.parameters()}
    hooks = [
        p.register_post_accumulate_grad_hook(lambda p: calls.__setitem__(id(p), calls[id(p)] + 1))
        for p in lrn.critics.parameters()
    ]
    before = copy.deepcopy(lrn.actor.state_dict())
    lrn.update(random_batch(20), torch.ones(8, dtype=torch.bool), None, torch.Generator().manual_seed(0))
    for h in hooks:
        h.remove()
    assert set(calls.values()) == {1}
    assert all(p.requires_grad for p in lrn.critics.parameters())  # switched back on for the next step
    moved = [not torch.equal(v, lrn.actor.state_dict()[k]) for k, v in before.items()]
    assert any(moved), "the actor did not learn through the frozen critics"


def test_actor_loss_gradient_is_unchanged_by_freezing_the_critics():
    lrn = rl.Learner(rl.Args(base_action_cache=True, bc_weight=50.0, hidden_dim=16, num_critics=3), 20)
    torch.nn.init.normal_(lrn.actor.net[-1].weight, std=0.01)
    batch, online = random_batch(20), torch.arange(8) < 5
    z = rl.chunk_noises(1, batch["nid"], 16)
    grads = []
    for frozen in (False, True):
        lrn.actor.zero_grad(set_to_none=True)
        lrn.critics.requires_grad_(not frozen)
        rl.actor_loss(lrn.actor, lrn.critics, batch, z, batch["base"], online, 50.0)[0].backward()
        grads.append([p.grad.clone() for p in lrn.actor.parameters()])
    lrn.critics.requires_grad_(True)
    for a, b in zip(*grads):
        torch.testing.assert_close(a, b, rtol=0, atol=0)


@pytest.mark.parametrize("n, m, f", [(1, 5, 37), (4, 130, 9000), (64, 7, 100)])
def test_similarity_equals_float64_where_a_bf16_gemm_would_not(n, m, f):
    """The two-GEMM form keeps ~16 bits of sim; a plain bf16 GEMM (its first half) is off by ~1e-3 here."""
    g = torch.Generator().manual_seed(n + m)
    x = torch.nn.functional.normalize(torch.randn(n, f, generator=g), dim=1)
    refs = torch.nn.functional.normalize(x[:1] + 0.2 * torch.randn(m, f, generator=g), dim=1).bfloat16()
    x = x.bfloat16()
    ref = x.double() @ refs.double().T
    got = hire.similarity(x, refs)
    assert got.dtype == torch.float32 and got.shape == (n, m)
    assert (got.double() - ref).abs().max() < 1e-5
    assert (x @ refs.T).double().sub(ref).abs().max() > 1e-4  # what the compensation removes
    assert hire.similarity(x, refs[:0]).shape == (n, 0)


def test_potential_on_similar_frames_equals_float64():
    """Frames of one scene have sims near 1, where a bf16 *output* would be off by up to 2e-3."""
    g = torch.Generator().manual_seed(0)
    shared = torch.randn(1, 2, 16, 32, generator=g)

    def tok(n):
        return shared + 0.4 * torch.rand(n, 1, 1, 1, generator=g) * torch.randn(n, 2, 16, 32, generator=g)

    x, off, on, neg = (hire.flatten_features(tok(n)) for n in (6, 50, 9, 11))
    s = [x.double() @ r.double().T for r in (off, on, neg)]
    assert s[0].min() > 0.8  # the regime that matters
    ref = hire.mixture_log_mean_exp(s[:2], [0.5, 0.5], 10.0) - 0.9 * hire.log_mean_exp(s[2], 9.0)
    phi = hire.hire_potential(
        x, off, on, neg, kappa_pos=10.0, contrast_weight=0.9, kappa_neg=9.0, pos_online_weight=0.5
    )
    assert (phi.double() - ref).abs().max() < 2e-6  # a plain bf16 GEMM: ~3e-4


# ---------------------------------------------------------------- CUDA (gpu_check.sh)
@cuda
def test_cuda_learner_update_matches_cpu():
    torch.backends.cuda.matmul.allow_tf32 = False
    cpu = rl.Learner(
        rl.Args(
            base_action_cache=True, bc_weight=50.0, hidden_dim=64, num_critics=4, actor_every=1, device="cpu"
        ),
        20,
    )
    gpu = rl.Learner(
        rl.Args(
            base_action_cache=True, bc_weight=50.0, hidden_dim=64, num_critics=4, actor_every=1, device="cuda"
        ),
        20,
    )
    gpu.load_state_dict(cpu.state_dict())
    online = torch.arange(8) < 6
    out = []
    for lrn, dev in ((cpu, "cpu"), (gpu, "cuda")):
        stats = lrn.update(
            random_batch(20, device=dev), online.to(dev), None, torch.Generator().manual_seed(0)
        )
        out.append({k: float(v) for k, v in stats.items()})
    for k in out[0]:
        assert out[1][k] == pytest.approx(out[0][k], rel=1e-4, abs=1e-5), k
    for k, v in cpu.critics.state_dict().items():
        torch.testing.assert_close(gpu.critics.state_dict()[k].cpu(), v, rtol=1e-4, atol=1e-5)


@cuda
def test_cuda_checkpoint_loads_on_cpu(tmp_path):
    gpu = rl.Learner(
        rl.Args(
            base_action_cache=True, bc_weight=50.0, hidden_dim=16, num_critics=3, device="cuda", actor_every=1
        ),
        20,
    )
    gpu.update(random_batch(20, device="cuda"), torch.ones(8, dtype=torch.bool, device="cuda"), None,
               torch.Generator().manual_seed(0))  # fmt: skip
    rl.save_atomic(gpu.state_dict(), tmp_path / "g.pt")
    cpu = rl.Learner(
        rl.Args(base_action_cache=True, bc_weight=50.0, hidden_dim=16, num_critics=3, device="cpu"), 20
    )
    cpu.load_state_dict(torch.load(tmp_path / "g.pt", map_location="cpu", weights_only=False))
    for k, v in gpu.critics.state_dict().items():
        assert torch.equal(cpu.critics.state_dict()[k], v.cpu())


@cuda
def test_cuda_similarity_and_base_policy_match_cpu():
    g = torch.Generator().manual_seed(1)
    x = torch.nn.functional.normalize(torch.randn(4, 5000, generator=g), dim=1).bfloat16()
    refs = torch.nn.functional.normalize(x[:1].float() + 0.3 * torch.randn(300, 5000, generator=g), dim=1)
    refs = refs.bfloat16()
    ref = x.double() @ refs.double().T
    assert (hire.similarity(x.cuda(), refs.cuda()).cpu().double() - ref).abs().max() < 1e-5
    cfg = dict(policy="diffusion", cameras=["a"], image_size=32, crop=29, dropout=0.0, denoised_clip=1.0, resnet_width=8, unet_base=16,
               ddpm_steps=50, ddim_steps=10, flow_steps=20)  # fmt: skip
    torch.backends.cudnn.allow_tf32 = False
    base = rl.BasePolicy(cfg).eval()
    rgb = torch.randint(0, 256, (3, 1, 32, 32, 3), dtype=torch.uint8, generator=g).numpy()
    z = torch.randn(3, 8, 7, generator=g)
    a_cpu = base.act(rgb, np.zeros((3, 9), np.float32), z)
    a_gpu = base.to("cuda").act(rgb, np.zeros((3, 9), np.float32), z)
    np.testing.assert_allclose(a_gpu, a_cpu, atol=1e-4)


@cuda
def test_cuda_compiled_learner_matches_eager():
    args = rl.Args(
        base_action_cache=True, bc_weight=50.0, hidden_dim=64, num_critics=4, actor_every=1, device="cuda"
    )
    eager, compiled = rl.Learner(args, 20), rl.Learner(rl.Args(**vars(args) | {"compile": True}), 20)
    compiled.load_state_dict(eager.state_dict())
    online = torch.ones(8, dtype=torch.bool, device="cuda")
    out = [
        {k: float(v) for k, v in lrn.update(random_batch(20, device="cuda"), online, None,
                                             torch.Generator().manual_seed(0)).items()}
        for lrn in (eager, compiled)
    ]  # fmt: skip
    for k in out[0]:
        assert out[1][k] == pytest.approx(out[0][k], rel=1e-3, abs=1e-4), k


def test_cpu_scale_sets_the_update_count_before_the_task_default():
    """--cpu-scale's 4 gradient steps per iteration used to be pre-empted by the task default (20)."""
    args = rl.Args(task="lift", cpu_scale=True)
    departures = rl.finalize_args(args)
    assert args.updates_per_iteration == 4 and "updates_per_iteration = 4 (paper 20)" in departures
    explicit = rl.Args(task="lift", cpu_scale=True, updates_per_iteration=7)
    rl.finalize_args(explicit)
    assert explicit.updates_per_iteration == 7
    paper = rl.Args(task="tool_hang")
    rl.finalize_args(paper)
    assert paper.updates_per_iteration == 10 and paper.device in ("cpu", "cuda")


def test_similarity_survives_the_shape_that_kills_torch_bf16_gemm():
    """8 states x 196,608 features (2 DINOv2 cameras) crash torch 2.13's CPU bf16 GEMM with SIGFPE:
    run in a child process, so a regression fails this test instead of killing the suite."""
    import subprocess
    import sys
    from pathlib import Path

    code = (
        "import torch, hire_dice_rl as h\n"
        "g = torch.Generator().manual_seed(0)\n"
        "x = torch.nn.functional.normalize(torch.randn(8, 196608, generator=g), dim=1).bfloat16()\n"
        "r = torch.nn.functional.normalize(torch.randn(40, 196608, generator=g), dim=1).bfloat16()\n"
        "err = (h.similarity(x, r).double() - x.double() @ r.double().T).abs().max().item()\n"
        "print('max error', err)\n"
        "assert err < 1e-5\n"
    )
    root = Path(__file__).resolve().parents[1]
    out = subprocess.run([sys.executable, "-c", code], cwd=root, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, f"similarity died (return code {out.returncode}): {out.stderr[-500:]}"
    assert "max error" in out.stdout


@pytest.mark.parametrize("overlap, num_envs", [(True, 2), (False, 1)])  # async workers; the sequential loop
def test_both_loops_resume_bit_exactly(trained, tmp_path, overlap, num_envs):
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    kw = dict(overlap_env=overlap, num_envs=num_envs, total_iterations=12, save_every=6)
    rl.train(tiny_args(trained[0], output=str(a), **kw))
    rl.train(tiny_args(trained[0], output=str(b), **kw | dict(total_iterations=6)))
    rl.train(tiny_args(trained[0], output=str(b), resume=str(b), **kw))
    ca, cb = torch.load(a, weights_only=False), torch.load(b, weights_only=False)
    assert ca["learner"]["critic_updates"] == cb["learner"]["critic_updates"] > 0
    ra, rb = read_rows(a), read_rows(b)
    np.testing.assert_array_equal(ra["states"], rb["states"])
    for part in ("actor", "critics", "target"):
        for k, v in ca["learner"][part].items():
            assert torch.equal(v, cb["learner"][part][k]), f"{part}.{k} differs after resume"
