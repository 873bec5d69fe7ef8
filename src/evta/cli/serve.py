"""``evta serve``: batched scoring over HTTP (:class:`evta.serve.server.RewardServer`)."""

from __future__ import annotations

import argparse
import dataclasses
import sys

import torch

from evta.config import add_dataclass_arguments, dataclass_from_args, opt, same_as
from evta.eval.score import ScoreConfig
from evta.models.factory import load_model
from evta.serve.server import LOOPBACK, RewardServer, ServeConfig, read_token, serve_packages


@dataclasses.dataclass
class ServeRunConfig:
    """The options of ``evta serve`` beyond the server's limits (:class:`ServeConfig`): what to serve, where."""

    model: str = same_as(ScoreConfig, "model")
    host: str = opt("127.0.0.1", "address to bind, IPv4 or IPv6 (the default is loopback only; ::1 for IPv6 "
                                 "loopback)")
    port: int = opt(8000, "port to bind (0: any free port)")
    token_file: str | None = opt(None, "file holding the bearer token clients must send; required off loopback")
    device: str = opt("cpu", "torch device for the model")
    verbose: bool = opt(False, "log every request")
    threads: int = same_as(ScoreConfig, "threads")


CONFIGS = (ServeRunConfig, ServeConfig)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    add_dataclass_arguments(parser, ServeRunConfig)
    add_dataclass_arguments(parser, ServeConfig)


def run(args: argparse.Namespace) -> int:
    serve_packages()  # a missing extra is reported before the model loads
    opts = dataclass_from_args(ServeRunConfig, args)
    token = read_token(opts.token_file) if opts.token_file else None
    if token is None and opts.host not in LOOPBACK:
        raise ValueError(f"--host {opts.host}: serving beyond loopback needs --token-file")
    config = dataclass_from_args(ServeConfig, args)  # a bad limit is refused before the model loads
    if opts.threads:
        torch.set_num_threads(opts.threads)
    model = load_model(opts.model, device=opts.device)
    server = RewardServer(model, opts.host, opts.port, token=token, config=config, verbose=opts.verbose)
    print(f"evta serve: {opts.model} on {server.url} (token {'required' if token else 'NOT required'}, "
          f"max batch {config.max_batch})", file=sys.stderr, flush=True)
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.stop()
    return 0
