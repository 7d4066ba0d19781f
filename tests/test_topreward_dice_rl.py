"""topreward_dice_rl.py: the TOPReward recipe without downloads. A tiny random Qwen3-VL (2 layers, hidden 32,
a 2-block vision tower) and a tokenizer trained here check the scoring path end to end (the prompt, the token
scored, the frame sampling, batching, the clip / delta reward) and our frames -> inputs against the layout of
the installed transformers' Qwen3-VL video processor and processor (read from their source: the module
itself needs torchvision). Then smoke runs of the script on lift with that model, --evaluate and resume."""

import ast
import glob
import inspect
import json
import math
import re
import subprocess
import sys
import types
from pathlib import Path

import numpy as np
import pytest
import torch

import topreward_dice_rl as tr
from conftest import ROOT, assert_one_line_error, read_rows

torch.set_num_threads(1)
SPECIAL = ["<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>", "<|video_pad|>",
           "<|image_pad|>"]  # fmt: skip
LIFT = tr.TASK_INSTRUCTIONS["lift"]


def make_tokenizer():
    """A byte-level BPE trained on the prompts, with Qwen's special tokens and " True" / " False" / "True"
    as whole tokens (as in Qwen's vocabulary)."""
    from tokenizers import AddedToken, Tokenizer, decoders, models, pre_tokenizers, trainers

    tok = Tokenizer(models.BPE())
    tok.pre_tokenizer = pre_tokenizers.ByteLevel(add_prefix_space=False)
    tok.decoder = decoders.ByteLevel()
    corpus = [tr.topreward_text(s) for s in tr.TASK_INSTRUCTIONS.values()] + ["<0.5 seconds> assistant"]
    trainer = trainers.BpeTrainer(vocab_size=400, special_tokens=SPECIAL, show_progress=False,
                                  initial_alphabet=pre_tokenizers.ByteLevel.alphabet())  # fmt: skip
    tok.train_from_iterator(corpus * 5, trainer)
    tok.add_tokens([AddedToken(t, normalized=False) for t in (" True", " False", "True")])
    return tok


@pytest.fixture(scope="module")
def tiny_vlm(tmp_path_factory):
    """Directory of a random Qwen3-VL with 8 px patches (4 LLM tokens per temporal block of 32 px frames)."""
    from transformers import Qwen3VLConfig, Qwen3VLForConditionalGeneration

    out = tmp_path_factory.mktemp("tiny_vlm")
    tok = make_tokenizer()
    ids = {s: tok.token_to_id(s) for s in SPECIAL}
    text = dict(vocab_size=tok.get_vocab_size(), hidden_size=32, intermediate_size=64, num_hidden_layers=2,
                num_attention_heads=2, num_key_value_heads=1, head_dim=16, max_position_embeddings=4096,
                rope_parameters=dict(rope_type="default", rope_theta=10000.0, mrope_section=[4, 2, 2],
                                     mrope_interleaved=True), pad_token_id=ids["<|endoftext|>"])  # fmt: skip
    vision = dict(depth=2, hidden_size=32, intermediate_size=64, num_heads=2, out_hidden_size=32, patch_size=8,
                  temporal_patch_size=2, spatial_merge_size=2, num_position_embeddings=16,
                  deepstack_visual_indexes=[0])  # fmt: skip
    cfg = Qwen3VLConfig(text_config=text, vision_config=vision, image_token_id=ids["<|image_pad|>"],
                        video_token_id=ids["<|video_pad|>"], vision_start_token_id=ids["<|vision_start|>"],
                        vision_end_token_id=ids["<|vision_end|>"], tie_word_embeddings=False)  # fmt: skip
    torch.manual_seed(0)
    Qwen3VLForConditionalGeneration(cfg).save_pretrained(out)
    tok.save(str(out / "tokenizer.json"))
    size = dict(shortest_edge=16 * 16, longest_edge=32 * 32 * 16)  # 16 frames of 32 px fit
    (out / "video_preprocessor_config.json").write_text(
        json.dumps(
            dict(
                patch_size=8,
                temporal_patch_size=2,
                merge_size=2,
                image_mean=[0.5] * 3,
                image_std=[0.5] * 3,
                size=size,
            )
        )  # fmt: skip
    )
    return out


