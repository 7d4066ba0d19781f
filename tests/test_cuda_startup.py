"""Every script's start-up path on a faked one-GPU machine: argument resolution -> setup_torch -> the networks
built on the device. No GPU is needed: torch.cuda answers as a one-GPU machine does, set_device checks its
argument exactly as torch's does (a device without an index is refused there), and module placement is
recorded instead of performed. A script that would stop at its first line of work on a real GPU fails here.
"""

import importlib

import pytest
import torch
import torch.nn as nn
from torch.cuda._utils import _get_device_index

RL_SCRIPTS = ["sparse_dice_rl", "hire_dice_rl", "gcr_dice_rl", "topreward_dice_rl", "robometer_dice_rl"]


@pytest.fixture
def one_gpu(monkeypatch):
    """torch.cuda patched to what a machine with one GPU answers -> {"set_device": [...], "to": [...]}."""
    seen = {"set_device": [], "to": []}

    def set_device(device):
        seen["set_device"].append(_get_device_index(device))  # torch's own check: ValueError without index

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 1)
    monkeypatch.setattr(torch.cuda, "current_device", lambda: 0)
    monkeypatch.setattr(torch.cuda, "set_device", set_device)
    module_to = nn.Module.to

    def to(self, *args, **kwargs):
        device = torch._C._nn._parse_to(*args, **kwargs)[0]
        if device is not None and device.type == "cuda":
            assert device.index is not None, f"module placed on {device}: no index"
            seen["to"].append(device)
            return self  # the weights stay where they are; only the placement is checked
        return module_to(self, *args, **kwargs)

    monkeypatch.setattr(nn.Module, "to", to)
    return seen


@pytest.mark.parametrize("name", ["auto", "cuda"])
def test_resolve_device_gives_an_indexed_cuda_device(one_gpu, name):
    import sparse_dice_rl as rl

    assert rl.resolve_device(name) == torch.device("cuda", 0)
    assert rl.resolve_device("cuda:0") == torch.device("cuda", 0)


@pytest.mark.parametrize("script", RL_SCRIPTS)
def test_rl_script_starts_on_one_gpu(one_gpu, trained, script):
    """parse -> finalize_args -> check_args -> setup_torch -> base policy and Learner on the device."""
    mod = importlib.import_module(script)
    args = mod.parse_args(["--task", "lift", "--device", "auto", "--base-policy", str(trained[0])])
    mod.finalize_args(args)
    mod.check_args(args)
    assert args.device == "cuda:0"  # what the checkpoints record and the logs print
    device = torch.device(args.device)
    mod.setup_torch(device, 0)
    assert one_gpu["set_device"] == [0]
    base, _ = mod.load_base_policy(str(trained[0]), task="lift", device=device)
    learner = mod.Learner(args, base.state_dim)
    assert learner.device == torch.device("cuda", 0)
    assert all(g["fused"] for o in (learner.actor_optim, learner.critic_optim) for g in o.param_groups)
    if script == "hire_dice_rl":
        mod.load_encoder("pixel_patches", None).to(device)
    assert one_gpu["to"] and set(one_gpu["to"]) == {torch.device("cuda", 0)}


def test_bc_pretrain_starts_on_one_gpu(one_gpu, trained):
    import bc_pretrain as bc

    args = bc.parse_args(["--task", "lift", "--device", "auto"])
    bc.finalize_args(args)
    device = bc.resolve_device(args.device)
    bc.setup_torch(device, 0)
    bc.load_base_policy(str(trained[0]), task="lift", device=device)
    assert device == torch.device("cuda", 0) and one_gpu["set_device"] == [0]
    assert set(one_gpu["to"]) == {torch.device("cuda", 0)}


def test_real_yam_starts_on_one_gpu(one_gpu, trained):
    import real_yam

    args = real_yam.parse_args(["--mode", "finetune", "--backend", "fake", "--device", "auto"])
    device = real_yam.resolve_device(args.device)
    real_yam.setup_torch(device, 0)
    base, _ = real_yam.load_base_policy(str(trained[0]), device=device)
    args.device = str(device)
    real_yam.Learner(args, base.state_dim)
    assert device == torch.device("cuda", 0) and one_gpu["set_device"] == [0]
    assert set(one_gpu["to"]) == {torch.device("cuda", 0)}
