"""``evta serve``: batched success-probability scoring over HTTP, for RL workers on other machines.

The HTTP layer is Starlette on uvicorn (``pip install 'evta[serve]'``). Each request is read and
validated on the event loop and a worker thread, then handed to a micro-batcher, which scores every
request waiting at that moment in one model call (one ``encode_frames`` over all their frames,
``score_features`` in chunks of ``max_batch`` windows) and wakes each request with its own answer. An
answer equals the model's own ``predict`` on the same frames.

Endpoints (JSON in and out):

* ``GET /health`` — ``{"status": "ok"}``, no token needed (for load balancers).
* ``GET /info`` — the model's protocol: window, stride, observation spec, and the server's limits.
* ``GET /metrics`` — request counts by endpoint and status (every path that is not an endpoint counts
  under ``other``), ``/score`` latency p50/p99 and its stages (:data:`SCORE_STAGES`), batch sizes, and
  connection events (refused over the cap, closed by a read timeout, client gone mid-request).
* ``POST /score`` — ``{"task": str, "observations": {key: {"dtype": "uint8"|"float32", "shape": [N, ...],
  "data": base64}}, "anchors": [t, ...] | "indices": [[i, ...], ...], "frame_skip": 1}`` ->
  ``{"p": [...], "windows": n}``. ``anchors`` score the protocol windows ending at those frames;
  ``indices`` are windows of ``w`` frame indices into the sent frames (``-1`` = left padding); neither
  scores every frame.

Every endpoint but ``/health`` needs ``Authorization: Bearer <token>`` (401 otherwise; compared in
constant time). Refusals, each with a JSON ``{"error": ...}`` naming the field or the limit:

* From the headers alone, before any of the body is read: a missing or wrong token (401), a
  ``Content-Length`` over ``max_bytes`` (413), a POST with neither ``Content-Length`` nor chunked
  encoding (411). A refused body of at most 1 MiB is discarded as it arrives, so the client reads the
  answer; a larger one is not read at all: the connection closes after the answer.
* While the body streams: a chunked body is counted as it arrives (413 past ``max_bytes``); a body not
  complete ``body_timeout_s`` after its headers gets 408 and the connection closes.
* Before JSON parsing: nesting deeper than ``max_json_depth``, or more arrays/objects than a request can
  need, gets 400/413 (no recursion on hostile input).
* Then the request itself: bad JSON or a request that does not match the model's spec gets 400; more
  than ``max_windows`` windows, ``max_frames`` frames or a ``task`` longer than ``max_task_chars``
  characters gets 413.

Connections: the request line and headers must arrive within ``header_timeout_s`` of the connection
opening (or of the previous answer on a kept-alive connection), else the connection closes; an idle
kept-alive connection closes after ``keep_alive_s``; past ``max_connections`` open connections a new
one is answered 503 at once and closed. A client that goes away mid-request is counted, not logged.
The server keeps the task-text embeddings of at most ``task_cache`` distinct task strings (least
recently used first out), including the text encoder's own cache of those strings.

Why uvicorn: it is the most widely deployed ASGI server, runs on the standard asyncio loop (no thread
per connection), binds IPv6, shuts down gracefully, and stops reading a request body that the
application has not asked for (past 64 KiB), so a refused body is not buffered. What it lacks is a
deadline for a request whose headers or body never finish: its keep-alive timeout starts only after an
answer. That is added here by a small subclass of its h11 protocol (``GuardedH11Protocol``), which
hooks the ``asyncio.Protocol`` callbacks and uvicorn's ``on_response_complete`` and reads h11's public
connection state (``their_state``), so it leans on little of uvicorn's internals. Hypercorn, the
alternative with built-in read timeouts, applies its timeout to each read, so a client that sends one
byte every few seconds is never cut off; and it has no connection cap.
"""

from __future__ import annotations

import asyncio
import base64
import binascii
import collections
import contextlib
import dataclasses
import hmac
import json
import logging
import math
import queue
import re
import socket
import sys
import threading
import time
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import numpy as np

from evta.config import opt
from evta.data.schema import spec_dtype
from evta.data.windows import PAD, index_stride, window_indices
from evta.data.windows import WindowJob as ScoreJob  # one request's windows
from evta.models.factory import observation_spec, shape_fits

