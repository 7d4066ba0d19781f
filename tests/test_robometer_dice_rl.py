"""robometer_dice_rl.py: the RoboMeter recipe against a loopback stand-in for the official evaluation server
(stdlib http.server on 127.0.0.1, an ephemeral port, a bounded request count, stopped in teardown). The stub
parses the multipart form, answers a deterministic progress per frame (the frame's mean pixel / 255), records
every request and can answer 500, slowly, emptily or fail once. Then smoke runs of the script on lift,
--evaluate and resume."""

import glob
import io
import json
import subprocess
import sys
import threading
import time
import types
from email.parser import BytesParser
from email.policy import HTTP
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer

import numpy as np
import pytest
import torch

import robometer_dice_rl as rm
from conftest import ROOT, assert_one_line_error, read_rows


def progress_of(frames):
    return np.asarray(frames, np.float64).mean(axis=(1, 2, 3)) / 255


class StubRoboMeter:
    """GET /health and POST /evaluate_batch_npy of the RoboMeter server; `mode`: ok, 500, slow, empty, flaky
    (the first request fails, the others are answered)."""

    def __init__(self, mode="ok", delay=0.0, max_requests=300):
        self.mode, self.delay, self.max_requests = mode, delay, max_requests
        self.requests, self.in_flight, self.most_in_flight, self.lock = [], 0, 0, threading.Lock()
        stub = self

        class Handler(BaseHTTPRequestHandler):
            def log_message(self, *args):  # quiet
                pass

            def reply(self, code, obj):
                body = json.dumps(obj).encode()
                self.send_response(code)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(body)))
                self.end_headers()
                self.wfile.write(body)

            def do_GET(self):
                self.reply(200, {"status": "healthy"}) if self.path == "/health" else self.reply(404, {})

            def do_POST(self):
                body = self.rfile.read(int(self.headers["Content-Length"]))
                with stub.lock:
                    stub.in_flight += 1
                    stub.most_in_flight = max(stub.most_in_flight, stub.in_flight)
                    n = len(stub.requests)
                try:
                    if self.path != "/evaluate_batch_npy" or n >= stub.max_requests:
                        return self.reply(503, {"error": "request bound reached"})
                    request = stub.parse(self.headers["Content-Type"], body)
                    with stub.lock:
                        stub.requests.append(request)
                    if stub.delay:
                        time.sleep(stub.delay)
                    if stub.mode == "500" or (stub.mode == "flaky" and n == 0):
                        return self.reply(500, {"error": "boom"})
                    if stub.mode == "empty":
                        return self.reply(200, {"outputs_progress": {"progress_pred": []}})
                    frames = [f for _, f in request["samples"]]
                    self.reply(200, {"outputs_progress": {"progress_pred": [progress_of(f).tolist() for f in frames]},
                                     "outputs_success": {"success_probs": [[0.5] * len(f) for f in frames]}})  # fmt: skip
                finally:
                    with stub.lock:
                        stub.in_flight -= 1

        self.server = ThreadingHTTPServer(("127.0.0.1", 0), Handler)
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"
        self.thread = threading.Thread(target=self.server.serve_forever, args=(0.05,), daemon=True)
        self.thread.start()

    @staticmethod
    def parse(content_type, body):
        msg = BytesParser(policy=HTTP).parsebytes(f"Content-Type: {content_type}\r\n\r\n".encode() + body)
        fields, files = {}, {}
        for part in msg.iter_parts():
            name = part.get_param("name", header="content-disposition")
            data = part.get_payload(decode=True)
            if part.get_filename():
                files[name] = np.load(io.BytesIO(data), allow_pickle=False)
            else:
                fields[name] = data.decode()
        samples = []
        for i in range(len([k for k in fields if k.startswith("sample_")])):
            sample = json.loads(fields[f"sample_{i}"])
            samples.append((sample, files[sample["trajectory"]["frames"]["__numpy_file__"]]))
        return {"samples": samples, "use_frame_steps": fields["use_frame_steps"]}

    def close(self):
        self.server.shutdown()
        self.server.server_close()
        self.thread.join(timeout=5)


@pytest.fixture
def stub(request):
    server = StubRoboMeter(**getattr(request, "param", {}))
    yield server
    server.close()


def free_port_url():
    server = ThreadingHTTPServer(("127.0.0.1", 0), BaseHTTPRequestHandler)
    url = f"http://127.0.0.1:{server.server_address[1]}"
    server.server_close()
    return url


