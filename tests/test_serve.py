"""The reward server on loopback: scores match the model, concurrent requests batch, bad requests are refused,
and hostile clients (slow, oversized, deeply nested, unauthenticated) are cut off without harm to the others."""

from __future__ import annotations

import base64
import http.client
import json
import logging
import select
import socket
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")
reward_model = pytest.importorskip("evta.models.reward_model")
pytest.importorskip("uvicorn")  # the serve extra: pip install 'evta[serve]'
pytest.importorskip("starlette")

from evta import Episode  # noqa: E402
from evta.models import text as text_module  # noqa: E402
from evta.serve.client import RewardClient, RewardServerError  # noqa: E402
from evta.serve.server import RewardServer, ServeConfig, encode_array, json_nesting  # noqa: E402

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
    conn = http.client.HTTPConnection(*server.address, timeout=20)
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


def test_frame_skip_is_applied(server, model):
    """Frames stored every 2nd env step: the server walks stride / frame_skip = 1 frame per window step, as
    ``model.predict`` does on an episode that says so; ignoring the field would walk 2 and differ."""
    obs = observations(12, 4)
    c = client(server)
    want = model.predict(Episode(task="push the puck", observations=obs, success=False, frame_skip=2))
    np.testing.assert_allclose(c.score("push the puck", obs, frame_skip=2), want, atol=1e-5)
    assert np.abs(want - expected(model, "push the puck", obs)).max() > 1e-3  # the two strides do differ
    np.testing.assert_allclose(c.score("push the puck", obs, anchors=[0, 7], frame_skip=2), want[[0, 7]],
                               atol=1e-5)
    with pytest.raises(RewardServerError, match="frame_skip.*stride 2 is not a multiple"):
        c.score("push the puck", obs, frame_skip=3)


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
    # where the time went: each stage is a part of every good request's latency, so below its p99
    stages = metrics["score_stages_ms"]
    assert set(stages) == {"body_read", "parse", "queue", "handoff"}
    for name, q in stages.items():
        assert 0 <= q["p50"] <= q["p99"] <= metrics["score_latency_ms"]["p99"], (name, q)
    assert metrics["model_call_ms"]["p50"] > 0


def test_small_bodies_parse_on_the_event_loop_large_ones_in_a_worker(server, model, monkeypatch):
    from evta.serve import server as serve

    seen: list[str] = []
    parse_body = server.scorer.parse_body
    monkeypatch.setattr(server.scorer, "parse_body", lambda body: (seen.append(threading.current_thread().name),
                                                                   parse_body(body))[1])
    obs = observations(6, 7)
    for limit in (serve.INLINE_PARSE_BYTES, 0):  # the default routes this body inline; 0 sends every body out
        monkeypatch.setattr(serve, "INLINE_PARSE_BYTES", limit)
        np.testing.assert_allclose(client(server).score("t", obs), expected(model, "t", obs), atol=1e-5)
    loop_thread = server._thread.name
    assert seen[0] == loop_thread and seen[1] != loop_thread, seen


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


# ---------------------------------------------------------------------------------------------- hostile clients
# A server with short limits, so each case is decided in about a second.
FAST = dict(max_batch=64, max_bytes=300_000, max_windows=200, batch_wait_ms=5, max_task_chars=256, task_cache=4,
            header_timeout_s=1.0, body_timeout_s=1.0, keep_alive_s=1.0, max_connections=64)


@pytest.fixture(scope="module")
def guarded():
    srv = RewardServer(tiny_model(), "127.0.0.1", 0, token=TOKEN, config=ServeConfig(**FAST))
    srv.start()
    yield srv
    srv.stop()


def connect(server) -> socket.socket:
    return socket.create_connection(server.address, timeout=5)


def until_closed(sock: socket.socket, trickle: bytes = b"", every: float = 0.1, cap: float = 6.0):
    """``(seconds until the server closed the connection or None if still open at cap, bytes received)``,
    sending ``trickle`` every ``every`` seconds meanwhile."""
    started, received = time.monotonic(), b""
    try:
        while time.monotonic() - started < cap:
            if trickle:
                sock.sendall(trickle)
            readable, _, _ = select.select([sock], [], [], every)
            if readable:
                data = sock.recv(65536)
                if not data:
                    return time.monotonic() - started, received
                received += data
    except OSError:  # reset: closed as well
        return time.monotonic() - started, received
    finally:
        sock.close()
    return None, received


