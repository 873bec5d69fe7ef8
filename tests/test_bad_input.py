"""Bad input, table-driven: every malformed episode, store, checkpoint and command line gets ONE clear error
that names what is wrong and where, the CLI exits non-zero with one line (no traceback), and the data on
disk is left byte-for-byte as it was.
"""

from __future__ import annotations

import ast
import dataclasses
import hashlib
import json
import pickle
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from evta.cli import main  # noqa: E402
from evta.data.episode import Episode, EpisodeError  # noqa: E402
from evta.data.store import EpisodeStore, StoreError, open_store  # noqa: E402
from evta.models.base import CheckpointError  # noqa: E402
from evta.models.reward_model import ModelConfig, RewardModel  # noqa: E402

SRC = Path(__file__).resolve().parents[1] / "src" / "evta"
H = 16


# ---------------------------------------------------------------------------------------------- fixtures
def observations(frames: int = 6, seed: int = 0) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(seed)
    return {"cam": rng.integers(0, 256, (frames, H, H, 3), dtype=np.uint8),
            "state": rng.standard_normal((frames, 3)).astype(np.float32)}


def episode(seed: int = 0, **over) -> Episode:
    fields = dict(task="open the drawer", observations=observations(seed=seed), success=seed % 2 == 0,
                  name=f"ep{seed}")
    fields.update(over)
    return Episode(**fields)


def tree_hash(root: Path) -> str:
    """Hash of every file's path and bytes under ``root`` (what "left untouched" means)."""
    digest = hashlib.sha256()
    for path in sorted(p for p in root.rglob("*")):
        digest.update(str(path.relative_to(root)).encode())
        if path.is_file():
            digest.update(path.read_bytes())
    return digest.hexdigest()