def clip(n, start=0, size=16, seed=0):
    """n RGB frames whose progress (mean / 255) is (start + t) / 100, plus a little texture."""
    rng = np.random.default_rng(seed)
    base = (np.arange(start, start + n) * 255 / 100)[:, None, None, None]
    noise = rng.integers(-2, 3, (n, size, size, 3))
    noise -= noise.mean(axis=(1, 2, 3), keepdims=True).round().astype(int)
    return np.clip(base + noise, 0, 255).astype(np.uint8)


# ---------------------------------------------------------------- the client
def test_request_form_and_reply_parsing(stub):
    client = rm.RoboMeterClient(stub.url, batch_size=8)
    client.health()
    samples = [(clip(n, seed=n), "Lift it.", f"q{n}") for n in (1, 3, 16)]
    replies = client.progress(samples)
    (request,) = stub.requests  # one request for the batch of 3
    assert request["use_frame_steps"] == "false" and len(request["samples"]) == 3
    for (sample, frames), (sent, _, qid), (progress, success) in zip(request["samples"], samples, replies):
        traj = sample["trajectory"]
        assert sample["sample_type"] == "progress" and traj["task"] == "Lift it." and traj["id"] == qid
        assert traj["frames_shape"] == list(sent.shape) and traj["metadata"]["subsequence_length"] == len(
            sent
        )
        assert frames.dtype == np.uint8 and frames.shape[-1] == 3
        np.testing.assert_array_equal(frames, sent)
        np.testing.assert_allclose(progress, progress_of(sent))
        assert success == 0.5


def test_query_frames_are_at_most_16_uniform_with_first_and_last():
    for n in range(1, 70):
        idx = rm.query_indices(n, 16)
        assert len(idx) == min(n, 16) and idx[0] == 0 and idx[-1] == n - 1 and np.all(np.diff(idx) > 0)
        if n > 16:
            assert np.ptp(np.diff(idx)) <= 1


def test_shaping_is_the_clipped_progress_gain():
    prev = np.array([np.nan, 0.2, 0.5, 0.0])
    last = np.array([0.3, 0.1, 0.9, 2.0])
    first = np.array([0.1, 0.0, 0.0, 0.0])
    np.testing.assert_allclose(rm.progress_shaping(prev, last, first), [0.2, 0.0, 0.4, 1.0], atol=1e-6)
    np.testing.assert_allclose(rm.progress_shaping(prev, last, first, 0.5), [0.1, 0.0, 0.2, 0.5], atol=1e-6)


@pytest.mark.parametrize("stub", [dict(mode="500"), dict(mode="empty")], indirect=True)
def test_a_failing_server_gives_none_after_the_serial_retry(stub):
    client = rm.RoboMeterClient(stub.url, batch_size=2, retries=1)
    assert client.progress([(clip(2), "t", i) for i in range(3)]) == [None] * 3
    assert len(stub.requests) == 4 and client.failed_requests == 4  # 2 batches, each retried once
    assert "HTTPError" in client.errors[-1] or "ValueError" in client.errors[-1]


@pytest.mark.parametrize("stub", [dict(mode="flaky")], indirect=True)
def test_a_retry_that_succeeds_is_used(stub):
    client = rm.RoboMeterClient(stub.url, batch_size=4, retries=1)
    (reply,) = client.progress([(clip(3), "t", 0)])
    np.testing.assert_allclose(reply[0], progress_of(clip(3)))
    assert len(stub.requests) == 2


@pytest.mark.parametrize("stub", [dict(mode="slow", delay=1.0)], indirect=True)
def test_a_slow_server_times_out_into_a_failed_query(stub):
    client = rm.RoboMeterClient(stub.url, timeout=0.2, retries=0)
    assert client.progress([(clip(2), "t", 0)]) == [None] and "timed out" in client.errors[-1]


@pytest.mark.parametrize("stub", [dict(mode="slow", delay=0.2)], indirect=True)
def test_parallel_requests_are_bounded(stub):
    client = rm.RoboMeterClient(stub.url, batch_size=1, parallel=2)
    assert all(r is not None for r in client.progress([(clip(2), "t", i) for i in range(6)]))
    assert len(stub.requests) == 6 and stub.most_in_flight == 2


# ---------------------------------------------------------------- the recipe
def recipe_for(url, num_envs=2, **kw):
    args = rm.Args(task="lift", robometer_url=url, **kw)
    return rm.RewardRecipe(args, num_envs, None, None)


def obs_at(t, num_envs=2):
    """Both envs at progress t / 100 (env 1 a little ahead)."""
    return {"rgb": np.stack([np.stack([clip(1, t + i, seed=t)[0]] * 2) for i in range(num_envs)])}


