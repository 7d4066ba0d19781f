"""Benchmark of the HiRE potential against its floor, a bare bf16 GEMM of the same shape, and its accuracy.

For N in --states and M in --refs (M - 256 offline references + 128 online successes + 128 failures, in
DINOv2's layout: 2 cameras x 256 patches x 384 dims, F = 196,608), times
  - `hire_potential` as the scripts run it (`similarity`: on the CPU two bf16 GEMMs, the second forming
    the first one's rounding residual in float32; on CUDA one bf16 GEMM with a float32 output),
  - the previous implementation (the whole store upcast to float32 in 256 MiB slices on every call),
  - the floor: `x @ refs.T` in bf16 (bf16 output), the same shape as the potential's products,
and prints max |Phi - Phi_float64| for the potential and for Phi built on the bf16-output GEMM. The features
are clustered like frames of one scene (cosines ~0.3-1), where bf16's output rounding is largest.

    python benchmarks/potential.py                      # CPU, one thread (about 4 GB of memory)
    python benchmarks/potential.py --device cuda
"""

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hire_dice_rl import flatten_features, hire_potential, log_mean_exp, mixture_log_mean_exp  # noqa: E402
from sparse_dice_rl import resolve_device  # noqa: E402

PAPER = dict(
    kappa_pos=10.0, contrast_weight=0.9, kappa_neg=9.0, pos_online_weight=0.5
)  # kappa- = lambda kappa+


def tokens(count: int, seed: int, shared: torch.Tensor) -> torch.Tensor:
    """[count, C, P, D] float32 tokens around a shared per-patch direction (cosines spread over ~0.3-1)."""
    g = torch.Generator().manual_seed(seed)
    mix = 1.5 * torch.rand(count, 1, 1, 1, generator=g)
    return shared + mix * torch.randn((count, *shared.shape[1:]), generator=g)


def features(count, seed, shared, chunk=128):
    return torch.cat(
        [flatten_features(tokens(min(chunk, count - s), seed + s, shared)) for s in range(0, count, chunk)]
    )


def upcast_similarity(x, refs, chunk_bytes=1 << 28):
    """The previous `similarity`: float32 copies of 256 MiB slices of the store on every call."""
    out = torch.empty(x.shape[0], refs.shape[0], device=x.device)
    xf, rows = x.float(), max(1, chunk_bytes // (4 * refs.shape[1]))
    for i in range(0, refs.shape[0], rows):
        out[:, i : i + rows] = xf @ refs[i : i + rows].float().T
    return out


def phi_from_sims(sim, sizes):
    off, on, neg = torch.split(sim, sizes, dim=1)
    return mixture_log_mean_exp([off, on], [0.5, 0.5], 10.0) - 0.9 * log_mean_exp(neg, 9.0)


def timed(fn, device, repeats):
    fn()  # warm-up (allocations, CUDA kernels)
    if device.type == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    for _ in range(repeats):
        out = fn()
    if device.type == "cuda":
        torch.cuda.synchronize()
    return (time.perf_counter() - t) / repeats, out


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--states", type=int, nargs="+", default=[1, 4, 64, 256])
    p.add_argument("--refs", type=int, nargs="+", default=[512, 4096])
    p.add_argument("--cameras", type=int, default=2)
    p.add_argument("--patches", type=int, default=256)
    p.add_argument("--dim", type=int, default=384)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--repeats", type=int, default=2)
    p.add_argument("--device", default="cpu")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    device = resolve_device(a.device)
    c, pt, d = a.cameras, a.patches, a.dim
    shared = torch.randn(1, c, pt, d, generator=torch.Generator().manual_seed(0))
    print(f"F = {c * pt * d}, device {device}, threads {torch.get_num_threads()}, mean of {a.repeats} calls")
    print("| states N | refs M | Phi (s) | previous upcast (s) | bf16 GEMM floor (s) | Phi / floor "
          "| max abs(dPhi) vs float64 | same with a bf16-output GEMM |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|")
    for m in a.refs:
        sizes = (m - 256, 128, 128)
        refs = features(m, 1, shared).to(device)
        off, on, neg = torch.split(refs, sizes)
        for n in a.states:
            x = features(n, 10**9 + n, shared).to(device)
            t_phi, phi = timed(lambda: hire_potential(x, off, on, neg, **PAPER), device, a.repeats)
            t_old, _ = timed(lambda: upcast_similarity(x, refs), device, a.repeats)
            t_bf16, sim_bf16 = timed(lambda: x @ refs.T, device, a.repeats)
            xd = x.double().cpu()
            sim64 = torch.cat([xd @ refs[i : i + 256].double().cpu().T for i in range(0, m, 256)], dim=1)
            ref = phi_from_sims(sim64, sizes)
            err = (phi.double().cpu() - ref).abs().max().item()
            err_bf16 = (phi_from_sims(sim_bf16.double().cpu(), sizes) - ref).abs().max().item()
            print(f"| {n} | {m} | {t_phi:.4f} | {t_old:.4f} | {t_bf16:.4f} | {t_phi / t_bf16:.2f}x | "
                  f"{err:.1e} | {err_bf16:.1e} |", flush=True)  # fmt: skip
    print(f"(Phi range of the last row: {ref.min():.3f} .. {ref.max():.3f})")


if __name__ == "__main__":
    main()
