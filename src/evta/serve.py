"""``evta serve``: batched success-probability scoring over HTTP, for RL workers on other machines.

Only the standard library serves (``http.server.ThreadingHTTPServer``): one thread per connection parses
and validates a request, then hands it to a micro-batcher, which scores every request waiting at that
moment in one model call (one ``encode_frames`` over all their frames, ``score_features`` in chunks of
``max_batch`` windows) and wakes each request with its own answer.

Endpoints (JSON in and out):

* ``GET /health`` — ``{"status": "ok"}``, no token needed (for load balancers).
* ``GET /info`` — the model's protocol: window, stride, observation spec.
* ``GET /metrics`` — request counts by status, latency p50/p99, batch sizes.
* ``POST /score`` — ``{"task": str, "observations": {key: {"dtype": "uint8"|"float32", "shape": [N, ...],
  "data": base64}}, "anchors": [t, ...] | "indices": [[i, ...], ...], "frame_skip": 1}`` ->
  ``{"p": [...]}``. ``anchors`` score the protocol windows ending at those frames; ``indices`` are windows
  of ``w`` frame indices into the sent frames (``-1`` = left padding); neither scores every frame.

Every endpoint but ``/health`` needs ``Authorization: Bearer <token>`` (401 otherwise). A body larger than
``max_bytes`` or asking for more than ``max_windows`` windows / ``max_frames`` frames gets 413, bad JSON or a
request that does not match the model's spec 400 (the message names the field).
"""

from __future__ import annotations

import argparse
import base64
import binascii
import collections
import dataclasses
import hmac
import json
import queue
import sys
import threading
import time
from concurrent.futures import Future
from concurrent.futures import TimeoutError as FutureTimeout
from http.server import BaseHTTPRequestHandler, ThreadingHTTPServer
from pathlib import Path
from typing import Any

import numpy as np

from .models.factory import load_model, observation_spec, shape_fits
from .windows import PAD, compact, index_stride, window_indices

LOOPBACK = ("127.0.0.1", "localhost", "::1")


@dataclasses.dataclass
class ServeConfig:
    max_batch: int = 64
    """Most windows per model call; concurrent requests are merged up to this size."""
    max_bytes: int = 64 * 1024 * 1024
    """Largest request body accepted (413 above)."""
    max_windows: int = 4096
    """Most windows one request may ask for (413 above)."""
    max_frames: int = 4096
    """Most frames one request may send (413 above)."""
    batch_wait_ms: float = 2.0
    """How long the batcher waits for more requests once one is queued."""
    request_timeout_s: float = 120.0
    """A request whose scoring takes longer gets 503."""