@pytest.fixture(scope="module")
def vlm(tiny_vlm):
    model, tok, path = tr.load_vlm(str(tiny_vlm), torch.device("cpu"))
    return model, tok, tr.video_layout(path, model.config.vision_config, image_size=32)


def scorer(vlm, **kw):
    model, tok, layout = vlm
    return tr.TopRewardScorer(model, tok, layout, kw.pop("instruction", LIFT), **kw)


def frames(n, size=32, seed=0):
    return np.random.default_rng(seed).integers(0, 256, (n, size, size, 3), dtype=np.uint8)


# ---------------------------------------------------------------- prompt and the token scored
def test_prompt_text_is_topreward_s():
    video = tr.VIDEO_WRAPPER
    assert tr.topreward_text("Lift the cube.") == (
        f"<|im_start|>user\n{video}The above video shows a robot manipulation trajectory that completes the "
        "following task: Lift the cube. Decide whether the above statement is True or not. The answer is: True"
    )
    assert tr.topreward_text("Lift the cube.", chat_template=True) == (
        f"<|im_start|>user\n{video}The above video shows a robot manipulation trajectory that completes the "
        "following task: Lift the cube. Decide whether the above statement is True or not. The answer is:"
        "<|im_end|>\n<|im_start|>assistant\nTrue"
    )


@pytest.mark.parametrize("chat_template, answer", [(False, " True"), (True, "True")])
def test_the_token_scored_is_the_final_true(vlm, chat_template, answer):
    model, tok, _ = vlm
    sc = scorer(vlm, chat_template=chat_template)
    assert sc.answer_id == tok.token_to_id(answer)
    batch = sc.inputs([frames(1), frames(6)])
    for b in range(2):
        p = int(batch["answer_pos"][b])
        assert int(batch["input_ids"][b, p]) == tok.token_to_id(answer)
        assert batch["attention_mask"][b, p + 1 :].sum() == 0  # right padding after the answer
        text = tok.decode(batch["input_ids"][b, : p + 1].tolist(), skip_special_tokens=False)
        tail = (
            "The answer is:<|im_end|>\n<|im_start|>assistant\nTrue"
            if chat_template
            else "The answer is: True"
        )
        assert text.endswith(
            f"following task: {LIFT} Decide whether the above statement is True or not. {tail}"
        )
        assert text.startswith("<|im_start|>user\n<0.") and "seconds><|vision_start|><|video_pad|>" in text
    keys = ("input_ids", "attention_mask", "mm_token_type_ids", "pixel_values_videos", "video_grid_thw")
    with torch.no_grad():
        logits = model(**{k: batch[k] for k in keys}).logits.log_softmax(-1)
    rows = torch.arange(2)
    want = logits[rows, batch["answer_pos"] - 1, sc.answer_id].double().numpy()
    got = tr.answer_log_probs(model, batch)
    np.testing.assert_allclose(got, want, rtol=1e-5, atol=1e-6)
    other = logits[rows, batch["answer_pos"] - 1, tok.token_to_id(" False")].double().numpy()
    assert np.all(np.abs(got - other) > 1e-7)  # the score is that of "True", not of another token


def test_a_tokenizer_that_splits_the_answer_is_refused(vlm):
    from tokenizers import Tokenizer, models, pre_tokenizers

    model, _, layout = vlm
    chars = Tokenizer(models.WordLevel({c: i for i, c in enumerate(SPECIAL + list("abc"))}, unk_token="a"))
    chars.pre_tokenizer = pre_tokenizers.Split("", "isolated")
    with pytest.raises(tr.VLMError):
        tr.TopRewardScorer(model, chars, layout, LIFT)