@pytest.fixture(scope="module")
def good(tmp_path_factory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("good")
    store = EpisodeStore(root / "store")
    for seed in range(3):
        store.append(episode(seed), source="test", seed=seed)
    torch.manual_seed(0)
    model = RewardModel(ModelConfig(obs_spec=episode().spec(), window=5, stride=2, text_encoder="hash",
                                    d_model=16, n_layers=1, n_heads=2, conv_channels=(8, 8)))
    model.save_pretrained(root / "model")
    return {"store": root / "store", "model": root / "model"}


def copy_of(src: Path, dst: Path) -> Path:
    import shutil

    shutil.copytree(src, dst)
    return dst


# ---------------------------------------------------------------------------------------------- episodes
def _obs_with(**arrays) -> dict[str, np.ndarray]:
    obs = observations()
    obs.update(arrays)
    return {k: v for k, v in obs.items() if v is not None}


def _nan_state():
    state = observations()["state"]
    state[3, 1] = np.nan
    return _obs_with(state=state)


def _inf_state():
    state = observations()["state"]
    state[0, 0] = np.inf
    return _obs_with(state=state)


EPISODE_CASES: list[tuple[str, dict, str]] = [
    # (name, Episode fields that differ from a valid one, regex the message must match)
    ("nan in state", {"observations": _nan_state()}, r"'ep0'.*observations\['state'\].*NaN or inf.*frame 3"),
    ("inf in state", {"observations": _inf_state()}, r"'ep0'.*observations\['state'\].*NaN or inf.*frame 0"),
    ("float image", {"observations": _obs_with(cam=np.zeros((6, H, H, 3), np.float32))},
     r"observations\['cam'\].*images must be uint8, got float32"),
    ("float64 state", {"observations": _obs_with(state=np.zeros((6, 3)))},
     r"observations\['state'\].*must be float32, got float64"),
    ("ragged lengths", {"observations": _obs_with(state=np.zeros((5, 3), np.float32))},
     r"observations\['state'\].*has 5 frames but 'cam' has 6"),
    ("zero length", {"observations": {"state": np.zeros((0, 3), np.float32)}},
     r"observations\['state'\].*zero length"),
    ("4-channel image", {"observations": _obs_with(cam=np.zeros((6, H, H, 4), np.uint8))},
     r"observations\['cam'\].*\[T\+1, H, W, 3\].*\(6, 16, 16, 4\)"),
    ("3-d array", {"observations": _obs_with(cam=np.zeros((6, H, H), np.uint8))},
     r"observations\['cam'\].*must be \[T\+1, H, W, 3\] \(image\) or \[T\+1, D\]"),
    ("list instead of array", {"observations": _obs_with(state=[[0.0] * 3] * 6)},
     r"observations\['state'\].*must be a numpy array, got list"),
    ("no observations", {"observations": {}}, r"field 'observations'.*no observations"),
    ("label missing", {"success": None}, r"field 'success'.*must be a bool, got NoneType"),
    ("label as string", {"success": "yes"}, r"field 'success'.*must be a bool, got str"),
    ("target out of range", {"success": False, "target": 1.5}, r"field 'target'.*must be in \[0, 1\], got 1.5"),
    ("target nan", {"success": False, "target": float("nan")}, r"field 'target'.*must be in \[0, 1\]"),
    ("target not a number", {"success": False, "target": "high"}, r"field 'target'.*must be a number"),
    ("soft target on a success", {"success": True, "target": 0.4}, r"field 'target'.*successful.*1.0, got 0.4"),
    ("empty task", {"task": "   "}, r"'ep0'.*field 'task'.*non-empty string"),
    ("task not a string", {"task": None}, r"field 'task'.*non-empty string"),
    ("actions wrong length", {"actions": np.zeros((3, 2), np.float32)},
     r"field 'actions'.*3 steps but there are 6 observations \(expected 5\)"),
    ("actions nan", {"actions": np.full((5, 2), np.nan, np.float32)}, r"field 'actions'.*NaN or inf"),
    ("frame_skip zero", {"frame_skip": 0}, r"field 'frame_skip'.*positive integer"),
]


@pytest.mark.parametrize("name,fields,match", EPISODE_CASES, ids=[c[0] for c in EPISODE_CASES])
def test_bad_episode(name, fields, match):
    with pytest.raises(EpisodeError, match=match) as info:
        episode(**fields)
    assert "\n" not in str(info.value)


# ---------------------------------------------------------------------------------------------- everything else
@dataclasses.dataclass
class Case:
    """``arrange(tmp, good)`` prepares the inputs and returns ``(act, watched)``: ``act()`` must raise
    ``error`` matching ``match``; every directory in ``watched`` must be unchanged by it."""

    name: str
    arrange: Callable[[Path, dict[str, Path]], tuple[Callable[[], object], list[Path]]]
    error: type[BaseException]
    match: str


def _model(good) -> RewardModel:
    return RewardModel.from_pretrained(good["model"])


def _wrong_image_size(tmp, good):
    obs = observations()
    obs["cam"] = np.zeros((6, 24, 24, 3), np.uint8)
    ep = episode(observations=obs)
    return (lambda: _model(good).predict(ep)), []


def _unknown_camera(tmp, good):
    obs = observations()
    obs["front"] = obs.pop("cam")
    ep = episode(observations=obs)
    return (lambda: _model(good).predict(ep)), []


def _wrong_state_dim(tmp, good):
    ep = episode(observations=_obs_with(state=np.zeros((6, 5), np.float32)))
    return (lambda: _model(good).predict(ep)), []


def _train_mixed_sizes(tmp, good):
    from evta.training import TrainConfig, train

    obs = observations(seed=1)
    obs["cam"] = np.zeros((6, 24, 24, 3), np.uint8)
    eps = [episode(0), episode(1, observations=obs)]
    cfg = TrainConfig(epochs=1, text_encoder="hash", d_model=16, n_layers=1, progress_bar=False, obs_set="privileged")
    return (lambda: train(eps, cfg)), []


def _train_missing_camera(tmp, good):
    from evta.training import TrainConfig, train

    obs = observations(seed=1)
    obs["front"] = obs.pop("cam")
    eps = [episode(0), episode(1, observations=obs)]
    cfg = TrainConfig(epochs=1, text_encoder="hash", d_model=16, n_layers=1, progress_bar=False, obs_set="privileged")
    return (lambda: train(eps, cfg)), []


def _truncated_episode(tmp, good):
    store = copy_of(good["store"], tmp / "s")
    path = store / "episodes" / "000001.npz"
    path.write_bytes(path.read_bytes()[:200])
    return (lambda: open_store(store)[1]), [store]


def _garbage_episode_unverified(tmp, good):
    store = copy_of(good["store"], tmp / "s")
    (store / "episodes" / "000002.npz").write_bytes(b"not a zip file at all")
    return (lambda: EpisodeStore(store, create=False, verify=False)[2]), [store]


def _missing_episode(tmp, good):
    store = copy_of(good["store"], tmp / "s")
    (store / "episodes" / "000000.npz").unlink()
    return (lambda: open_store(store)[0]), [store]


def _corrupted_index(tmp, good):
    store = copy_of(good["store"], tmp / "s")
    lines = (store / "index.jsonl").read_text().splitlines(keepends=True)
    lines[1] = '{"id": 1, "file": "000001.npz", "sha2\n'
    (store / "index.jsonl").write_text("".join(lines))
    return (lambda: open_store(store)), [store]


def _index_line_without_fields(tmp, good):
    store = copy_of(good["store"], tmp / "s")
    with open(store / "index.jsonl", "a") as fh:
        fh.write('{"id": 3}\n')
    return (lambda: EpisodeStore(store)), [store]


def _foreign_files(tmp, good):
    foreign = tmp / "mydata"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("my own notes")
    return (lambda: EpisodeStore(foreign)), [foreign]


def _missing_marker(tmp, good):
    store = copy_of(good["store"], tmp / "s")
    (store / "evta-store.json").unlink()
    return (lambda: open_store(store)), [store]


def _wrong_format_version(tmp, good):
    store = copy_of(good["store"], tmp / "s")
    (store / "evta-store.json").write_text(json.dumps({"format": "evta-store", "version": 99}))
    return (lambda: open_store(store)), [store]


def _unreadable_marker(tmp, good):
    store = copy_of(good["store"], tmp / "s")
    (store / "evta-store.json").write_text("{not json")
    return (lambda: open_store(store)), [store]


def _train_on_corrupt_store(tmp, good):
    from evta.training import TrainConfig, train

    store = copy_of(good["store"], tmp / "s")
    path = store / "episodes" / "000002.npz"
    path.write_bytes(path.read_bytes()[:-10])
    cfg = TrainConfig(epochs=1, text_encoder="hash", d_model=16, n_layers=1, progress_bar=False, obs_set="privileged")
    return (lambda: train(open_store(store), cfg)), [store]


def _train_state_only_default_set(tmp, good):
    from evta.training import TrainConfig, train

    eps = [episode(0, observations={"state": observations()["state"]})]
    cfg = TrainConfig(epochs=1, text_encoder="hash", d_model=16, n_layers=1, progress_bar=False)
    return (lambda: train(eps, cfg)), []


def _train_store_without_proprio(tmp, good):
    from evta.training import TrainConfig, train

    cfg = TrainConfig(epochs=1, text_encoder="hash", d_model=16, n_layers=1, progress_bar=False)
    return (lambda: train(open_store(good["store"]), cfg)), [good["store"]]


def _wrong_protocol(tmp, good):
    return (lambda: RewardModel.from_pretrained(good["model"], expect={"window": 3})), [good["model"]]


def _wrong_observation_protocol(tmp, good):
    expect = {"obs_spec": {"cam": {"kind": "image", "shape": [64, 64, 3]}}}
    return (lambda: RewardModel.from_pretrained(good["model"], expect=expect)), [good["model"]]


def _truncated_safetensors(tmp, good):
    model = copy_of(good["model"], tmp / "m")
    data = (model / "model.safetensors").read_bytes()
    (model / "model.safetensors").write_bytes(data[: len(data) // 2])
    return (lambda: RewardModel.from_pretrained(model)), [model]


class _Trap:
    """Unpickling this creates a file: proof that a loader unpickled."""

    def __init__(self, path: Path):
        self.path = path

    def __reduce__(self):
        return (open, (str(self.path), "w"))


def _pickle_as_safetensors(tmp, good):
    model = copy_of(good["model"], tmp / "m")
    trap = tmp / "unpickled"
    (model / "model.safetensors").write_bytes(pickle.dumps({"weights": _Trap(trap)}))

    def act():
        try:
            RewardModel.from_pretrained(model)
        finally:
            assert not trap.exists(), "from_pretrained unpickled the file"
    return act, [model]


def _torch_save_as_safetensors(tmp, good):
    model = copy_of(good["model"], tmp / "m")
    torch.save(_model(good).state_dict(), model / "model.safetensors")
    return (lambda: RewardModel.from_pretrained(model)), [model]


def _missing_checkpoint(tmp, good):
    model = copy_of(good["model"], tmp / "m")
    (model / "model.safetensors").unlink()
    return (lambda: RewardModel.from_pretrained(model)), [model]


def _safetensors_without_header(tmp, good):
    from safetensors.torch import save

    model = copy_of(good["model"], tmp / "m")
    (model / "model.safetensors").write_bytes(save({"w": torch.zeros(2)}))
    return (lambda: RewardModel.from_pretrained(model)), [model]


def _rewrite_header(model: Path, edit: Callable[[dict], None], tensors: Callable[[dict], dict] | None = None):
    from safetensors import safe_open
    from safetensors.torch import save

    with safe_open(str(model / "model.safetensors"), framework="pt") as fh:
        header = json.loads(fh.metadata()["evta"])
        weights = {k: fh.get_tensor(k) for k in fh.keys()}  # noqa: SIM118 - safe_open is not iterable
    edit(header)
    weights = tensors(weights) if tensors else weights
    (model / "model.safetensors").write_bytes(save(weights, metadata={"evta": json.dumps(header)}))


def _checkpoint_version(tmp, good):
    model = copy_of(good["model"], tmp / "m")
    _rewrite_header(model, lambda h: h.update(version=7))
    return (lambda: RewardModel.from_pretrained(model)), [model]


def _weights_do_not_match_config(tmp, good):
    model = copy_of(good["model"], tmp / "m")
    _rewrite_header(model, lambda h: h["config"].update(d_model=32))
    return (lambda: RewardModel.from_pretrained(model)), [model]


def _unknown_config_field(tmp, good):
    model = copy_of(good["model"], tmp / "m")
    _rewrite_header(model, lambda h: h["config"].update(attention="flash"))
    return (lambda: RewardModel.from_pretrained(model)), [model]


def _missing_weight(tmp, good):
    model = copy_of(good["model"], tmp / "m")
    _rewrite_header(model, lambda h: None, lambda w: {k: v for k, v in w.items() if k != "reward_query"})
    return (lambda: RewardModel.from_pretrained(model)), [model]


CASES = [
    Case("image of the wrong size for a model", _wrong_image_size, ValueError,
         r"'ep0'.*observations\['cam'\].*shape \[24, 24, 3\] but the model was trained on \[16, 16, 3\]"),
    Case("unknown camera for a model", _unknown_camera, ValueError,
         r"'ep0'.*the model reads 'cam', which the episode lacks"),
    Case("state of the wrong size for a model", _wrong_state_dim, ValueError,
         r"observations\['state'\].*shape \[5\] but the model was trained on \[3\]"),
    Case("training episodes with mixed image sizes", _train_mixed_sizes, ValueError,
         r"'ep1'.*observations\['cam'\].*\[24, 24, 3\].*\[16, 16, 3\]"),
    Case("training episode without the model's camera", _train_missing_camera, ValueError,
         r"'ep1'.*'cam'.*lacks"),
    Case("truncated episode file", _truncated_episode, StoreError,
         r"000001\.npz \(episode 1\): checksum mismatch"),
    Case("unreadable episode file (verify off)", _garbage_episode_unverified, StoreError,
         r"000002\.npz \(episode 2\): not a readable evta episode file"),
    Case("missing episode file", _missing_episode, StoreError, r"000000\.npz \(episode 0\): missing or unreadable"),
    Case("corrupted index line", _corrupted_index, StoreError, r"index\.jsonl: line 2 is corrupted"),
    Case("index line without required fields", _index_line_without_fields, StoreError,
         r"index\.jsonl: line 4 is corrupted"),
    Case("foreign files in the directory", _foreign_files, StoreError,
         r"mydata: directory exists and holds files that are not an evta store"),
    Case("missing store marker", _missing_marker, StoreError, r"not an evta episode store \(no evta-store\.json\)"),
    Case("wrong store format version", _wrong_format_version, StoreError,
         r"evta-store\.json: unsupported store format.*'version': 99"),
    Case("unreadable store marker", _unreadable_marker, StoreError, r"evta-store\.json: unreadable store marker"),
    Case("training on a store with a corrupt episode", _train_on_corrupt_store, StoreError,
         r"000002\.npz \(episode 2\): checksum mismatch"),
    Case("training state-only episodes with the default observation set", _train_state_only_default_set,
         ValueError, r"'ep0'.*obs_set 'cameras\+proprio' cannot be read.*\[state \(vector \[3\]\)\].*"
                     r"obs_set='privileged'.*'proprio' vector"),
    Case("training on a store without proprio with the default observation set", _train_store_without_proprio,
         ValueError, r"000000\.npz \(episode 0\).*'proprio'.*has \[cam .*state .*obs_set='cameras'.*"
                     r"obs_set='privileged'"),
    Case("wrong protocol (window)", _wrong_protocol, CheckpointError,
         r"protocol mismatch on 'window'.*trained with 5, but 3 was asked for"),
    Case("wrong protocol (observations)", _wrong_observation_protocol, CheckpointError,
         r"protocol mismatch on 'obs_spec'"),
    Case("truncated safetensors", _truncated_safetensors, CheckpointError,
         r"model\.safetensors: not a readable safetensors file"),
    Case("pickle named model.safetensors", _pickle_as_safetensors, CheckpointError,
         r"model\.safetensors: not a readable safetensors file"),
    Case("torch.save file named model.safetensors", _torch_save_as_safetensors, CheckpointError,
         r"model\.safetensors: not a readable safetensors file"),
    Case("missing checkpoint file", _missing_checkpoint, CheckpointError,
         r"model\.safetensors: no such checkpoint file"),
    Case("safetensors without an evta header", _safetensors_without_header, CheckpointError,
         r"without an evta header"),
    Case("checkpoint format version", _checkpoint_version, CheckpointError,
         r"checkpoint format 'evta-reward-model' v7 is not evta-reward-model v1"),
    Case("weights that do not match the config", _weights_do_not_match_config, CheckpointError,
         r"model\.safetensors.*do not match"),
    Case("unknown config field", _unknown_config_field, CheckpointError, r"model\.safetensors.*'attention'"),
    Case("missing weight", _missing_weight, CheckpointError, r"do not match the config.*reward_query"),
]


@pytest.mark.parametrize("case", CASES, ids=[c.name for c in CASES])
def test_bad_input(case, good, tmp_path):
    act, watched = case.arrange(tmp_path, good)
    before = {p: tree_hash(p) for p in watched}
    with pytest.raises(case.error, match=case.match) as info:
        act()
    assert "\n" not in str(info.value), f"a multi-line error: {info.value}"
    for path, digest in before.items():
        assert tree_hash(path) == digest, f"{path} was modified by a failed {case.name!r}"


# ---------------------------------------------------------------------------------------------- CLI
def _cli(argv: list[str], capsys) -> tuple[int, str]:
    try:
        rc = main(argv)
    except SystemExit as exc:  # argparse errors; the real entry point exits the same way
        rc = exc.code
    return int(rc), capsys.readouterr().err.strip()


CLI_CASES: list[tuple[str, Callable[[Path, dict[str, Path]], list[str]], str]] = [
    ("train on a missing store", lambda t, g: ["train", "--store", "/nonexistent/store", "--out", str(t / "o")],
     r"evta train: error: /nonexistent/store: not an evta episode store"),
    ("train on a directory that is not a store",
     lambda t, g: ["train", "--store", str(g["model"]), "--out", str(t / "o")],
     r"evta train: error: .*model: not an evta episode store"),
    ("train with an unknown method",
     lambda t, g: ["train", "--store", str(g["store"]), "--out", str(t / "o"), "--method", "bogus"],
     r"argument --method: invalid choice: 'bogus'"),
    ("train with an unknown observation set",
     lambda t, g: ["train", "--store", str(g["store"]), "--out", str(t / "o"), "--obs-set", "state"],
     r"argument --obs-set: invalid choice: 'state'"),
    ("train with a non-integer batch size",
     lambda t, g: ["train", "--store", str(g["store"]), "--out", str(t / "o"), "--batch-size", "many"],
     r"argument --batch-size: invalid int value: 'many'"),
    ("train with negative epochs",
     lambda t, g: ["train", "--store", str(g["store"]), "--out", str(t / "o"), "--epochs", "-1"],
     r"evta train: error: TrainConfig.epochs must be >= 0, got -1"),
    ("train from a missing init model",
     lambda t, g: ["train", "--store", str(g["store"]), "--out", str(t / "o"), "--init", str(t / "nomodel")],
     r"evta train: error: .*nomodel/model\.safetensors: no such checkpoint file"),
    ("train from an init model with another protocol",
     lambda t, g: ["train", "--store", str(g["store"]), "--out", str(t / "o"), "--init", str(g["model"]),
                   "--window", "3"],
     r"evta train: error: .*protocol mismatch on 'window'"),
    ("train without --store", lambda t, g: ["train", "--out", str(t / "o")],
     r"the following arguments are required: --store"),
    ("score a directory that is not a store",
     lambda t, g: ["score", "--store", str(g["model"]), "--model", str(g["model"]), "--out", str(t / "o")],
     r"evta score: error: "),
    ("relabel a store that does not exist",
     lambda t, g: ["relabel", "--model", str(g["model"]), "--store", str(t / "nostore"), "--out", str(t / "r.jsonl")],
     r"evta relabel: error: .*nostore"),
    ("relabel with a missing model",
     lambda t, g: ["relabel", "--model", str(t / "nomodel"), "--store", str(g["store"]), "--out", str(t / "r.jsonl")],
     r"evta relabel: error: .*nomodel"),
    ("eval with a missing model",
     lambda t, g: ["eval", "--model", str(t / "nomodel"), "--demos", str(g["store"]), "--rollouts",
                   str(g["store"]), "--out", str(t / "e")],
     r"evta eval: error: .*nomodel"),
    ("unknown command", lambda t, g: ["frobnicate"], r"invalid choice: 'frobnicate'"),
]


@pytest.mark.parametrize("name,argv,match", CLI_CASES, ids=[c[0] for c in CLI_CASES])
def test_bad_cli(name, argv, match, good, tmp_path, capsys):
    before = {p: tree_hash(p) for p in good.values()}
    rc, err = _cli(argv(tmp_path, good), capsys)
    assert rc != 0, f"exit status 0 for {name!r}"
    assert "Traceback" not in err
    lines = err.splitlines()
    assert lines and __import__("re").search(match, lines[-1]), f"last line {lines[-1:]} does not match {match!r}"
    if rc == 1:  # errors raised by evta itself: exactly one line (argparse's own errors add a usage line)
        assert len(lines) == 1, f"more than one line: {lines}"
    for path, digest in before.items():
        assert tree_hash(path) == digest, f"{path} was modified by a failed {name!r}"
    assert not (tmp_path / "o" / "model").exists()


def test_cli_entry_point_prints_one_line_without_traceback(good, tmp_path):
    """The real console entry point (a fresh process), not only main()."""
    proc = subprocess.run([sys.executable, "-m", "evta.cli", "relabel", "--model", str(good["model"]),
                           "--store", str(tmp_path / "nostore"), "--out", str(tmp_path / "r.jsonl")],
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode != 0
    assert "Traceback" not in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1, proc.stderr


# ---------------------------------------------------------------------------------------------- no unpickling
UNPICKLING_MODULES = {"pickle", "cPickle", "_pickle", "dill", "cloudpickle", "joblib", "shelve", "marshal"}


def _only_error_classes(tree: ast.AST, name: str) -> bool:
    """Whether module ``name`` is used for nothing but its exception classes (``pickle.UnpicklingError``)."""
    uses = [n for n in ast.walk(tree) if isinstance(n, ast.Name) and n.id == name]
    attrs = [n.attr for n in ast.walk(tree) if isinstance(n, ast.Attribute) and isinstance(n.value, ast.Name)
             and n.value.id == name]
    return len(uses) == len(attrs) and all(a.endswith("Error") for a in attrs)


def _unpickling_calls(tree: ast.AST) -> list[tuple[int, str]]:
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, f"import {a.name}") for a in node.names if a.name.split(".")[0] in UNPICKLING_MODULES
                      and not _only_error_classes(tree, a.asname or a.name)]
        elif isinstance(node, ast.ImportFrom) and (node.module or "").split(".")[0] in UNPICKLING_MODULES:
            found.append((node.lineno, f"from {node.module} import ..."))
        elif isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute):
            owner = ast.unparse(node.func.value)
            name = f"{owner}.{node.func.attr}"
            kwargs = {k.arg: k.value for k in node.keywords}
            if node.func.attr == "load" and owner in ("torch", "np", "numpy"):
                allow = kwargs.get("allow_pickle")
                safe = owner != "torch" and isinstance(allow, ast.Constant) and allow.value is False
                restricted = kwargs.get("weights_only")  # torch's restricted unpickler: tensors and plain values
                safe = safe or (owner == "torch" and isinstance(restricted, ast.Constant) and restricted.value is True)
                if not safe:
                    found.append((node.lineno, f"{name}(...) without allow_pickle=False"))
            elif node.func.attr in ("read_pickle", "load_pickle") or name == "torch.serialization.load":
                found.append((node.lineno, name))
            elif "allow_pickle" in kwargs and not (isinstance(kwargs["allow_pickle"], ast.Constant)
                                                   and kwargs["allow_pickle"].value is False):
                found.append((node.lineno, f"{name}(allow_pickle=...)"))
    return found


def test_no_code_path_unpickles():
    offenders = []
    for path in sorted(SRC.rglob("*.py")):
        for line, what in _unpickling_calls(ast.parse(path.read_text(), str(path))):
            offenders.append(f"{path.relative_to(SRC.parent)}:{line}: {what}")
    assert not offenders, "code that can unpickle files:\n" + "\n".join(offenders)


def test_the_unpickling_scan_finds_what_it_looks_for():
    sample = ast.parse("import pickle\nimport numpy as np\nnp.load(f)\nnp.load(f, allow_pickle=True)\n"
                       "torch.load(p)\nnp.load(f, allow_pickle=False)\ntorch.load(p, weights_only=False)\n"
                       "torch.load(p, weights_only=True)\npickle.loads(b)\n")
    assert [line for line, _ in _unpickling_calls(sample)] == [1, 3, 4, 5, 7]
    errors_only = ast.parse("import pickle\ntry:\n    pass\nexcept pickle.UnpicklingError:\n    pass\n")
    assert _unpickling_calls(errors_only) == []


def test_hf_model_loads_refuse_pickled_weights():
    offenders = []
    for path in sorted(SRC.rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text(), str(path))):
            if not (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                    and node.func.attr == "from_pretrained"):
                continue
            owner = ast.unparse(node.func.value)
            if not (owner.startswith("Auto") and owner.endswith("Model") or "For" in owner):
                continue  # tokenizers / processors / evta's own classes read no weights through torch.load
            kwargs = {k.arg: k.value for k in node.keywords}
            safe = kwargs.get("use_safetensors")
            if not (isinstance(safe, ast.Constant) and safe.value is True):
                offenders.append(f"{path.relative_to(SRC.parent)}:{node.lineno}: {owner}.from_pretrained")
    assert not offenders, offenders