LOOPBACK = ("127.0.0.1", "localhost", "::1")
ENDPOINTS = {"/health": ("GET",), "/info": ("GET",), "/metrics": ("GET",), "/score": ("POST",)}
OTHER_PATHS = "other"
"""The one metrics key under which requests to paths that are not endpoints are counted."""
DRAIN_BYTES = 1024 * 1024
"""A body refused from its headers is discarded as it arrives up to this size; above it, not read."""
BODY_GRACE_S = 1.0
"""The connection-level body deadline trails the application's (which answers 408) by this much."""
SERVE_EXTRA = "pip install 'evta[serve]'"
# Bodies up to this size are parsed on the event loop (0.83 ms for the load test's 288 KiB online request
# with orjson and pybase64, growing with the body); larger ones in a worker thread, so that one big request
# cannot stall the other connections.
INLINE_PARSE_BYTES = 1024 * 1024
SCORE_STAGES = ("body_read", "parse", "queue", "handoff")
"""Where a good ``/score`` request's time goes, in order: its body arriving, parsing and validation (on
the event loop, or a worker thread for bodies over ``INLINE_PARSE_BYTES``), waiting in the batcher's
queue, then the model call it joined (timed per call, as ``model_call_ms``), and the answer's hand-off
from the batcher's thread back to the event loop."""