# ---------------------------------------------------------------- frame sampling
def test_prefix_indices_are_uniform_in_order_and_keep_both_ends():
    for n in range(1, 80):
        idx = tr.prefix_indices(n, 16)
        assert len(idx) == min(n, 16) and idx[0] == 0 and idx[-1] == n - 1
        assert np.all(np.diff(idx) > 0)
        if n > 16:
            gaps = np.diff(idx)
            assert gaps.max() - gaps.min() <= 1 and abs(gaps.mean() - (n - 1) / 15) < 1e-9
    np.testing.assert_array_equal(tr.prefix_indices(31, 16), np.arange(0, 31, 2))


def test_the_video_shows_the_sampled_frames_in_order(vlm):
    sc = scorer(vlm)
    n = 40
    clip = np.repeat(np.arange(n, dtype=np.uint8)[:, None, None, None] * 6, 32, 1).repeat(32, 2).repeat(3, 3)
    batch = sc.inputs([clip])
    t, h, w = batch["video_grid_thw"][0].tolist()
    assert t == 8 and (h, w) == (4, 4)  # 16 frames -> 8 temporal blocks of 2
    px = batch["pixel_values_videos"].reshape(t, h * w, 3, 2, 8, 8)
    shown = (px.mean(dim=(1, 2, 4, 5)) * 0.5 + 0.5) * 255  # [t, 2] frame values, de-normalised
    np.testing.assert_allclose(shown.reshape(-1).numpy(), tr.prefix_indices(n, 16) * 6, atol=1e-3)


# ---------------------------------------------------------------- reward
def test_reward_is_clipped_twice_the_delta_and_zero_for_a_first_query():
    prev = np.array([np.nan, 0.0, 0.0, -1.0, -2.0])
    score = np.array([-3.0, 0.2, 1.0, -5.0, -2.1])
    np.testing.assert_allclose(tr.topreward_rewards(prev, score), [0.0, 0.4, 1.0, -1.0, -0.2], atol=1e-6)
    np.testing.assert_allclose(tr.topreward_rewards(prev, score, scale=1.0, clip=0.5), [0, 0.2, 0.5, -0.5, -0.1],
                               atol=1e-6)  # fmt: skip


class FakeScorer:
    """Scores a prefix by its length and its last frame's mean, and records what it was shown."""

    def __init__(self):
        self.calls = []

    def score(self, prefixes):
        self.calls.append([len(p) for p in prefixes])
        return np.array([0.1 * len(p) + float(p[-1].mean()) / 255 for p in prefixes])


def test_recipe_queries_every_env_per_chunk_and_resumes(tiny_vlm, tmp_path):
    args = tr.Args(task="lift", vlm_model=str(tiny_vlm), vlm_image_size=32, device="cpu")
    recipe = tr.RewardRecipe(args, 2, None, None)
    recipe.scorer = fake = FakeScorer()
    rng = np.random.default_rng(1)
    obs = lambda: {"rgb": rng.integers(0, 256, (2, 2, 32, 32, 3), dtype=np.uint8)}  # noqa: E731
    no = np.zeros(2, bool)
    recipe.reset(obs(), np.ones(2, bool))
    r1 = recipe(obs(), np.zeros(2), no, no)
    np.testing.assert_array_equal(r1, [0.0, 0.0])  # the first query of an episode
    o2 = obs()
    r2 = recipe(o2, np.array([1.0, 0.0]), np.array([True, False]), no)
    l1 = np.array([0.2 + recipe.episodes[i][1].mean() / 255 for i in range(2)])
    l2 = np.array([0.3 + o2["rgb"][i, 0].mean() / 255 for i in range(2)])
    np.testing.assert_allclose(r2, np.clip(2 * (l2 - l1), -1, 1), rtol=1e-5)  # replaces the sparse 1
    assert fake.calls == [[2, 2], [3, 3]]  # one batched query per chunk, the whole episode so far
    recipe.reset(obs(), np.array([True, False]))  # env 0 starts over
    assert [len(e) for e in recipe.episodes] == [1, 3] and np.isnan(recipe.prev[0])
    np.testing.assert_array_equal(recipe.expert_rewards(np.array([0.0, 1.0])), [0.0, 1.0])
    stats = recipe.update(0, [])
    assert stats["topreward/frames_per_query"] == 3 and "topreward/seconds_per_chunk" in stats

    again = tr.RewardRecipe(args, 2, None, None)
    again.scorer = FakeScorer()
    again.load_state_dict(recipe.state_dict())
    probe = obs()
    np.testing.assert_array_equal(again(probe, np.zeros(2), no, no), recipe(probe, np.zeros(2), no, no))
    assert again.scorer.calls[-1] == [2, 4]

    writer = types.SimpleNamespace(images=[], scalars=[], log_dir=str(tmp_path))
    writer.add_image = lambda tag, img, step, dataformats: writer.images.append((tag, img.shape, img.dtype))
    writer.add_scalar = lambda tag, v, step: writer.scalars.append(tag)
    recipe.on_evaluation([o["rgb"][0] for o in (obs(), obs(), obs())], True, writer, 0, [])
    assert writer.images == [("topreward/reward_landscape", (360, 640, 3), np.uint8)]
    assert (tmp_path / "topreward_reward_landscape_0.png").is_file()  # the figure beside the run's checkpoint
    assert fake.calls[-1] == [1, 2, 3]  # every prefix of the evaluation episode


