"""The reward server on loopback: scores match the model, concurrent requests batch, bad requests are refused."""

from __future__ import annotations

import base64
import http.client
import json
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
reward_model = pytest.importorskip("evta.models.reward_model")

from evta import Episode  # noqa: E402
from evta.client import RewardClient, RewardServerError  # noqa: E402
from evta.serve import RewardServer, ServeConfig, encode_array  # noqa: E402

TOKEN = "test-token-0123456789abcdef"
SPEC = {"main": {"kind": "image", "shape": [16, 16, 3]}, "state": {"kind": "vector", "shape": [3]}}


def tiny_model():
    torch.manual_seed(0)
    config = reward_model.ModelConfig(obs_spec=SPEC, window=5, stride=2, text_encoder="hash", d_model=32,
                                      n_layers=1, n_heads=2, conv_channels=(8, 16))
    return reward_model.RewardModel(config).eval()


def observations(n, seed):
    rng = np.random.default_rng(seed)
    return {"main": rng.integers(0, 256, (n, 16, 16, 3), dtype=np.uint8),
            "state": rng.normal(size=(n, 3)).astype(np.float32)}


@pytest.fixture(scope="module")
def model():
    torch.set_num_threads(1)
    return tiny_model()


@pytest.fixture(scope="module")
def server(model):
    srv = RewardServer(model, "127.0.0.1", 0, token=TOKEN,
                       config=ServeConfig(max_batch=64, max_bytes=400_000, max_windows=200, batch_wait_ms=20))
    srv.start()
    yield srv
    srv.stop()


def client(server, token=TOKEN):
    return RewardClient(server.url, token, timeout=20)


def expected(model, task, obs, anchors=None):
    return model.predict(Episode(task=task, observations=obs, success=False), anchors=anchors)


def raw_post(server, body: bytes, token=TOKEN, path="/score"):
    conn = http.client.HTTPConnection(*server.httpd.server_address[:2], timeout=20)
    headers = {"Content-Type": "application/json", "Content-Length": str(len(body))}
    if token:
        headers["Authorization"] = f"Bearer {token}"
    conn.request("POST", path, body=body, headers=headers)
    response = conn.getresponse()
    out = response.status, json.loads(response.read())
    conn.close()
    return out


def test_score_matches_model(server, model):
    obs = observations(12, 0)
    c = client(server)
    np.testing.assert_allclose(c.score("push the puck", obs), expected(model, "push the puck", obs), atol=1e-5)
    np.testing.assert_allclose(c.score("push the puck", obs, anchors=[3, 11]),
                               expected(model, "push the puck", obs, np.array([3, 11])), atol=1e-5)
    idx = np.array([[-1, -1, 0, 2, 4], [3, 5, 7, 9, 11]])
    via_indices = c.score("push the puck", obs, indices=idx)
    np.testing.assert_allclose(via_indices, expected(model, "push the puck", obs, np.array([4, 11])), atol=1e-5)
    assert c.health() == {"status": "ok"}
    info = c.info()
    assert info["window"] == 5 and info["stride"] == 2 and info["obs_spec"] == SPEC


def test_concurrent_requests_share_model_calls(server, model):
    before = client(server).metrics()["model_calls"]
    jobs = [(f"task {i % 3}", observations(6 + i, 100 + i)) for i in range(12)]
    results: dict[int, np.ndarray] = {}
    barrier = threading.Barrier(len(jobs))

    def work(i):
        barrier.wait(timeout=10)
        results[i] = client(server).score(*jobs[i])

    threads = [threading.Thread(target=work, args=(i,)) for i in range(len(jobs))]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=30)
    assert len(results) == len(jobs)
    for i, (task, obs) in enumerate(jobs):
        np.testing.assert_allclose(results[i], expected(model, task, obs), atol=1e-5)
    metrics = client(server).metrics()
    assert metrics["model_calls"] - before < len(jobs)  # several requests were scored in one call
    assert metrics["batch_requests"]["max"] > 1
    assert metrics["score_latency_ms"]["p99"] >= metrics["score_latency_ms"]["p50"] > 0