class RequestError(Exception):
    """A request refused with an HTTP status; the message names the field."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def encode_array(array: np.ndarray) -> dict[str, Any]:
    """The wire form of one observation array (also used by the client)."""
    array = np.ascontiguousarray(array)
    return {"dtype": str(array.dtype), "shape": list(array.shape), "data": base64.b64encode(array.tobytes()).decode()}


@dataclasses.dataclass
class ScoreJob:
    task: str
    observations: dict[str, np.ndarray]
    indices: np.ndarray  # [B, w]

    @property
    def num_windows(self) -> int:
        return int(self.indices.shape[0])


class Scorer:
    """Validates requests against a model's spec and scores several requests in one model call."""

    def __init__(self, model: Any, config: ServeConfig):
        import torch

        self.torch = torch
        self.model = model.eval()
        self.config = config
        self.spec = observation_spec(model)  # a request's other keys are ignored
        self.obs_set = getattr(getattr(model, "config", None), "obs_set", None)
        self.window = int(model.window)
        self.stride = int(model.stride)

    def info(self) -> dict[str, Any]:
        return {"model": type(self.model).__name__, "window": self.window, "stride": self.stride,
                "obs_set": self.obs_set, "obs_spec": self.spec, "max_batch": self.config.max_batch,
                "max_bytes": self.config.max_bytes, "max_windows": self.config.max_windows,
                "max_frames": self.config.max_frames}

    # ------------------------------------------------------------------ validation
    def parse(self, payload: Any) -> ScoreJob:
        if not isinstance(payload, dict):
            raise RequestError(400, "request body must be a JSON object")
        task = payload.get("task")
        if not isinstance(task, str) or not task.strip():
            raise RequestError(400, "field 'task': must be a non-empty string")
        obs = payload.get("observations")
        if not isinstance(obs, dict):
            raise RequestError(400, "field 'observations': must be an object {key: {dtype, shape, data}}")
        missing = [k for k in self.spec if k not in obs]
        if missing:
            raise RequestError(400, f"field 'observations': missing {missing}; the model reads {sorted(self.spec)} "
                                    f"(obs_set {self.obs_set!r}; other keys are ignored)")
        arrays: dict[str, np.ndarray] = {}
        frames = None
        for key, spec in self.spec.items():
            arrays[key] = self._array(key, obs[key], spec)
            n = arrays[key].shape[0]
            if frames is None:
                frames = n
            elif n != frames:
                raise RequestError(400, f"field 'observations[{key!r}]': {n} frames but the other keys have {frames}")
        assert frames is not None
        if frames < 1:
            raise RequestError(400, "field 'observations': no frames")
        frame_skip = payload.get("frame_skip", 1)
        if not isinstance(frame_skip, int) or isinstance(frame_skip, bool) or frame_skip < 1:
            raise RequestError(400, f"field 'frame_skip': must be a positive integer, got {frame_skip!r}")
        if "indices" in payload and "anchors" in payload:
            raise RequestError(400, "fields 'indices' and 'anchors': give one of them, not both")
        if "indices" in payload:
            indices = self._indices(payload["indices"], frames)
        else:
            try:
                stride = index_stride(self.stride, frame_skip)
            except ValueError as exc:
                raise RequestError(400, f"field 'frame_skip': {exc}") from exc
            anchors = payload.get("anchors")
            if anchors is None:
                anchors_arr = np.arange(frames)
            else:
                anchors_arr = self._int_array("anchors", anchors, 1)
                if anchors_arr.size and (anchors_arr.min() < 0 or anchors_arr.max() >= frames):
                    raise RequestError(400, f"field 'anchors': values must be frame indices in [0, {frames - 1}]")
            if anchors_arr.size > self.config.max_windows:
                raise RequestError(413, f"field 'anchors': {anchors_arr.size} windows exceed the limit "
                                        f"{self.config.max_windows}")
            indices = window_indices(anchors_arr, self.window, stride)
        return ScoreJob(task=task, observations=arrays, indices=indices)

    def _array(self, key: str, entry: Any, spec: dict[str, Any]) -> np.ndarray:
        field = f"observations[{key!r}]"
        if not isinstance(entry, dict) or not {"dtype", "shape", "data"} <= set(entry):
            raise RequestError(400, f"field {field!r}: must be an object with dtype, shape and data (base64)")
        want_dtype = "uint8" if spec["kind"] == "image" else "float32"
        if entry["dtype"] != want_dtype:
            raise RequestError(400, f"field {field!r}: dtype {entry['dtype']!r}, the model reads {spec['kind']}s as "
                                    f"{want_dtype}")
        shape = entry["shape"]
        if not isinstance(shape, list) or not all(isinstance(s, int) and not isinstance(s, bool) and s >= 0
                                                  for s in shape):
            raise RequestError(400, f"field {field!r}: shape must be a list of non-negative integers")
        if not shape_fits(shape[1:], spec["shape"]):
            raise RequestError(400, f"field {field!r}: shape {shape} but the model reads [N, "
                                    f"{', '.join('any' if s is None else str(s) for s in spec['shape'])}]")
        if shape[0] > self.config.max_frames:
            raise RequestError(413, f"field {field!r}: {shape[0]} frames exceed the limit {self.config.max_frames}")
        if not isinstance(entry["data"], str):
            raise RequestError(400, f"field {field!r}: data must be a base64 string")
        try:
            raw = base64.b64decode(entry["data"], validate=True)
        except (binascii.Error, ValueError) as exc:
            raise RequestError(400, f"field {field!r}: data is not valid base64 ({exc})") from exc
        expected = int(np.prod(shape)) * np.dtype(want_dtype).itemsize
        if len(raw) != expected:
            raise RequestError(400, f"field {field!r}: data has {len(raw)} bytes, shape {shape} of {want_dtype} "
                                    f"needs {expected}")
        array = np.frombuffer(raw, dtype=want_dtype).reshape(shape)
        if want_dtype == "float32" and not np.isfinite(array).all():
            raise RequestError(400, f"field {field!r}: contains NaN or inf")
        return array

    def _int_array(self, field: str, value: Any, ndim: int) -> np.ndarray:
        try:
            array = np.asarray(value)
        except (ValueError, TypeError) as exc:
            raise RequestError(400, f"field {field!r}: not a rectangular array of integers") from exc
        if array.ndim != ndim or (array.size and array.dtype.kind not in "iu"):
            raise RequestError(400, f"field {field!r}: must be a {ndim}-D array of integers")
        return array.astype(np.int64).reshape((-1,) if ndim == 1 else (-1, array.shape[-1] if array.size else 0))

    def _indices(self, value: Any, frames: int) -> np.ndarray:
        indices = self._int_array("indices", value, 2)
        if indices.shape[0] > self.config.max_windows:
            raise RequestError(413, f"field 'indices': {indices.shape[0]} windows exceed the limit "
                                    f"{self.config.max_windows}")
        if indices.shape[0] and indices.shape[1] != self.window:
            raise RequestError(400, f"field 'indices': windows of {indices.shape[1]} frames, the model reads "
                                    f"{self.window}")
        if indices.size and (indices.min() < PAD or indices.max() >= frames):
            raise RequestError(400, f"field 'indices': values must be -1 (padding) or frame indices in "
                                    f"[0, {frames - 1}]")
        if indices.size and ((indices == PAD).all(axis=1)).any():
            raise RequestError(400, "field 'indices': a window has no frame (all -1)")
        return indices

    # ------------------------------------------------------------------ scoring
    def score(self, jobs: list[ScoreJob]) -> list[np.ndarray]:
        """``p̂`` for every job's windows, the frames of all jobs encoded in one pass (one pass per image
        size when a model that reads any size gets several)."""
        torch = self.torch
        frames_of, locals_, tasks, offset = [], [], [], 0
        for job in jobs:
            frames, local = compact(job.indices)
            frames_of.append({key: job.observations[key][frames] for key in self.spec})
            locals_.append(np.where(local == PAD, PAD, local + offset))
            tasks += [job.task] * job.num_windows
            offset += len(frames)
        local = np.concatenate(locals_) if locals_ else np.zeros((0, self.window), np.int64)
        out = np.zeros(len(local), dtype=np.float32)
        if len(local):
            with torch.no_grad():
                features = self._encode(frames_of)
                step = max(1, self.config.max_batch)
                for start in range(0, len(local), step):
                    windows, mask = self.model.windows_from_features(features, local[start:start + step])
                    p = self.model.score_features(tasks[start:start + step], windows, mask)
                    out[start:start + step] = p.float().cpu().numpy()
        results, start = [], 0
        for job in jobs:
            results.append(out[start:start + job.num_windows])
            start += job.num_windows
        return results

    def _encode(self, frames_of: list[dict[str, np.ndarray]]) -> Any:
        """Features ``[N, F, d]`` of every job's frames in job order; jobs of one frame shape share passes."""
        torch = self.torch
        groups: dict[tuple, list[int]] = {}
        for j, frames in enumerate(frames_of):
            groups.setdefault(tuple(frames[k].shape[1:] for k in self.spec), []).append(j)
        per_job: list[Any] = [None] * len(frames_of)
        for members in groups.values():
            arrays = {k: np.concatenate([frames_of[j][k] for j in members]) for k in self.spec}
            total = len(next(iter(arrays.values())))
            feats = []
            for start in range(0, total, 256):
                batch = {k: torch.from_numpy(np.ascontiguousarray(v[start:start + 256])).to(self.model.device)
                         for k, v in arrays.items()}
                feats.append(self.model.encode_frames(batch))
            features, at = torch.cat(feats), 0
            for j in members:
                n = len(next(iter(frames_of[j].values())))
                per_job[j] = features[at:at + n]
                at += n
        return torch.cat(per_job)