# ---------------------------------------------------------------- batching
def test_batched_scores_equal_one_by_one_with_either_padding(vlm):
    prefixes = [frames(1, seed=1), frames(4, seed=2), frames(21, seed=3)]
    one = np.concatenate([scorer(vlm).score([p]) for p in prefixes])
    for kw in (dict(), dict(padding_side="left"), dict(batch_size=2)):
        np.testing.assert_allclose(scorer(vlm, **kw).score(prefixes), one, rtol=0, atol=2e-5)
    assert len(set(np.round(one, 6))) == 3  # the prefixes do score differently


# ---------------------------------------------------------------- inputs vs the installed processor
def processor_source(module):
    import importlib.util

    spec = importlib.util.find_spec(f"transformers.models.qwen3_vl.{module}")
    return Path(spec.origin).read_text()


def processor_function(module, name, namespace):
    """A function (or a method, by Class.method) of the installed transformers source, compiled alone."""
    tree = ast.parse(processor_source(module))
    cls, _, fn = name.rpartition(".")
    nodes = tree.body
    if cls:
        nodes = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == cls).body
    node = next(n for n in nodes if isinstance(n, ast.FunctionDef) and n.name == fn)
    node.decorator_list, node.returns = [], None
    for a in node.args.args + node.args.kwonlyargs:
        a.annotation = None
    ns = dict(namespace)
    exec(compile(ast.Module([node], []), module, "exec"), ns)
    return ns[fn]


def processor_class_defaults():
    tree = ast.parse(processor_source("video_processing_qwen3_vl"))
    cls = next(n for n in tree.body if isinstance(n, ast.ClassDef) and n.name == "Qwen3VLVideoProcessor")
    out = {}
    for n in cls.body:
        if isinstance(n, ast.Assign) and isinstance(n.targets[0], ast.Name):
            try:
                out[n.targets[0].id] = eval(compile(ast.Expression(n.value), "x", "eval"), {})
            except NameError:
                pass
    return out


def test_layout_defaults_are_the_qwen3_vl_video_processors():
    from transformers.image_utils import IMAGENET_STANDARD_MEAN, IMAGENET_STANDARD_STD

    d, lay = processor_class_defaults(), tr.VideoLayout()
    assert (lay.patch_size, lay.temporal_patch_size, lay.merge_size) == (
        d["patch_size"], d["temporal_patch_size"], d["merge_size"])  # fmt: skip
    assert (lay.min_pixels, lay.max_pixels) == (d["size"]["shortest_edge"], d["size"]["longest_edge"])
    assert lay.fps == d["fps"]
    assert lay.image_mean == tuple(IMAGENET_STANDARD_MEAN) and lay.image_std == tuple(IMAGENET_STANDARD_STD)