def head(length: int | None = None, token: str | None = TOKEN, extra: str = "") -> bytes:
    lines = ["POST /score HTTP/1.1", "Host: test", "Content-Type: application/json"]
    if length is not None:
        lines.append(f"Content-Length: {length}")
    if token:
        lines.append(f"Authorization: Bearer {token}")
    return ("\r\n".join(lines) + "\r\n" + extra + "\r\n").encode()


def good_body(task="t", n=4, seed=1) -> dict:
    return {"task": task, "observations": {k: encode_array(v) for k, v in observations(n, seed).items()}}


def test_slow_headers_are_cut_off(guarded):
    sock = connect(guarded)
    sock.sendall(b"POST /score HTTP/1.1\r\nHost: test\r\n")
    elapsed, _ = until_closed(sock, trickle=b"X", cap=6)  # one more header byte every 0.1 s
    assert elapsed is not None and elapsed < FAST["header_timeout_s"] + 1.5, elapsed
    elapsed, _ = until_closed(connect(guarded), cap=6)  # connected, sends nothing
    assert elapsed is not None and 0.5 < elapsed < FAST["header_timeout_s"] + 1.5, elapsed
    assert client(guarded).metrics()["connections"]["header_timeout"] >= 2


def test_slow_body_is_cut_off(guarded):
    before = client(guarded).metrics()["requests"].get("/score 408", 0)
    sock = connect(guarded)
    sock.sendall(head(5000) + b"{")
    elapsed, received = until_closed(sock, trickle=b" ", cap=6)  # a byte every 0.1 s of 5000
    assert elapsed is not None and elapsed < FAST["body_timeout_s"] + 2.0, elapsed
    assert not received or received.startswith(b"HTTP/1.1 408")
    assert client(guarded).metrics()["requests"]["/score 408"] == before + 1


@pytest.mark.parametrize("token, status", [(None, 401), ("wrong-token-0123456789abcdef", 401), (TOKEN, 413)])
def test_large_body_is_refused_from_its_headers(guarded, token, status):
    total = 60 * 1024 * 1024
    sock = connect(guarded)
    sent = [0]

    def send_body():  # as fast as the server lets it: it stops reading, so this fails early
        chunk = b" " * (1024 * 1024)
        try:
            while sent[0] < total:
                sock.sendall(chunk)
                sent[0] += len(chunk)
        except OSError:
            pass

    started = time.monotonic()
    sock.sendall(head(total, token))
    sender = threading.Thread(target=send_body)
    sender.start()
    response = b""
    try:
        while b"\r\n\r\n" not in response:
            data = sock.recv(65536)
            if not data:
                break
            response += data
    except OSError:
        pass
    answered = time.monotonic() - started
    sender.join(timeout=20)
    sock.close()
    assert response.startswith(f"HTTP/1.1 {status}".encode()), response[:200]
    assert b"connection: close" in response.lower()
    assert answered < 2.0, answered
    assert sent[0] < total // 2  # the server read (at most) what the socket buffers hold


def test_large_body_refused_without_a_body_sent(guarded):
    for token, status in ((None, 401), (TOKEN, 413)):
        elapsed, received = until_closed_after(guarded, head(60 * 1024 * 1024, token))
        assert received.startswith(f"HTTP/1.1 {status}".encode()) and elapsed < 2.0, (elapsed, received[:200])


def until_closed_after(server, data: bytes):
    sock = connect(server)
    sock.sendall(data)
    started = time.monotonic()
    elapsed, received = until_closed(sock, cap=5)
    return (elapsed if elapsed is not None else time.monotonic() - started), received


def test_chunked_body_is_counted_as_it_streams(guarded):
    before = client(guarded).metrics()["requests"].get("/score 413", 0)
    sock = connect(guarded)
    sock.sendall(head(None, TOKEN, "Transfer-Encoding: chunked\r\n"))
    chunk = b" " * 65536
    frame = b"%x\r\n" % len(chunk) + chunk + b"\r\n"
    received = b""
    try:
        for _ in range(40):  # 2.5 MB, over the 300 kB limit
            sock.sendall(frame)
            if select.select([sock], [], [], 0.02)[0]:
                received = sock.recv(65536)
                break
    except OSError:
        pass
    sock.close()
    assert not received or received.startswith(b"HTTP/1.1 413")
    assert client(guarded).metrics()["requests"]["/score 413"] == before + 1


def test_small_refused_body_still_gets_its_answer(guarded):
    body = json.dumps(good_body(n=200)).encode()  # ~180 kB, read and discarded: the client reads the 401
    assert len(body) > 100_000
    status, reply = raw_post(guarded, body, token=None)
    assert status == 401 and "token" in reply["error"]