def test_recipe_queries_every_n_chunks_and_at_episode_end(stub, tmp_path):
    # by default a query's gain counts ((n - 1) T_a + 1) / n = 6.6 times (the release's overlapping sums)
    assert recipe_for(stub.url).weight == pytest.approx(33 / 5)
    recipe = recipe_for(stub.url, query_every=3, robometer_max_frames=4, robometer_scale="per-chunk")
    no = np.zeros(2, bool)
    recipe.reset(obs_at(0), np.ones(2, bool))
    rewards = [recipe(obs_at(5 * t), np.zeros(2), no, no) for t in range(1, 3)]
    assert stub.requests == [] and all(np.all(r == 0) for r in rewards)  # chunks 1, 2: no query
    r3 = recipe(obs_at(15), np.zeros(2), no, no)  # chunk 3: both envs, one request
    (req,) = stub.requests
    assert (
        len(req["samples"]) == 2
        and [s["trajectory"]["task"] for s, _ in req["samples"]] == [rm.TASK_INSTRUCTIONS["lift"]] * 2
    )
    for i, (sample, frames) in enumerate(req["samples"]):
        assert len(frames) == 4 and frames.shape[1:] == (16, 16, 3)  # 4 frames so far, first and last
        np.testing.assert_array_equal(frames[0], obs_at(0)["rgb"][i, 0])
        np.testing.assert_array_equal(frames[-1], obs_at(15)["rgb"][i, 0])
    p = lambda t, i: progress_of(obs_at(t)["rgb"][i : i + 1, 0])[0]  # noqa: E731  (what the stub answers)
    np.testing.assert_allclose(
        r3, [p(15, i) - p(0, i) for i in range(2)], rtol=1e-5
    )  # gain since the first frame
    r4 = recipe(obs_at(20), np.array([1.0, 0.0]), np.array([True, False]), no)  # env 0 ends: it is queried
    assert len(stub.requests) == 2 and len(stub.requests[1]["samples"]) == 1
    np.testing.assert_allclose(
        r4, [1 + p(20, 0) - p(15, 0), 0.0], rtol=1e-5
    )  # sparse 1 + its last window's gain
    recipe.reset(obs_at(0), np.array([True, False]))
    assert recipe.chunks.tolist() == [0, 4] and np.isnan(recipe.prev[0])
    stats = recipe.update(0, [])
    assert stats["robometer/failed_queries"] == 0 and stats["robometer/queries_total"] == 3

    again = recipe_for(stub.url, query_every=3, robometer_max_frames=4, robometer_scale="per-chunk")
    again.load_state_dict(recipe.state_dict())
    for t in (25, 30):  # env 1 reaches chunk 6 (a query) at the second of these, in both
        a, b = again(obs_at(t), np.zeros(2), no, no), recipe(obs_at(t), np.zeros(2), no, no)
        np.testing.assert_array_equal(a, b)
    assert [len(r["samples"]) for r in stub.requests] == [2, 1, 1, 1]
    np.testing.assert_array_equal(stub.requests[-1]["samples"][0][1], stub.requests[-2]["samples"][0][1])

    writer = types.SimpleNamespace(images=[], scalars=[], log_dir=str(tmp_path))
    writer.add_image = lambda tag, img, step, dataformats: writer.images.append((tag, img.shape, img.dtype))
    writer.add_scalar = lambda tag, v, step: writer.scalars.append(tag)
    recipe.on_evaluation([obs_at(t)["rgb"][0] for t in range(8)], True, writer, 0, [])
    assert writer.images == [("robometer/reward_landscape", (360, 640, 3), np.uint8)]
    assert (tmp_path / "robometer_reward_landscape_0.png").is_file()  # the figure beside the run's checkpoint
    assert [len(s[1]) for s in stub.requests[-1]["samples"]] == [4, 4, 4]  # at chunks 3, 6 and the end


@pytest.mark.parametrize("stub", [dict(mode="500")], indirect=True)
def test_failed_queries_give_zero_shaping_and_are_counted(stub, capsys):
    recipe = recipe_for(stub.url, query_every=1, robometer_retries=0)
    recipe.reset(obs_at(0), np.ones(2, bool))
    no = np.zeros(2, bool)
    r = recipe(obs_at(10), np.array([0.0, 1.0]), no, np.array([False, True]))
    np.testing.assert_array_equal(r, [0.0, 1.0])  # the sparse reward only
    assert (
        recipe.update(0, [])["robometer/failed_queries"] == 2
        and "2 queries failed" in capsys.readouterr().out
    )
    assert np.isnan(recipe.prev).all()  # the baseline stays: the next answered query covers the window
    writer = types.SimpleNamespace(
        add_image=lambda *a, **k: pytest.fail("no image without answers"), log_dir="."
    )
    recipe.on_evaluation([obs_at(t)["rgb"][0] for t in range(3)], True, writer, 0, [])


