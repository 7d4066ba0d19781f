"""Benchmark of the HiRE potential against its floor, a bare bf16 GEMM of the same shape, and its accuracy.

For N in --states and M in --refs (M - 256 offline references + 128 online successes + 128 failures, in
DINOv2's layout: 2 cameras x 256 patches x 384 dims, F = 196,608), times
  - `hire_potential` as the scripts run it, for each --store dtype (bf16 store, `similarity`: on the CPU
    two bf16 GEMMs, the second forming the first one's rounding residual in float32, on CUDA one bf16 GEMM
    with a float32 output; float32 store, the scripts' choice on CPUs without bf16 units: one float32 GEMM),
  - the previous implementation (the whole store upcast to float32 in 256 MiB slices on every call),
  - the floor: `x @ refs.T` in bf16 (bf16 output), the same shape as the potential's products,
and prints max |Phi - Phi_float64| for the potential, against float64 on the *stored* features (the
products' error) and on the raw float32 features (what the store's rounding adds), and for Phi built on the
bf16-output GEMM. The features are clustered like frames of one scene (cosines ~0.3-1), where bf16's output
rounding is largest. The first line names the CPU and its bf16 units: a timing means nothing without it.

    python benchmarks/potential.py                      # CPU, one thread (about 4 GB of memory)
    python benchmarks/potential.py --device cuda
"""

import argparse
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
from hire_dice_rl import (  # noqa: E402
    feature_dtype,
    flatten_features,
    hire_potential,
    log_mean_exp,
    mixture_log_mean_exp,
)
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
    """flatten_features of `count` tokens in float32 (the raw features; a store rounds them to its dtype)."""
    return torch.cat(
        [
            flatten_features(tokens(min(chunk, count - s), seed + s, shared), torch.float32)
            for s in range(0, count, chunk)
        ]
    )


def upcast_similarity(x, refs, chunk_bytes=1 << 28):
    """The previous `similarity`: float32 copies of 256 MiB slices of the store on every call."""
    out = torch.empty(x.shape[0], refs.shape[0], device=x.device)
    xf, rows = x.float(), max(1, chunk_bytes // (4 * refs.shape[1]))
    for i in range(0, refs.shape[0], rows):
        out[:, i : i + rows] = xf @ refs[i : i + rows].float().T
    return out


def float64_sims(x, refs):
    xd = x.double().cpu()
    return torch.cat([xd @ refs[i : i + 256].double().cpu().T for i in range(0, len(refs), 256)], dim=1)


def phi_from_sims(sim, sizes):
    off, on, neg = torch.split(sim, sizes, dim=1)
    return mixture_log_mean_exp([off, on], [0.5, 0.5], 10.0) - 0.9 * log_mean_exp(neg, 9.0)


def cpu_name(device):
    """The processor, as a timing must name it: the CPU model and its bf16 units, or the GPU."""
    if device.type == "cuda":
        return torch.cuda.get_device_name(device)
    try:
        info = Path("/proc/cpuinfo").read_text()
    except OSError:
        return "CPU"
    model = next(
        (ln.split(":", 1)[1].strip() for ln in info.splitlines() if ln.startswith("model name")), "CPU"
    )
    flags = next((ln for ln in info.splitlines() if ln.startswith("flags")), "").split()
    units = [f for f in ("avx2", "avx512f", "avx512_bf16", "amx_bf16") if f in flags]
    return f"{model}, {'/'.join(units) or 'no AVX2'}"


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
    p.add_argument("--store", nargs="+", default=["bfloat16", "float32"], choices=["bfloat16", "float32"])
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    device = resolve_device(a.device)
    c, pt, d = a.cameras, a.patches, a.dim
    shared = torch.randn(1, c, pt, d, generator=torch.Generator().manual_seed(0))
    dtype, why = feature_dtype(device)
    print(f"F = {c * pt * d}, device {device} ({cpu_name(device)}), threads {torch.get_num_threads()}, "
          f"mean of {a.repeats} calls; the scripts would store {str(dtype)[6:]} here ({why})")  # fmt: skip
    print("| store | states N | refs M | Phi (s) | previous upcast (s) | bf16 GEMM floor (s) | Phi / floor "
          "| max abs(dPhi) vs float64 on the stored features | vs float64 on the raw features "
          "| with a bf16-output GEMM |")  # fmt: skip
    print("|---|---|---|---|---|---|---|---|---|---|")
    for m in a.refs:
        sizes = (m - 256, 128, 128)
        raw_refs = features(m, 1, shared)
        for store in a.store:
            refs = raw_refs.to(device, getattr(torch, store))
            off, on, neg = torch.split(refs, sizes)
            for n in a.states:
                raw_x = features(n, 10**9 + n, shared)
                x = raw_x.to(device, refs.dtype)
                t_phi, phi = timed(lambda: hire_potential(x, off, on, neg, **PAPER), device, a.repeats)
                bf = refs.bfloat16()
                t_old, _ = timed(lambda: upcast_similarity(x, bf), device, a.repeats)
                t_bf16, sim_bf16 = timed(lambda: x.bfloat16() @ bf.T, device, a.repeats)
                ref = phi_from_sims(float64_sims(x, refs), sizes)
                raw = phi_from_sims(float64_sims(raw_x, raw_refs), sizes)
                err = (phi.double().cpu() - ref).abs().max().item()
                err_raw = (phi.double().cpu() - raw).abs().max().item()
                err_bf16 = (phi_from_sims(sim_bf16.double().cpu(), sizes) - ref).abs().max().item()
                print(f"| {store} | {n} | {m} | {t_phi:.4f} | {t_old:.4f} | {t_bf16:.4f} | {t_phi / t_bf16:.2f}x | "
                      f"{err:.1e} | {err_raw:.1e} | {err_bf16:.1e} |", flush=True)  # fmt: skip
    print(f"(Phi range of the last row: {ref.min():.3f} .. {ref.max():.3f})")


if __name__ == "__main__":
    main()