def test_nested_json_is_refused(guarded, model):
    status, reply = raw_post(guarded, b"[" * 100_000)
    assert status == 400 and "levels deep" in reply["error"]
    status, reply = raw_post(guarded, b'{"task": ' + b"[" * 40 + b"]" * 40 + b"}")
    assert status == 400 and "levels deep" in reply["error"]
    status, reply = raw_post(guarded, b"[" + b"[]," * 5000 + b"[]]")  # shallow, but many arrays
    assert status == 413 and "arrays" in reply["error"]
    # brackets and escaped quotes inside strings are text, not nesting
    task = "[" * 60 + '"quoted" \\' + "{" * 60
    obs = observations(5, 4)
    status, reply = raw_post(guarded, json.dumps({**good_body(task, 5, 4), "anchors": [4]}).encode())
    assert status == 200, reply
    np.testing.assert_allclose(reply["p"], expected(model, task, obs, np.array([4])), atol=1e-5)
    assert client(guarded).health() == {"status": "ok"}


def test_json_nesting():
    assert json_nesting(b"{}") == (1, 1)
    assert json_nesting(b'{"a": [[1, 2], {"b": "[[[["}]}') == (3, 4)
    assert json_nesting(b'["\\"[", "\\\\", []]') == (2, 2)
    assert json_nesting(b"123") == (0, 0)
    assert json_nesting(b"[" * 1000, max_containers=10) == (22, 11)  # counted over the first 22 brackets


def test_huge_task_is_refused_before_the_model(guarded, model):
    calls = client(guarded).metrics()["model_calls"]
    status, reply = raw_post(guarded, json.dumps(good_body("x" * 200_000)).encode())
    assert status == 413 and "'task'" in reply["error"] and "256" in reply["error"]
    assert raw_post(guarded, json.dumps(good_body("y" * 257)).encode())[0] == 413
    assert client(guarded).metrics()["model_calls"] == calls  # refused before it reached the model
    obs = observations(4, 1)
    np.testing.assert_allclose(client(guarded).score("z" * 256, obs), expected(model, "z" * 256, obs), atol=1e-5)


def test_task_cache_is_bounded(guarded, model):
    obs = observations(4, 9)
    for i in range(10):
        client(guarded).score(f"bounded task {i}", obs)
    assert len(guarded.scorer.engine.tasks) <= FAST["task_cache"]
    assert len(guarded.scorer.model._task_embeddings) <= FAST["task_cache"]
    assert ("hash", "bounded task 0") not in text_module._CACHE
    assert ("hash", "bounded task 9") in text_module._CACHE
    # a task dropped from the cache scores as before when it comes back
    np.testing.assert_allclose(client(guarded).score("bounded task 0", obs), expected(model, "bounded task 0", obs),
                               atol=1e-5)


def test_unknown_paths_share_one_metrics_key(guarded):
    for i in range(30):
        conn = http.client.HTTPConnection(*guarded.address, timeout=10)
        conn.request("GET" if i % 2 else "POST", f"/no/such/path/{i}?q={i}", body=b"{}" if i % 2 == 0 else None)
        response = conn.getresponse()
        assert response.status == 404 and "no such endpoint" in json.loads(response.read())["error"]
        conn.close()
    conn = http.client.HTTPConnection(*guarded.address, timeout=10)
    conn.request("GET", "/score")
    response = conn.getresponse()
    assert response.status == 405 and response.getheader("Allow") == "POST"
    assert "takes POST" in json.loads(response.read())["error"]
    conn.close()
    requests = client(guarded).metrics()["requests"]
    assert requests["other 404"] >= 30 and requests["/score 405"] >= 1
    assert not [key for key in requests if "no/such" in key]


def test_client_disconnects_are_quiet(guarded, caplog):
    caplog.set_level(logging.DEBUG)
    gone = client(guarded).metrics()["connections"].get("client_gone", 0)
    body = json.dumps(good_body(n=6)).encode()
    sock = connect(guarded)  # headers and part of the body, then gone
    sock.sendall(head(len(body)) + body[:100])
    time.sleep(0.2)
    sock.close()
    sock = connect(guarded)  # the whole request, gone before the answer
    sock.sendall(head(len(body)) + body)
    sock.close()
    sock = connect(guarded)  # reset mid-body
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
    sock.sendall(head(len(body)) + body[:100])
    time.sleep(0.2)
    sock.close()
    time.sleep(0.5)
    assert client(guarded).health() == {"status": "ok"}
    assert client(guarded).metrics()["connections"]["client_gone"] >= gone + 2
    loud = [r for r in caplog.records if r.levelno >= logging.WARNING or r.exc_info]
    assert not loud, [r.getMessage() for r in loud]