class Metrics:
    """Counters and recent latencies; a snapshot reports percentiles over the last ``keep`` events."""

    def __init__(self, keep: int = 10000):
        self.lock = threading.Lock()
        self.started = time.time()
        self.requests: collections.Counter[str] = collections.Counter()
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=keep)
        self.batch_windows: collections.deque[int] = collections.deque(maxlen=keep)
        self.batch_requests: collections.deque[int] = collections.deque(maxlen=keep)
        self.model_ms: collections.deque[float] = collections.deque(maxlen=keep)
        self.model_calls = 0
        self.windows_scored = 0

    def request(self, path: str, status: int, latency_s: float) -> None:
        with self.lock:
            self.requests[f"{path} {status}"] += 1
            if path == "/score" and status == 200:
                self.latency_ms.append(latency_s * 1000.0)

    def batch(self, requests: int, windows: int, seconds: float) -> None:
        with self.lock:
            self.model_calls += 1
            self.windows_scored += windows
            self.batch_requests.append(requests)
            self.batch_windows.append(windows)
            self.model_ms.append(seconds * 1000.0)

    def snapshot(self) -> dict[str, Any]:
        def pct(values: Any, q: float) -> float | None:
            return float(np.percentile(np.asarray(values), q)) if values else None

        with self.lock:
            return {"uptime_s": time.time() - self.started, "requests": dict(self.requests),
                    "score_latency_ms": {"p50": pct(self.latency_ms, 50), "p99": pct(self.latency_ms, 99),
                                         "count": len(self.latency_ms)},
                    "model_calls": self.model_calls, "windows_scored": self.windows_scored,
                    "batch_windows": {"mean": float(np.mean(self.batch_windows)) if self.batch_windows else None,
                                      "max": max(self.batch_windows, default=None)},
                    "batch_requests": {"mean": float(np.mean(self.batch_requests)) if self.batch_requests else None,
                                       "max": max(self.batch_requests, default=None)},
                    "model_call_ms": {"p50": pct(self.model_ms, 50), "p99": pct(self.model_ms, 99)}}