@dataclasses.dataclass
class ServeConfig:
    max_batch: int = opt(64, "most windows per model call; concurrent requests are merged up to this size")
    max_bytes: int = opt(64 * 1024 * 1024, "largest request body accepted, in bytes (413 above)")
    max_windows: int = opt(4096, "most windows one request may ask for (413 above)")
    max_frames: int = opt(4096, "most frames one request may send (413 above)")
    batch_wait_ms: float = opt(2.0, "how long the batcher waits for more requests once one is queued, in ms")
    request_timeout_s: float = opt(120.0, "seconds a request's scoring may take; longer gets 503",
                                   aliases=("--request-timeout",))
    max_task_chars: int = opt(1024, "longest task string accepted (413 above), checked before the model sees it")
    task_cache: int = opt(1024, "distinct task strings whose text embeddings are kept (least recently used "
                                "dropped first)")
    max_json_depth: int = opt(32, "deepest JSON nesting accepted (400 above); a request needs 4 levels")
    header_timeout_s: float = opt(10.0, "seconds for the request line and headers to arrive after the connection "
                                        "opens (or after the previous answer on a kept-alive connection); else "
                                        "the connection closes", aliases=("--header-timeout",))
    body_timeout_s: float = opt(30.0, "seconds for the whole body to arrive after the headers (408 and close "
                                      "otherwise)", aliases=("--body-timeout",))
    keep_alive_s: float = opt(5.0, "seconds after which an idle kept-alive connection closes",
                              aliases=("--keep-alive",))
    max_connections: int = opt(256, "most open connections; one more is answered 503 and closed")
    shutdown_timeout_s: float = opt(5.0, "seconds the server waits at shutdown for requests in flight before "
                                         "cancelling them", aliases=("--shutdown-timeout",))

    def __post_init__(self) -> None:
        for name in ("max_batch", "max_bytes", "max_windows", "max_frames", "max_task_chars", "task_cache",
                     "max_connections"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be >= 1, got {getattr(self, name)}")
        if self.max_json_depth < 4:
            raise ValueError(f"--max-json-depth must be >= 4 (a request nests 4 levels), got {self.max_json_depth}")
        for name in ("request_timeout_s", "header_timeout_s", "body_timeout_s", "keep_alive_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) > 0):
                raise ValueError(f"--{name.replace('_', '-')} must be a positive number of seconds, "
                                 f"got {getattr(self, name)}")
        for name in ("batch_wait_ms", "shutdown_timeout_s"):
            if not (math.isfinite(getattr(self, name)) and getattr(self, name) >= 0):
                raise ValueError(f"--{name.replace('_', '-')} must be >= 0, got {getattr(self, name)}")


class RequestError(Exception):
    """A request refused with an HTTP status; the message names the field."""

    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


def encode_array(array: np.ndarray) -> dict[str, Any]:
    """The wire form of one observation array (also used by the client)."""
    array = np.ascontiguousarray(array)
    return {"dtype": str(array.dtype), "shape": list(array.shape), "data": base64.b64encode(array.tobytes()).decode()}


# A JSON string (escapes included) and every byte that is not a bracket: what json_nesting strips.
_JSON_STRING = re.compile(rb'"[^"\\]*(?:\\.[^"\\]*)*"', re.DOTALL)
_NOT_BRACKETS = bytes(sorted(set(range(256)) - set(b"[]{}")))


def json_nesting(body: bytes | bytearray, max_containers: int | None = None) -> tuple[int, int]:
    """``(deepest nesting, number of arrays and objects)`` of a JSON text, brackets inside strings not
    counted. Runs in regular expressions and numpy, without recursion, so it can measure a hostile body
    before the JSON parser reads it. Past ``max_containers`` it stops counting: the count is then
    ``max_containers + 1`` and the depth that of the brackets counted."""
    structure = _JSON_STRING.sub(b"", body).translate(None, _NOT_BRACKETS)
    if not structure:
        return 0, 0
    cut = max_containers is not None and len(structure) > 2 * max_containers + 2
    if cut:  # the depth of the first brackets still tells a deep nest from a long flat list
        structure = structure[:2 * max_containers + 2]
    codes = np.frombuffer(bytes(structure), dtype=np.uint8)
    opens = (codes == ord("[")) | (codes == ord("{"))
    depth = np.cumsum(np.where(opens, 1, -1), dtype=np.int64)
    return int(depth.max()), (max_containers + 1 if cut else int(opens.sum()))


class Scorer:
    """Validates requests against a model's spec and scores several requests in one model call."""

    def __init__(self, model: Any, config: ServeConfig):
        from evta.models import (
            scoring,  # torch: not needed by the client, which imports encode_array from here
        )

        self.model = model.eval()
        self.config = config
        self.spec = observation_spec(model)  # a request's other keys are ignored
        self.obs_set = model.obs_set  # declared on every SuccessModel
        self.window = int(model.window)
        self.stride = int(model.stride)
        self.engine = scoring.BatchScorer(self.model, config.max_batch, config.task_cache)
        self._loads, self._b64decode = body_codecs()

    def info(self) -> dict[str, Any]:
        return {"model": type(self.model).__name__, "window": self.window, "stride": self.stride,
                "obs_set": self.obs_set, "obs_spec": self.spec, "max_batch": self.config.max_batch,
                "max_bytes": self.config.max_bytes, "max_windows": self.config.max_windows,
                "max_frames": self.config.max_frames, "max_task_chars": self.config.max_task_chars}

    # ------------------------------------------------------------------ validation
    def parse_body(self, body: bytes | bytearray) -> ScoreJob:
        """A request body (JSON bytes) to a job; its nesting is measured before the JSON parser reads it."""
        depth_limit = self.config.max_json_depth
        if body.count(b"[") + body.count(b"{") > depth_limit:  # else neither limit can be reached
            most = self.config.max_windows + 256  # one array per window of 'indices', and a few
            depth, containers = json_nesting(body, most)
            if depth > depth_limit:
                more = "+" if containers > most else ""  # counted over the first brackets only
                raise RequestError(400, f"body nests JSON {depth}{more} levels deep; the limit is {depth_limit}")
            if containers > most:
                raise RequestError(413, f"body holds more than {most} JSON arrays/objects; a request needs "
                                        f"one per window of 'indices' and a few more")
        try:
            payload = self._loads(body)
        except (json.JSONDecodeError, UnicodeDecodeError) as exc:
            raise RequestError(400, f"body is not valid JSON ({exc})") from None
        return self.parse(payload)

    def parse(self, payload: Any) -> ScoreJob:
        if not isinstance(payload, dict):
            raise RequestError(400, "request body must be a JSON object")
        task = payload.get("task")
        if not isinstance(task, str) or not task.strip():
            raise RequestError(400, "field 'task': must be a non-empty string")
        if len(task) > self.config.max_task_chars:
            raise RequestError(413, f"field 'task': {len(task)} characters exceed the limit "
                                    f"{self.config.max_task_chars}")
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
        want_dtype = spec_dtype(spec)  # as the model's declared features say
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
            raw = self._b64decode(entry["data"], validate=True)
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
        size when a model that reads any size gets several): :class:`evta.models.scoring.BatchScorer`."""
        return self.engine.score(jobs)


class Metrics:
    """Counters and recent latencies; a snapshot reports percentiles over the last ``keep`` events."""

    def __init__(self, keep: int = 10000):
        self.lock = threading.Lock()
        self.started = time.time()
        self.requests: collections.Counter[str] = collections.Counter()
        self.connections: collections.Counter[str] = collections.Counter()
        self.latency_ms: collections.deque[float] = collections.deque(maxlen=keep)
        self.batch_windows: collections.deque[int] = collections.deque(maxlen=keep)
        self.batch_requests: collections.deque[int] = collections.deque(maxlen=keep)
        self.model_ms: collections.deque[float] = collections.deque(maxlen=keep)
        self.stage_ms = {name: collections.deque(maxlen=keep) for name in SCORE_STAGES}
        self.model_calls = 0
        self.windows_scored = 0

    def request(self, path: str, status: int, latency_s: float) -> None:
        """Count one answer; ``path`` is an endpoint or :data:`OTHER_PATHS` (the caller maps it)."""
        with self.lock:
            self.requests[f"{path} {status}"] += 1
            if path == "/score" and status == 200:
                self.latency_ms.append(latency_s * 1000.0)

    def connection(self, event: str) -> None:
        """Count a connection event: ``refused`` (over the cap), ``header_timeout``, ``body_timeout``,
        ``client_gone`` (the client left mid-request)."""
        with self.lock:
            self.connections[event] += 1

    def stage(self, name: str, seconds: float) -> None:
        """One request's time in one of :data:`SCORE_STAGES`."""
        with self.lock:
            self.stage_ms[name].append(seconds * 1000.0)

    def batch(self, requests: int, windows: int, seconds: float) -> None:
        with self.lock:
            self.model_calls += 1
            self.windows_scored += windows
            self.batch_requests.append(requests)
            self.batch_windows.append(windows)
            self.model_ms.append(seconds * 1000.0)

    def snapshot(self, open_connections: int | None = None) -> dict[str, Any]:
        def pct(values: Any, q: float) -> float | None:
            return float(np.percentile(np.asarray(values), q)) if values else None

        with self.lock:
            connections: dict[str, Any] = {"open": open_connections, **self.connections}
            return {"uptime_s": time.time() - self.started, "requests": dict(self.requests),
                    "connections": connections,
                    "score_latency_ms": {"p50": pct(self.latency_ms, 50), "p99": pct(self.latency_ms, 99),
                                         "count": len(self.latency_ms)},
                    "model_calls": self.model_calls, "windows_scored": self.windows_scored,
                    "batch_windows": {"mean": float(np.mean(self.batch_windows)) if self.batch_windows else None,
                                      "max": max(self.batch_windows, default=None)},
                    "batch_requests": {"mean": float(np.mean(self.batch_requests)) if self.batch_requests else None,
                                       "max": max(self.batch_requests, default=None)},
                    "model_call_ms": {"p50": pct(self.model_ms, 50), "p99": pct(self.model_ms, 99)},
                    "score_stages_ms": {name: {"p50": pct(values, 50), "p99": pct(values, 99)}
                                        for name, values in self.stage_ms.items()}}


class MicroBatcher:
    """One thread owns the model; requests queue up and are scored together."""

    def __init__(self, scorer: Scorer, metrics: Metrics, config: ServeConfig):
        self.scorer, self.metrics, self.config = scorer, metrics, config
        self.queue: queue.Queue[tuple[ScoreJob, Future] | None] = queue.Queue()
        self.thread = threading.Thread(target=self._loop, name="evta-batcher", daemon=True)
        self.thread.start()

    def submit(self, job: ScoreJob) -> Future:
        future: Future = Future()
        future.submitted = time.perf_counter()  # type: ignore[attr-defined]  # for the queue-wait metric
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
            batch = [(job, future) for job, future in batch if future.set_running_or_notify_cancel()]
            windows = sum(job.num_windows for job, _ in batch)
            started = time.perf_counter()
            for _, future in batch:
                self.metrics.stage("queue", started - future.submitted)
            try:
                results = self.scorer.score([job for job, _ in batch]) if batch else []
            except Exception as exc:  # a model failure answers every request of the batch with 500
                for _, future in batch:
                    future.set_exception(exc)
            else:
                if batch:
                    self.metrics.batch(len(batch), windows, time.perf_counter() - started)
                for (_, future), result in zip(batch, results):
                    future.set_result(result)
            if stop:
                return


# ---------------------------------------------------------------------------------------------- HTTP
def serve_packages() -> tuple[Any, Any]:
    """``(uvicorn, starlette)``, or a RuntimeError that says how to install the serve extra."""
    try:
        import starlette
        import uvicorn
    except ImportError as exc:
        raise RuntimeError(f"evta serve needs uvicorn and starlette ({exc.name or exc} is not installed): "
                           f"{SERVE_EXTRA}") from None
    body_codecs()
    return uvicorn, starlette


def body_codecs() -> tuple[Any, Any]:
    """``(loads, b64decode)`` for request bodies: orjson and pybase64, which decode a request's JSON and
    base64 frames several times faster than the standard library (parsing the load test's 288 KiB online
    request: 4.2 ms with ``json`` and ``base64``, 0.83 ms with these; docs/SERVE.md). Same accepted
    inputs, except that orjson also refuses NaN/Infinity literals and integers beyond 64 bits."""
    try:
        import orjson
        import pybase64
    except ImportError as exc:
        raise RuntimeError(f"evta serve needs orjson and pybase64 ({exc.name or exc} is not installed): "
                           f"{SERVE_EXTRA}") from None
    return orjson.loads, pybase64.b64decode


def bind_socket(host: str, port: int, backlog: int = 2048) -> socket.socket:
    """A listening TCP socket on ``host`` (an IPv4 or IPv6 address or a name) and ``port`` (0: any free)."""
    family, kind, proto, _, address = socket.getaddrinfo(host or None, port, type=socket.SOCK_STREAM,
                                                         flags=socket.AI_PASSIVE)[0]
    sock = socket.socket(family, kind, proto)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
        sock.listen(backlog)
    except OSError as exc:
        sock.close()
        raise OSError(f"cannot listen on {host} port {port}: {exc.strerror or exc}") from exc
    sock.setblocking(False)
    return sock


def _busy_answer() -> bytes:
    body = json.dumps({"error": "too many open connections; try again shortly"}).encode()
    head = ("HTTP/1.1 503 Service Unavailable\r\ncontent-type: application/json\r\n"
            f"content-length: {len(body)}\r\nretry-after: 1\r\nconnection: close\r\n\r\n")
    return head.encode() + body


def guarded_protocol(config: ServeConfig, metrics: Metrics) -> type:
    """uvicorn's h11 protocol with a connection cap and deadlines for the headers and the body.

    h11's ``their_state`` tells the phase: ``IDLE`` (waiting for a request's headers), ``SEND_BODY``
    (the headers are in, the body is arriving), anything else (the request is in; no read deadline).
    Each change of phase restarts one timer; when it fires, the connection closes."""
    import h11
    from uvicorn.protocols.http.h11_impl import H11Protocol

    deadlines = {h11.IDLE: ("header_timeout", config.header_timeout_s),
                 h11.SEND_BODY: ("body_timeout", config.body_timeout_s + BODY_GRACE_S)}
    busy = _busy_answer()

    class GuardedH11Protocol(H11Protocol):
        _read_phase: str | None = None
        _read_timer: asyncio.TimerHandle | None = None

        def connection_made(self, transport: Any) -> None:
            super().connection_made(transport)
            if len(self.connections) > config.max_connections:
                metrics.connection("refused")
                transport.write(busy)
                transport.close()
                return
            self._watch_reads()

        def data_received(self, data: bytes) -> None:
            super().data_received(data)
            self._watch_reads()

        def on_response_complete(self) -> None:
            super().on_response_complete()
            self._watch_reads()

        def connection_lost(self, exc: Exception | None) -> None:
            self._stop_read_timer()
            super().connection_lost(exc)

        def _watch_reads(self) -> None:
            deadline = None if self.transport.is_closing() else deadlines.get(self.conn.their_state)
            phase = deadline[0] if deadline else None
            if phase == self._read_phase:
                return
            self._stop_read_timer()
            self._read_phase = phase
            if deadline is not None:
                self._read_timer = self.loop.call_later(deadline[1], self._read_timed_out)

        def _stop_read_timer(self) -> None:
            if self._read_timer is not None:
                self._read_timer.cancel()
                self._read_timer = None

        def _read_timed_out(self) -> None:
            self._read_timer = None
            if not self.transport.is_closing():
                metrics.connection(self._read_phase or "read_timeout")
                self.transport.close()

    return GuardedH11Protocol


class _OncePerMinute(logging.Filter):
    """Lets each distinct warning through once a minute: a client can make uvicorn warn on every request
    (malformed HTTP, unsupported upgrades), which must not flood the log. Errors always pass."""

    def __init__(self, every_s: float = 60.0):
        super().__init__()
        self.every_s = every_s
        self.lock = threading.Lock()
        self.last: dict[str, float] = {}
        self.suppressed: collections.Counter[str] = collections.Counter()

    def filter(self, record: logging.LogRecord) -> bool:
        if record.levelno >= logging.ERROR:
            return True
        key, now = str(record.msg)[:200], time.monotonic()
        with self.lock:
            if now - self.last.get(key, float("-inf")) < self.every_s:
                self.suppressed[key] += 1
                return False
            if len(self.last) > 256:
                self.last.clear()
            self.last[key] = now
            more = self.suppressed.pop(key, 0)
        if more:
            record.msg = f"{record.msg} ({more} more like it in the last {self.every_s:.0f} s)"
        return True


class RewardServer:
    """The HTTP server: ``start()`` serves in a background thread, ``serve_forever()`` in this one."""

    def __init__(self, model: Any, host: str = "127.0.0.1", port: int = 8000, token: str | None = None,
                 config: ServeConfig | None = None, verbose: bool = False):
        uvicorn, _ = serve_packages()
        self.config = config or ServeConfig()
        self.token = token
        self.verbose = verbose
        self.metrics = Metrics()
        self.scorer = Scorer(model, self.config)
        self.socket = bind_socket(host, port)
        self.address: tuple[str, int] = tuple(self.socket.getsockname()[:2])  # type: ignore[assignment]
        self.batcher = MicroBatcher(self.scorer, self.metrics, self.config)
        c = self.config
        self._uvicorn = uvicorn.Server(uvicorn.Config(
            self._app(), http=guarded_protocol(c, self.metrics), lifespan="off", log_config=None,
            access_log=False, proxy_headers=False, server_header=False, headers=[("server", "evta-serve/1")],
            timeout_keep_alive=c.keep_alive_s, timeout_graceful_shutdown=c.shutdown_timeout_s,
            limit_concurrency=2 * c.max_connections + 1))  # in-flight tasks; connections are capped above
        self._log_filter = _OncePerMinute()
        self._thread: threading.Thread | None = None
        self._failure: BaseException | None = None

    @property
    def url(self) -> str:
        host, port = self.address
        return f"http://[{host}]:{port}" if ":" in host else f"http://{host}:{port}"

    def start(self) -> RewardServer:
        """Serve in a background thread; returns once the server accepts connections."""
        self._thread = threading.Thread(target=self._serve_in_thread, name="evta-serve", daemon=True)
        self._thread.start()
        deadline = time.monotonic() + 30
        while not self._uvicorn.started and self._thread.is_alive() and time.monotonic() < deadline:
            time.sleep(0.01)
        if not self._uvicorn.started:
            raise RuntimeError(f"evta serve did not start on {self.url}: {self._failure!r}")
        return self

    def serve_forever(self) -> None:
        """Serve in this thread until SIGINT/SIGTERM (answers in flight are finished first)."""
        self._quiet(True)
        try:
            asyncio.run(self._uvicorn.serve(sockets=[self.socket]))
        finally:
            self._quiet(False)

    def stop(self) -> None:
        self._uvicorn.should_exit = True
        if self._thread is not None:
            self._thread.join(timeout=self.config.shutdown_timeout_s + 10)
            self._thread = None
        self.socket.close()
        self.batcher.close()

    def __enter__(self) -> RewardServer:
        return self.start()

    def __exit__(self, *exc: Any) -> None:
        self.stop()

    def _serve_in_thread(self) -> None:
        self._quiet(True)
        try:
            asyncio.run(self._uvicorn.serve(sockets=[self.socket]))
        except BaseException as exc:  # reported by start(); a thread cannot raise to its caller
            self._failure = exc
        finally:
            self._quiet(False)

    def _quiet(self, on: bool) -> None:
        logger = logging.getLogger("uvicorn.error")
        if on:
            logger.addFilter(self._log_filter)
        else:
            logger.removeFilter(self._log_filter)

    # ------------------------------------------------------------------ the application
    def _app(self) -> Any:
        from starlette.applications import Starlette
        from starlette.exceptions import HTTPException
        from starlette.routing import Route

        routes = [Route(path, getattr(self, "_" + path.strip("/")), methods=list(methods))
                  for path, methods in ENDPOINTS.items()]
        return Starlette(routes=routes, exception_handlers={HTTPException: self._not_routed})

    def _answer(self, request: Any, status: int, body: dict[str, Any], started: float, close: bool = False,
                headers: dict[str, str] | None = None) -> Any:
        from starlette.responses import Response

        path = request.scope["path"]
        key = path if path in ENDPOINTS else OTHER_PATHS
        data = json.dumps(body).encode()
        # Counted before the answer leaves, so a client that reads /metrics next sees its request.
        self.metrics.request(key, status, time.perf_counter() - started)
        headers = dict(headers or {})
        if status == 401:
            headers["WWW-Authenticate"] = 'Bearer realm="evta"'
        if close:
            headers["Connection"] = "close"
        if self.verbose:
            client = request.client.host if request.client else "-"
            print(f'{client} - "{request.method} {path[:200]}" {status} '
                  f'{(time.perf_counter() - started) * 1000:.1f} ms', file=sys.stderr, flush=True)
        return Response(data, status_code=status, media_type="application/json", headers=headers)

    def _authorised(self, request: Any) -> bool:
        if self.token is None:
            return True
        scheme, _, supplied = request.headers.get("authorization", "").partition(" ")
        return scheme.lower() == "bearer" and hmac.compare_digest(supplied.strip().encode(), self.token.encode())

    @staticmethod
    def _body_framing(request: Any) -> tuple[int | None, bool]:
        """``(Content-Length or None, chunked)`` from the headers."""
        chunked = "chunked" in request.headers.get("transfer-encoding", "").lower()
        try:
            length = int(request.headers["content-length"])
        except (KeyError, ValueError):
            length = None
        return length, chunked

    def _close_unread(self, request: Any) -> bool:
        """Whether answering without reading the body must also close the connection: a small refused
        body is discarded as it arrives (so the client reads the answer); a large or chunked one is not."""
        length, chunked = self._body_framing(request)
        return chunked or (length is not None and length > DRAIN_BYTES)

    async def _not_routed(self, request: Any, exc: Any) -> Any:
        started = time.perf_counter()
        path = request.scope["path"]
        if exc.status_code == 405 and path in ENDPOINTS:
            allowed = ", ".join(ENDPOINTS[path])
            return self._answer(request, 405, {"error": f"{path} takes {allowed}, not {request.method}"}, started,
                                close=self._close_unread(request), headers={"Allow": allowed})
        if exc.status_code == 404:
            return self._answer(request, 404, {"error": f"no such endpoint {path[:200]!r}"}, started,
                                close=self._close_unread(request))
        return self._answer(request, exc.status_code, {"error": str(exc.detail)}, started,
                            close=self._close_unread(request))

    async def _health(self, request: Any) -> Any:
        return self._answer(request, 200, {"status": "ok"}, time.perf_counter())

    async def _info(self, request: Any) -> Any:
        started = time.perf_counter()
        if not self._authorised(request):
            return self._answer(request, 401, {"error": "missing or wrong bearer token"}, started)
        return self._answer(request, 200, self.scorer.info(), started)

    async def _metrics(self, request: Any) -> Any:
        started = time.perf_counter()
        if not self._authorised(request):
            return self._answer(request, 401, {"error": "missing or wrong bearer token"}, started)
        connections = getattr(self._uvicorn, "server_state", None)
        open_now = len(connections.connections) if connections is not None else None
        return self._answer(request, 200, self.metrics.snapshot(open_now), started)

    async def _score(self, request: Any) -> Any:
        from starlette.concurrency import run_in_threadpool
        from starlette.requests import ClientDisconnect
        from starlette.responses import Response

        started = time.perf_counter()
        c = self.config
        length, chunked = self._body_framing(request)
        # Everything up to the body read is decided from the headers alone.
        if not self._authorised(request):
            return self._answer(request, 401, {"error": "missing or wrong bearer token"}, started,
                                close=self._close_unread(request))
        if length is None and not chunked:
            return self._answer(request, 411, {"error": "Content-Length required"}, started)
        if length is not None and length > c.max_bytes:
            return self._answer(request, 413, {"error": f"body of {length} bytes exceeds the limit {c.max_bytes}"},
                                started, close=self._close_unread(request))
        try:
            body = await asyncio.wait_for(self._read_body(request, c.max_bytes), timeout=c.body_timeout_s)
            read = time.perf_counter()
            job = (self.scorer.parse_body(body) if len(body) <= INLINE_PARSE_BYTES
                   else await run_in_threadpool(self.scorer.parse_body, body))
            parsed = time.perf_counter()
            del body
        except RequestError as exc:  # a 413 mid-stream leaves the rest of a chunked body unread: close
            return self._answer(request, exc.status, {"error": str(exc)}, started, close=exc.status == 413 and chunked)
        except asyncio.TimeoutError:
            return self._answer(request, 408, {"error": f"body not received within {c.body_timeout_s:g} s"},
                                started, close=True)
        except ClientDisconnect:  # nobody to answer; counted, not logged
            self.metrics.connection("client_gone")
            return Response(status_code=400)
        except Exception as exc:  # a request the checks above did not foresee: answer it, keep serving
            return self._answer(request, 400, {"error": f"request not readable: {type(exc).__name__}: {exc}"},
                                started, close=True)
        try:
            p = await self._result(self.batcher.submit(job), c.request_timeout_s)
        except asyncio.TimeoutError:
            return self._answer(request, 503, {"error": "scoring timed out"}, started)
        except Exception as exc:  # the model raised: report it, keep serving
            return self._answer(request, 500, {"error": f"scoring failed: {type(exc).__name__}: {exc}"}, started)
        self.metrics.stage("body_read", read - started)
        self.metrics.stage("parse", parsed - read)
        return self._answer(request, 200, {"p": p.tolist(), "windows": int(len(p))}, started)

    @staticmethod
    async def _read_body(request: Any, limit: int) -> bytearray:
        body = bytearray()
        async for chunk in request.stream():
            if len(body) + len(chunk) > limit:
                raise RequestError(413, f"body exceeds the limit {limit} bytes")
            body += chunk
        return body

    async def _result(self, future: Future, timeout: float) -> Any:
        """The batcher's answer, awaited without blocking the event loop; on timeout the job still runs,
        its answer is dropped."""
        loop = asyncio.get_running_loop()
        waiter = loop.create_future()

        def transfer(done: Future, finished: float) -> None:
            if waiter.done():
                return
            exc = done.exception()
            if exc is not None:
                waiter.set_exception(exc)
            else:
                self.metrics.stage("handoff", time.perf_counter() - finished)
                waiter.set_result(done.result())

        def on_done(done: Future) -> None:
            with contextlib.suppress(RuntimeError):  # the loop has closed: nobody waits any more
                loop.call_soon_threadsafe(transfer, done, time.perf_counter())

        future.add_done_callback(on_done)
        return await asyncio.wait_for(waiter, timeout)


# ---------------------------------------------------------------------------------------------- CLI
def read_token(path: str | Path) -> str:
    try:
        token = Path(path).read_text().strip()
    except OSError as exc:
        raise FileNotFoundError(f"{path}: token file unreadable ({exc})") from exc
    if len(token) < 16:
        raise ValueError(f"{path}: the token must be at least 16 characters")
    return token