def test_connection_cap(model):
    config = ServeConfig(max_connections=3, header_timeout_s=20, keep_alive_s=20)
    with RewardServer(model, "127.0.0.1", 0, token=TOKEN, config=config) as srv:
        held = [socket.create_connection(srv.address, timeout=5) for _ in range(3)]
        time.sleep(0.3)  # accepted by the server
        elapsed, received = until_closed_after(srv, b"")
        assert received.startswith(b"HTTP/1.1 503") and b"too many open connections" in received, received
        assert elapsed < 2.0
        for sock in held:
            sock.close()
        time.sleep(0.3)
        c = RewardClient(srv.url, TOKEN, timeout=10)
        assert c.health() == {"status": "ok"}
        assert c.metrics()["connections"]["refused"] == 1


def test_ipv6_loopback(model):
    try:
        with socket.socket(socket.AF_INET6) as probe:
            probe.bind(("::1", 0))
    except OSError:
        pytest.skip("this machine has no IPv6 loopback")
    with RewardServer(model, "::1", 0, token=TOKEN) as srv:
        assert srv.url.startswith("http://[::1]:")
        obs = observations(6, 11)
        p = RewardClient(srv.url, TOKEN, timeout=20).score("ipv6 task", obs)
        np.testing.assert_allclose(p, expected(model, "ipv6 task", obs), atol=1e-5)


def test_serve_threads_flag_sets_torch_threads_before_the_model_loads(tmp_path, capsys):
    from evta.cli import main

    before = torch.get_num_threads()
    other = 2 if before == 1 else 1
    try:
        assert main(["serve", "--model", str(tmp_path / "missing"), "--threads", str(other)]) == 1
        assert torch.get_num_threads() == other
        assert "missing" in capsys.readouterr().err
    finally:
        torch.set_num_threads(before)


@pytest.mark.parametrize("package", ["uvicorn", "orjson", "pybase64"])
def test_serve_without_the_extra_says_how_to_install(monkeypatch, capsys, package):
    from evta.cli import main
    from evta.serve import server as serve

    monkeypatch.setitem(sys.modules, package, None)
    with pytest.raises(RuntimeError, match=r"pip install 'evta\[serve\]'"):
        serve.serve_packages()
    assert main(["serve", "--model", "no-such-dir"]) == 1
    assert "pip install 'evta[serve]'" in capsys.readouterr().err


def test_every_config_field_is_a_flag_and_the_old_names_still_parse():
    import argparse
    import dataclasses

    from evta.cli import serve
    from evta.config import dataclass_from_args

    parser = argparse.ArgumentParser()
    serve.add_arguments(parser)
    fields = {f.name for f in dataclasses.fields(ServeConfig)}
    assert fields <= {a.dest for a in parser._actions}
    values = dict(max_batch=8, max_bytes=1000, max_windows=9, max_frames=10, batch_wait_ms=0.5, request_timeout_s=7.0,
                  max_task_chars=11, task_cache=3, max_json_depth=6, header_timeout_s=1.5, body_timeout_s=2.5,
                  keep_alive_s=3.5, max_connections=4, shutdown_timeout_s=0.25)
    assert set(values) == fields
    argv = ["--model", "m"]
    for name, value in values.items():
        argv += ["--" + name.replace("_", "-"), str(value)]
    assert dataclass_from_args(ServeConfig, parser.parse_args(argv)) == ServeConfig(**values)
    old = parser.parse_args(["--model", "m", "--header-timeout", "4", "--body-timeout", "5", "--keep-alive", "6",
                             "--request-timeout", "7", "--shutdown-timeout", "8"])
    config = dataclass_from_args(ServeConfig, old)
    assert (config.header_timeout_s, config.body_timeout_s, config.keep_alive_s, config.request_timeout_s,
            config.shutdown_timeout_s) == (4, 5, 6, 7, 8)
    assert dataclass_from_args(ServeConfig, parser.parse_args(["--model", "m"])) == ServeConfig()
    for bad in (["--max-batch", "0"], ["--request-timeout-s", "0"], ["--max-json-depth", "3"], ["--batch-wait-ms", "-1"]):
        with pytest.raises(ValueError, match=bad[0]):
            dataclass_from_args(ServeConfig, parser.parse_args(["--model", "m", *bad]))