def test_server_down_at_start_is_one_line(trained, tmp_path):
    url = free_port_url()
    with pytest.raises(rm.RoboMeterUnavailable, match=f"no RoboMeter server at {url}"):
        recipe_for(url)
    r = subprocess.run([sys.executable, str(ROOT / "robometer_dice_rl.py"), "--task", "lift", "--base-policy",
                        str(trained[0]), "--robometer-url", url, "--output", str(tmp_path / "x.pt"), "--batch-size", "8"],
                       capture_output=True, text=True, timeout=300, cwd=tmp_path)  # fmt: skip
    assert_one_line_error(r, f"no RoboMeter server at {url}", "--robometer-url")
    problems = rm.RewardRecipe.check_args(rm.Args(task="lift", robometer_url="localhost:8000", query_every=0))
    assert any("--robometer-url" in p for p in problems) and any("--query-every 0" in p for p in problems)


# ---------------------------------------------------------------- the script on lift
def tiny_args(base_path, url, **kw):
    return rm.Args(**dict(
        task="lift", base_policy=str(base_path), num_envs=1, num_eval_envs=1, batch_size=8,
        updates_per_iteration=1, hidden_dim=16, num_critics=2, random_z_iterations=2, eval_every=0,
        eval_episodes=0, log_every=5, save_every=5, buffer_size=1000, expert_share_iterations=5,
        total_iterations=8, robometer_url=url, query_every=2, device="cpu", chunk_starts="per-chunk",
        base_action_cache=True,
    ) | kw)  # fmt: skip


def test_resumed_run_equals_uninterrupted_run(trained, stub, tmp_path, short_lift):
    """No evaluation here: with one in-process training env, an in-process evaluation env breaks the training
    env's rendering (its frames after the evaluation are garbage), which the server would see."""
    a, b = tmp_path / "a.pt", tmp_path / "b.pt"
    rm.train(tiny_args(trained[0], stub.url, output=str(a)))
    n_a = len(stub.requests)
    assert n_a == 4  # 8 chunks of 5-chunk episodes: chunks 2, 4, 5 (its end) of the first, 2 of the second
    assert all(len(f) <= 16 and len(f) >= 3 for r in stub.requests for _, f in r["samples"])
    rm.train(tiny_args(trained[0], stub.url, total_iterations=4, output=str(b)))
    rm.train(tiny_args(trained[0], stub.url, output=str(b), resume=str(b)))
    ca, cb = torch.load(a, weights_only=False), torch.load(b, weights_only=False)
    ra, rb = read_rows(a), read_rows(b)
    np.testing.assert_array_equal(ra["rewards"], rb["rewards"])  # frame buffers and schedule restored
    assert len(stub.requests) == 2 * n_a and np.any(ra["rewards"] > 0)
    assert ca["recipe"]["chunks"].tolist() == cb["recipe"]["chunks"].tolist() == [3]
    for ea, eb in zip(ca["recipe"]["episodes"], cb["recipe"]["episodes"]):
        assert torch.equal(ea, eb) and len(ea) == 4


def test_smoke_run_logs_the_landscape_and_evaluates(trained, stub, tmp_path, short_lift, capsys):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    out = tmp_path / "c.pt"
    rm.train(tiny_args(trained[0], stub.url, total_iterations=2, eval_episodes=1, log_every=1, output=str(out),
                       exp_name="rm_smoke"))  # fmt: skip
    events = EventAccumulator(glob.glob("runs/lift__rm_smoke__*")[0]).Reload()
    assert "robometer/reward_landscape" in events.Tags()["images"]
    assert {
        "robometer/failed_queries",
        "robometer/query_seconds",
        "robometer/shaping",
        "robometer/progress",
    } <= set(events.Tags()["scalars"])
    capsys.readouterr()
    rate = rm.evaluate_checkpoint(rm.Args(task="lift", evaluate=True, checkpoint=str(out), eval_episodes=1,
                                          num_eval_envs=1, device="cpu"))  # fmt: skip
    assert "success rate: " in capsys.readouterr().out and 0.0 <= rate <= 1.0