def test_size_rule_equals_the_processors_smart_resize():
    smart_resize = processor_function("video_processing_qwen3_vl", "smart_resize", {"math": math})
    lay = tr.VideoLayout()
    for t in (1, 2, 5, 16):
        for h, w in ((32, 32), (84, 84), (96, 96), (224, 224), (240, 240), (100, 300), (1000, 700)):
            want = smart_resize(max(t, 2), h, w, temporal_factor=2, factor=32, min_pixels=lay.min_pixels,
                                max_pixels=lay.max_pixels)  # fmt: skip
            assert tr.video_size(t, h, w, lay) == want, (t, h, w)


def test_pixel_patches_timestamps_and_tokens_equal_the_processors(vlm):
    model, tok, _ = vlm
    patchify = processor_function(
        "video_processing_qwen3_vl", "Qwen3VLVideoProcessor.patchify", {"torch": torch}
    )
    calc = processor_function("processing_qwen3_vl", "Qwen3VLProcessor._calculate_timestamps", {"np": np})
    replace = processor_function("processing_qwen3_vl", "Qwen3VLProcessor.replace_video_token",
                                 {"logger": types.SimpleNamespace(warning_once=print)})  # fmt: skip
    lay = tr.VideoLayout(patch_size=8, image_size=64, min_pixels=16, max_pixels=64 * 64 * 8)
    for n in (1, 5, 6):
        clip = frames(n, size=64, seed=n)
        mine = tr.frames_to_video_inputs(clip, lay)
        x = (torch.from_numpy(clip).permute(0, 3, 1, 2).float() / 255 - 0.5) / 0.5  # 64 px stays 64 px
        want, gt, gh, gw = patchify(None, x[None], 8, 2, 2)
        torch.testing.assert_close(mine["pixel_values"], want[0])
        assert mine["grid_thw"] == (gt, gh, gw)
        fake = types.SimpleNamespace(
            video_processor=types.SimpleNamespace(merge_size=2, temporal_patch_size=2), video_token=tr.VIDEO_PAD,
            vision_start_token=tr.VISION_START, vision_end_token=tr.VISION_END,
        )  # fmt: skip
        fake._calculate_timestamps = lambda idx, fps, m: calc(None, idx, fps, m)
        meta = types.SimpleNamespace(fps=2.0, frames_indices=list(range(n)))
        grid = torch.tensor([mine["grid_thw"]])
        assert tr.video_text(mine) == replace(fake, {"video_grid_thw": grid, "video_metadata": [meta]}, 0)
    batch = scorer(vlm).inputs([frames(5)])  # the pads in the text are the vision tower's merged tokens
    n_pad = int((batch["input_ids"] == model.config.video_token_id).sum())
    assert n_pad == len(batch["pixel_values_videos"]) // 4 == int(batch["mm_token_type_ids"].sum()) // 2


# ---------------------------------------------------------------- bad input
def test_every_task_has_an_instruction_and_a_missing_one_is_named(monkeypatch):
    assert set(tr.TASKS) | set(tr.REAL_TASKS) <= set(tr.TASK_INSTRUCTIONS)
    monkeypatch.delitem(tr.TASK_INSTRUCTIONS, "lift")
    problems = tr.RewardRecipe.check_args(tr.Args(task="lift"))
    assert any("--instruction" in p and "lift" in p for p in problems)
    assert not tr.RewardRecipe.check_args(tr.Args(task="lift", instruction="Lift it."))


def test_missing_model_is_one_line_saying_where_to_put_it(tmp_path, monkeypatch):
    from huggingface_hub import constants

    missing = tmp_path / "no_model"
    r = subprocess.run([sys.executable, str(ROOT / "topreward_dice_rl.py"), "--task", "lift", "--vlm-model",
                        str(missing)], capture_output=True, text=True, timeout=120)  # fmt: skip
    assert_one_line_error(r, f"--vlm-model {missing}", "huggingface-cli download")
    (tmp_path / "empty").mkdir()
    assert "no config.json / tokenizer.json" in tr.vlm_model_problem(str(tmp_path / "empty"))
    monkeypatch.setattr(constants, "HF_HUB_OFFLINE", True)
    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path / "hub"))
    with pytest.raises(tr.VLMError, match="not in the Hugging Face cache .* --vlm-model DIR"):
        tr.resolve_vlm_dir("Qwen/Qwen3-VL-8B-Instruct")
    (tmp_path / "weightless").mkdir()
    for f in ("config.json", "tokenizer.json"):
        (tmp_path / "weightless" / f).write_text("{}")
    with pytest.raises(tr.VLMError, match="holds no loadable Qwen3-VL model"):
        tr.load_vlm(str(tmp_path / "weightless"), torch.device("cpu"))