class MicroBatcher:
    """One thread owns the model; requests queue up and are scored together."""

    def __init__(self, scorer: Scorer, metrics: Metrics, config: ServeConfig):
        self.scorer, self.metrics, self.config = scorer, metrics, config
        self.queue: queue.Queue[tuple[ScoreJob, Future] | None] = queue.Queue()
        self.thread = threading.Thread(target=self._loop, name="evta-batcher", daemon=True)
        self.thread.start()

    def submit(self, job: ScoreJob) -> Future:
        future: Future = Future()
        self.queue.put((job, future))
        return future

    def close(self) -> None:
        self.queue.put(None)
        self.thread.join(timeout=10)

    def _loop(self) -> None:
        while True:
            item = self.queue.get()
            if item is None:
                return
            batch = [item]
            windows = item[0].num_windows
            deadline = time.monotonic() + self.config.batch_wait_ms / 1000.0
            stop = False
            while windows < self.config.max_batch:
                remaining = deadline - time.monotonic()
                try:
                    nxt = self.queue.get(timeout=max(remaining, 0.0)) if remaining > 0 else self.queue.get_nowait()
                except queue.Empty:
                    break
                if nxt is None:
                    stop = True
                    break
                batch.append(nxt)
                windows += nxt[0].num_windows
            started = time.perf_counter()
            try:
                results = self.scorer.score([job for job, _ in batch])
            except Exception as exc:  # a model failure answers every request of the batch with 500
                for _, future in batch:
                    future.set_exception(exc)
            else:
                self.metrics.batch(len(batch), windows, time.perf_counter() - started)
                for (_, future), result in zip(batch, results):
                    future.set_result(result)
            if stop:
                return