def test_refusals(server):
    good = {"task": "t", "observations": {k: encode_array(v) for k, v in observations(4, 1).items()}}
    assert raw_post(server, json.dumps(good).encode(), token=None)[0] == 401
    assert raw_post(server, json.dumps(good).encode(), token="wrong-token-xxxxxxxxxxxx")[0] == 401
    with pytest.raises(RewardServerError) as exc:
        client(server, token=None).metrics()
    assert exc.value.status == 401
    status, body = raw_post(server, b"{not json")
    assert status == 400 and "JSON" in body["error"]
    bad = json.loads(json.dumps(good))
    bad["observations"]["main"]["shape"] = [4, 8, 8, 3]
    status, body = raw_post(server, json.dumps(bad).encode())
    assert status == 400 and "observations['main']" in body["error"] and "[N, 16, 16, 3]" in body["error"]
    bad = json.loads(json.dumps(good))
    bad["observations"]["state"]["dtype"] = "float64"
    status, body = raw_post(server, json.dumps(bad).encode())
    assert status == 400 and "observations['state']" in body["error"]
    bad = json.loads(json.dumps(good))
    bad["observations"]["state"]["data"] = base64.b64encode(b"\x00" * 7).decode()
    assert raw_post(server, json.dumps(bad).encode())[0] == 400
    bad = json.loads(json.dumps(good))
    del bad["observations"]["state"]
    status, body = raw_post(server, json.dumps(bad).encode())
    assert status == 400 and "missing ['state']" in body["error"]
    status, body = raw_post(server, json.dumps({**good, "indices": [[0, 1, 2]]}).encode())
    assert status == 400 and "indices" in body["error"]
    status, body = raw_post(server, json.dumps({**good, "anchors": [9]}).encode())
    assert status == 400 and "anchors" in body["error"]
    status, body = raw_post(server, json.dumps({**good, "anchors": list(range(4)) * 60}).encode())
    assert status == 413 and "windows" in body["error"]
    big = {"task": "t", "observations": {k: encode_array(v) for k, v in observations(600, 2).items()}}
    status, body = raw_post(server, json.dumps(big).encode())
    assert status == 413 and "exceeds" in body["error"]
    assert raw_post(server, json.dumps(good).encode(), path="/nope")[0] == 404
    requests = client(server).metrics()["requests"]
    assert requests["/score 401"] >= 2 and requests["/score 400"] >= 5 and requests["/score 413"] >= 2


def test_bad_requests_do_not_disturb_good_ones(server, model):
    obs = observations(10, 7)
    want = expected(model, "open the drawer", obs)
    good_results, bad_status = [], []
    bad_bodies = [b"{", json.dumps({"task": "x"}).encode(), json.dumps({"task": "", "observations": {}}).encode()]

    def good_worker():
        for _ in range(4):
            good_results.append(client(server).score("open the drawer", obs))

    def bad_worker(i):
        for j in range(4):
            token = None if (i + j) % 2 else TOKEN
            bad_status.append(raw_post(server, bad_bodies[(i + j) % 3], token=token)[0])

    threads = [threading.Thread(target=good_worker) for _ in range(3)]
    threads += [threading.Thread(target=bad_worker, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert len(good_results) == 12 and len(bad_status) == 12
    for p in good_results:
        np.testing.assert_allclose(p, want, atol=1e-5)
    assert set(bad_status) <= {400, 401} and 401 in bad_status and 400 in bad_status


def test_cli_serve_subprocess(tmp_path, model):
    model.save_pretrained(tmp_path / "model")
    token_file = tmp_path / "token"
    token_file.write_text(TOKEN + "\n")
    src = Path(__file__).resolve().parents[1] / "src"
    proc = subprocess.Popen([sys.executable, "-c", "import sys; from evta.cli import main; sys.exit(main())",
                             "serve", "--model", str(tmp_path / "model"), "--port", "0",
                             "--token-file", str(token_file)],
                            stderr=subprocess.PIPE, text=True, env={"PYTHONPATH": str(src), "PATH": "/usr/bin"})
    try:
        line = ""
        for _ in range(20):  # the banner follows torch's import; skip any warnings before it
            line = proc.stderr.readline()
            if line.startswith("evta serve:") or not line:
                break
        assert line.startswith("evta serve:"), line
        url = line.split(" on ")[1].split(" ")[0]
        obs = observations(6, 3)
        p = RewardClient(url, TOKEN, timeout=20).score("push", obs)
        np.testing.assert_allclose(p, expected(model, "push", obs), atol=1e-5)
    finally:
        proc.terminate()
        proc.wait(timeout=20)