# ---------------------------------------------------------------- the script on lift
def tiny_args(base_path, vlm_dir, **kw):
    return tr.Args(**dict(
        task="lift", base_policy=str(base_path), num_envs=1, num_eval_envs=1, batch_size=8,
        updates_per_iteration=1, hidden_dim=16, num_critics=2, random_z_iterations=2, eval_every=0,
        eval_episodes=0, log_every=5, save_every=5, buffer_size=1000, expert_share_iterations=5,
        total_iterations=8, vlm_model=str(vlm_dir), vlm_image_size=32, device="cpu", chunk_starts="per-chunk",
        base_action_cache=True,
    ) | kw)  # fmt: skip


def test_resumed_run_equals_uninterrupted_run(trained, tiny_vlm, tmp_path, short_lift):
    """No evaluation here: with one in-process training env, an in-process evaluation env breaks the training
    env's rendering (its frames after the evaluation are garbage), which the VLM would see."""
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    tr.train(tiny_args(trained[0], tiny_vlm, output=str(a)))
    tr.train(tiny_args(trained[0], tiny_vlm, total_iterations=4, output=str(b)))
    tr.train(tiny_args(trained[0], tiny_vlm, output=str(b), resume=str(b)))
    ca, cb = torch.load(a, weights_only=False), torch.load(b, weights_only=False)
    assert ca["iteration"] == cb["iteration"] == 8
    ra, rb = read_rows(a), read_rows(b)
    np.testing.assert_array_equal(
        ra["rewards"], rb["rewards"]
    )  # the frame buffers travelled with the checkpoint
    assert np.all(np.abs(ra["rewards"]) <= 1) and np.any(ra["rewards"] != 0)
    first = np.flatnonzero(np.concatenate([[True], ra["dones"][:-1, 0]]))  # first chunk of every episode
    assert np.all(ra["rewards"][first] == 0) and len(first) >= 2  # 5-chunk episodes: a reset happened
    for ea, eb in zip(ca["recipe"]["episodes"], cb["recipe"]["episodes"]):
        assert torch.equal(ea, eb) and len(ea) == 8 % short_lift + 1
    torch.testing.assert_close(ca["recipe"]["prev"], cb["recipe"]["prev"])


def test_smoke_run_logs_the_landscape_and_evaluates(trained, tiny_vlm, tmp_path, short_lift, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "c.pt"
    tr.train(tiny_args(trained[0], tiny_vlm, total_iterations=2, eval_episodes=1, log_every=1, output=str(out),
                       exp_name="tr_smoke"))  # fmt: skip
    events = EventAccumulator(glob.glob("runs/lift__tr_smoke__*")[0]).Reload()
    assert "topreward/reward_landscape" in events.Tags()["images"]
    assert {"topreward/query_seconds", "topreward/score", "topreward/shaping"} <= set(
        events.Tags()["scalars"]
    )
    capsys.readouterr()
    rate = tr.evaluate_checkpoint(tr.Args(task="lift", evaluate=True, checkpoint=str(out), eval_episodes=1,
                                          num_eval_envs=1, device="cpu"))  # fmt: skip
    assert "success rate: " in capsys.readouterr().out and 0.0 <= rate <= 1.0


def test_script_imports_transformers_only_when_the_model_loads():
    code = "import sys, topreward_dice_rl; print('transformers' in sys.modules)"
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, timeout=120)
    assert r.stdout.strip() == "False", r.stderr[-2000:]
    imports = [
        line
        for line in inspect.getsource(tr).splitlines()
        if re.match(r"\s*(import|from) transformers", line)
    ]
    assert imports and all(line in inspect.getsource(tr.load_vlm) for line in imports)