class RewardServer:
    """The HTTP server: ``start()`` serves in a background thread, ``serve_forever()`` in this one."""

    def __init__(self, model: Any, host: str = "127.0.0.1", port: int = 8000, token: str | None = None,
                 config: ServeConfig | None = None, verbose: bool = False):
        self.config = config or ServeConfig()
        self.token = token
        self.metrics = Metrics()
        self.scorer = Scorer(model, self.config)
        self.batcher = MicroBatcher(self.scorer, self.metrics, self.config)
        self.verbose = verbose
        self.httpd = ThreadingHTTPServer((host, port), self._handler_class())
        self.httpd.daemon_threads = True
        self._thread: threading.Thread | None = None

    @property
    def url(self) -> str:
        host, port = self.httpd.server_address[:2]
        return f"http://{host}:{port}"

    def start(self) -> RewardServer:
        self._thread = threading.Thread(target=self.httpd.serve_forever, name="evta-serve", daemon=True)
        self._thread.start()
        return self

    def serve_forever(self) -> None:
        self.httpd.serve_forever()

    def stop(self) -> None:
        self.httpd.shutdown()
        self.httpd.server_close()
        self.batcher.close()

    def __enter__(self) -> RewardServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def _handler_class(self) -> type[BaseHTTPRequestHandler]:
        server = self

        class Handler(BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.1"
            server_version = "evta-serve/1"

            def log_message(self, format: str, *args: Any) -> None:  # noqa: A002 - BaseHTTPRequestHandler's name
                if server.verbose:
                    super().log_message(format, *args)

            def _send(self, status: int, body: dict[str, Any], started: float) -> None:
                data = json.dumps(body).encode()
                # Counted before the answer leaves, so a client that reads /metrics next sees its request.
                server.metrics.request(self.path.split("?")[0], status, time.perf_counter() - started)
                self.send_response(status)
                self.send_header("Content-Type", "application/json")
                self.send_header("Content-Length", str(len(data)))
                if status == 401:
                    self.send_header("WWW-Authenticate", 'Bearer realm="evta"')
                if self.close_connection:
                    self.send_header("Connection", "close")
                self.end_headers()
                self.wfile.write(data)

            def _authorised(self) -> bool:
                if server.token is None:
                    return True
                header = self.headers.get("Authorization", "")
                scheme, _, supplied = header.partition(" ")
                return scheme.lower() == "bearer" and hmac.compare_digest(supplied.strip().encode(),
                                                                          server.token.encode())

            def _refuse_body(self, length: int) -> None:
                # Drain a moderately oversized body so the client reads our answer; drop the connection else.
                if 0 < length <= server.config.max_bytes + 1024 * 1024:
                    self.rfile.read(length)
                else:
                    self.close_connection = True

            def do_GET(self) -> None:  # noqa: N802 - http.server's name
                started = time.perf_counter()
                path = self.path.split("?")[0]
                if path == "/health":
                    return self._send(200, {"status": "ok"}, started)
                if path not in ("/metrics", "/info"):
                    return self._send(404, {"error": f"no such endpoint {path!r}"}, started)
                if not self._authorised():
                    return self._send(401, {"error": "missing or wrong bearer token"}, started)
                body = server.metrics.snapshot() if path == "/metrics" else server.scorer.info()
                return self._send(200, body, started)

            def do_POST(self) -> None:  # noqa: N802 - http.server's name
                started = time.perf_counter()
                path = self.path.split("?")[0]
                try:
                    length = int(self.headers.get("Content-Length", "-1"))
                except ValueError:
                    length = -1
                if path != "/score":
                    self._refuse_body(length)
                    return self._send(404, {"error": f"no such endpoint {path!r}"}, started)
                if not self._authorised():
                    self._refuse_body(length)
                    return self._send(401, {"error": "missing or wrong bearer token"}, started)
                if length < 0:
                    self.close_connection = True
                    return self._send(411, {"error": "Content-Length required"}, started)
                if length > server.config.max_bytes:
                    self._refuse_body(length)
                    return self._send(413, {"error": f"body of {length} bytes exceeds the limit "
                                                     f"{server.config.max_bytes}"}, started)
                try:
                    payload = json.loads(self.rfile.read(length))
                except (json.JSONDecodeError, UnicodeDecodeError) as exc:
                    return self._send(400, {"error": f"body is not valid JSON ({exc})"}, started)
                try:
                    job = server.scorer.parse(payload)
                except RequestError as exc:
                    return self._send(exc.status, {"error": str(exc)}, started)
                future = server.batcher.submit(job)
                try:
                    p = future.result(timeout=server.config.request_timeout_s)
                except FutureTimeout:
                    return self._send(503, {"error": "scoring timed out"}, started)
                except Exception as exc:  # the model raised: report it, keep serving
                    return self._send(500, {"error": f"scoring failed: {type(exc).__name__}: {exc}"}, started)
                return self._send(200, {"p": p.tolist(), "windows": int(len(p))}, started)

        return Handler


# ---------------------------------------------------------------------------------------------- CLI
def read_token(path: str | Path) -> str:
    try:
        token = Path(path).read_text().strip()
    except OSError as exc:
        raise FileNotFoundError(f"{path}: token file unreadable ({exc})") from exc
    if len(token) < 16:
        raise ValueError(f"{path}: the token must be at least 16 characters")
    return token


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--model", required=True, help="checkpoint directory (save_pretrained; either backbone)")
    parser.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    parser.add_argument("--port", type=int, default=8000)
    parser.add_argument("--token-file", default=None,
                        help="file holding the bearer token clients must send; required off loopback")
    parser.add_argument("--max-batch", type=int, default=64, help="most windows per model call")
    parser.add_argument("--max-bytes", type=int, default=64 * 1024 * 1024, help="largest request body")
    parser.add_argument("--max-windows", type=int, default=4096, help="most windows per request")
    parser.add_argument("--max-frames", type=int, default=4096, help="most frames per request")
    parser.add_argument("--batch-wait-ms", type=float, default=2.0,
                        help="how long to wait for concurrent requests to join a batch")
    parser.add_argument("--device", default="cpu", help="torch device for the model")
    parser.add_argument("--verbose", action="store_true", help="log every request")


def run(args: argparse.Namespace) -> int:
    token = read_token(args.token_file) if args.token_file else None
    if token is None and args.host not in LOOPBACK:
        raise ValueError(f"--host {args.host}: serving beyond loopback needs --token-file")
    model = load_model(args.model, device=args.device)
    config = ServeConfig(max_batch=args.max_batch, max_bytes=args.max_bytes, max_windows=args.max_windows,
                         max_frames=args.max_frames, batch_wait_ms=args.batch_wait_ms)
    server = RewardServer(model, args.host, args.port, token=token, config=config, verbose=args.verbose)
    print(f"evta serve: {args.model} on {server.url} (token {'required' if token else 'NOT required'}, "
          f"max batch {config.max_batch})", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0
