"""A Python client for ``evta serve`` (standard library only)."""

from __future__ import annotations

import json
import urllib.error
import urllib.request
from typing import Any

import numpy as np

from evta.serve.server import encode_array


class RewardServerError(RuntimeError):
    """The server refused or failed a request; ``status`` is the HTTP status."""

    def __init__(self, status: int, message: str):
        super().__init__(f"HTTP {status}: {message}")
        self.status = status


class RewardClient:
    """``RewardClient("http://host:8000", token).score(task, observations) -> p̂`` (float32 array).

    ``observations``: ``{key: uint8 [N, H, W, 3] | float32 [N, D]}``, the frames of one episode so far.
    By default every frame is scored (the window ending at it); ``anchors`` picks frames, ``indices``
    gives the windows explicitly (``[B, w]`` frame indices, ``-1`` for left padding).
    """

    def __init__(self, url: str, token: str | None = None, timeout: float = 60.0):
        self.url = url.rstrip("/")
        self.token = token
        self.timeout = timeout

    def _request(self, method: str, path: str, body: dict[str, Any] | None = None) -> dict[str, Any]:
        data = json.dumps(body).encode() if body is not None else None
        request = urllib.request.Request(self.url + path, data=data, method=method)
        if data is not None:
            request.add_header("Content-Type", "application/json")
        if self.token:
            request.add_header("Authorization", f"Bearer {self.token}")
        try:
            with urllib.request.urlopen(request, timeout=self.timeout) as response:
                return json.loads(response.read())
        except urllib.error.HTTPError as exc:
            try:
                message = json.loads(exc.read()).get("error", exc.reason)
            except (json.JSONDecodeError, AttributeError):
                message = str(exc.reason)
            raise RewardServerError(exc.code, message) from None

    def score(self, task: str, observations: dict[str, np.ndarray], anchors: Any = None, indices: Any = None,
              frame_skip: int = 1) -> np.ndarray:
        body: dict[str, Any] = {"task": task, "frame_skip": int(frame_skip),
                                "observations": {k: encode_array(v) for k, v in observations.items()}}
        if anchors is not None:
            body["anchors"] = np.asarray(anchors, dtype=np.int64).tolist()
        if indices is not None:
            body["indices"] = np.asarray(indices, dtype=np.int64).tolist()
        return np.asarray(self._request("POST", "/score", body)["p"], dtype=np.float32)

    def health(self) -> dict[str, Any]:
        return self._request("GET", "/health")

    def info(self) -> dict[str, Any]:
        return self._request("GET", "/info")

    def metrics(self) -> dict[str, Any]:
        return self._request("GET", "/metrics")
