"""The declared observation schema: declared once where data enters, kept by the store, read by the model,
the encoders and the exporters; stores written before it load with the kinds inferred as before. Image
encoders are registered by name, and a new one (``toy_encoder.py``) or a new kind of key (depth) needs no
change anywhere else."""

from __future__ import annotations

import hashlib
import io
import json

import numpy as np
import pytest

torch = pytest.importorskip("torch")

from evta import Episode, EpisodeStore  # noqa: E402
from evta.data.episode import EpisodeError  # noqa: E402
from evta.data.schema import Feature, ObservationSchema, SchemaError, infer_feature  # noqa: E402
from evta.data.store import StoreError  # noqa: E402
from evta.models.base import SuccessModel  # noqa: E402
from evta.models.encoders import encoder_names, make_encoder  # noqa: E402
from evta.models.reward_model import ModelConfig, RewardModel  # noqa: E402

H = 16


def rgb_episode(seed: int, frames: int = 10) -> Episode:
    rng = np.random.default_rng(seed)
    proprio = rng.standard_normal((frames, 4)).astype(np.float32)
    return Episode(task="push the puck", success=bool(seed % 2), name=f"rgb{seed}",
                   observations={"corner": rng.integers(0, 256, (frames, H, H, 3), dtype=np.uint8),
                                 "proprio": proprio})


DEPTH_SCHEMA = ObservationSchema({"corner": Feature.image(H, H), "depth": Feature.depth(H, H, scale=2.0),
                                  "proprio": Feature.vector(4)})


def depth_episode(seed: int, frames: int = 10) -> Episode:
    """An RGB camera, a one-channel float depth image in metres (0-2 m) and ``proprio``, declared."""
    rng = np.random.default_rng(seed)
    depth = rng.uniform(0.0, 2.0, (frames, H, H, 1)).astype(np.float32)
    return Episode(task="push the puck", success=bool(seed % 2), name=f"depth{seed}", schema=DEPTH_SCHEMA,
                   observations={"corner": rng.integers(0, 256, (frames, H, H, 3), dtype=np.uint8), "depth": depth,
                                 "proprio": rng.standard_normal((frames, 4)).astype(np.float32)})


def tiny_cfg(**over):
    from evta.training import TrainConfig

    settings = dict(epochs=1, batch_size=4, chunk=2, text_encoder="hash", d_model=16, n_layers=1,
                    progress_bar=False, anchor_every=0, threads=1)
    settings.update(over)
    return TrainConfig(**settings)


# ---------------------------------------------------------------------------------------------- the schema
def test_features_declare_kind_dtype_and_scale_with_compact_specs():
    image, depth, vector = Feature.image(8, 6), Feature.depth(8, 6, "uint16"), Feature.vector(4)
    assert (image.dtype, image.scale, image.channels) == ("uint8", 255.0, 3)
    assert (depth.dtype, depth.scale, depth.channels) == ("uint16", 65535.0, 1)
    assert (vector.dtype, vector.scale) == ("float32", None)
    # the compact spec is what stores and checkpoints held before schemas: defaults are left out
    assert image.spec() == {"kind": "image", "shape": [8, 6, 3]}
    assert vector.spec() == {"kind": "vector", "shape": [4]}
    assert depth.spec() == {"kind": "depth", "shape": [8, 6, 1], "dtype": "uint16"}
    assert Feature.depth(8, 6, scale=5.0).spec() == {"kind": "depth", "shape": [8, 6, 1], "scale": 5.0}
    for feature in (image, depth, vector, Feature.depth(8, 6, scale=5.0)):
        assert Feature.from_dict(feature.spec()) == feature == Feature.from_dict(feature.to_dict())


@pytest.mark.parametrize("make, message", [
    (lambda: Feature("pointcloud", (3,)), "kind must be one of"),
    (lambda: Feature("depth", (8, 8, 3)), "one channel"),
    (lambda: Feature("image", (8, 8, 3), "float32"), "uint8"),
    (lambda: Feature("depth", (8, 8, 1), "int8"), "float32 or float16 or uint16"),
    (lambda: Feature("vector", (4,), scale=2.0), "no pixel scale"),
    (lambda: Feature("depth", (8, 8, 1), scale=0.0), "positive"),
])
def test_invalid_declarations_are_refused(make, message):
    with pytest.raises(SchemaError, match=message):
        make()


def test_undeclared_arrays_are_inferred_by_rank_as_before():
    assert infer_feature(np.zeros((2, 4, 5, 3), np.uint8)) == Feature.image(4, 5)
    assert infer_feature(np.zeros((2, 7), np.float32)) == Feature.vector(7)
    assert infer_feature(np.zeros((2, 7, 1), np.float32)) is None
    episode = rgb_episode(0)
    assert episode.schema == ObservationSchema({"corner": Feature.image(H, H), "proprio": Feature.vector(4)})
    # without a declaration a one-channel image is refused exactly as before
    with pytest.raises(EpisodeError, match=r"episode 'd': field \"observations\['depth'\]\": images must be "
                                           r"\[T\+1, H, W, 3\]"):
        Episode(task="t", success=True, name="d", observations={"depth": np.zeros((3, 4, 4, 1), np.uint8)})


def test_a_declared_key_is_validated_against_its_declaration():
    good = depth_episode(0)
    assert good.spec()["depth"] == {"kind": "depth", "shape": [H, H, 1], "scale": 2.0}
    assert good.pixel_keys == ["corner", "depth"] and good.image_keys == ["corner"]
    wrong_dtype = dict(good.observations, depth=good.observations["depth"].astype(np.float16))
    with pytest.raises(EpisodeError, match=r"episode 'd': field \"observations\['depth'\]\": declared a float32 "
                                           r"depth image, got float16"):
        Episode(task="t", success=True, name="d", observations=wrong_dtype, schema=DEPTH_SCHEMA)
    nan = good.observations["depth"].copy()
    nan[3, 0, 0, 0] = np.nan
    with pytest.raises(EpisodeError, match=r"observations\['depth'\].*NaN or inf \(first at frame 3\)"):
        Episode(task="t", success=True, observations=dict(good.observations, depth=nan), schema=DEPTH_SCHEMA)
    wrong_size = dict(good.observations, depth=np.zeros((10, H, 8, 1), np.float32))
    with pytest.raises(EpisodeError, match=r"declared per-frame shape \[16, 16, 1\], got \[16, 8, 1\]"):
        Episode(task="t", success=True, observations=wrong_size, schema=DEPTH_SCHEMA)


# ---------------------------------------------------------------------------------------------- the store
def test_the_store_records_the_schema_and_gives_it_back(tmp_path):
    store = EpisodeStore(tmp_path / "s")
    store.append(depth_episode(0))
    assert store.records[0]["schema"] == DEPTH_SCHEMA.to_dict()
    assert store.records[0]["spec"]["depth"] == {"kind": "depth", "shape": [H, H, 1], "scale": 2.0}
    assert store.schema(0) == DEPTH_SCHEMA
    reopened = EpisodeStore(tmp_path / "s", create=False)
    assert reopened[0].schema == DEPTH_SCHEMA
    assert reopened.read(0, keys=["depth"]).schema == DEPTH_SCHEMA.restrict(["depth"])


def _strip_schema(store_dir):
    """Rewrite a store as evta wrote it before schemas: no ``schema`` in the index or the episode headers."""
    lines = []
    for line in (store_dir / "index.jsonl").read_text().splitlines():
        record = json.loads(line)
        path = store_dir / "episodes" / record["file"]
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
        header = json.loads(arrays["header"].tobytes().decode())
        header.pop("schema")
        arrays["header"] = np.frombuffer(json.dumps(header).encode(), dtype=np.uint8)
        buf = io.BytesIO()
        np.savez_compressed(buf, **arrays)
        path.write_bytes(buf.getvalue())
        record.pop("schema")
        record["sha256"] = hashlib.sha256(buf.getvalue()).hexdigest()
        lines.append(json.dumps(record) + "\n")
    (store_dir / "index.jsonl").write_text("".join(lines))


def test_a_store_written_before_schemas_loads_and_trains_as_before(tmp_path):
    from evta.training import train

    new, old = EpisodeStore(tmp_path / "new"), EpisodeStore(tmp_path / "old")
    for i in range(4):
        new.append(rgb_episode(i))
        old.append(rgb_episode(i))
    _strip_schema(tmp_path / "old")
    old = EpisodeStore(tmp_path / "old", create=False)
    assert "schema" not in old.records[0] and old.schema(0) == new.schema(0)
    assert old[2].schema == new[2].schema and old[2].spec() == new[2].spec()
    torch.manual_seed(0)
    from_new = train(new, tiny_cfg())
    torch.manual_seed(0)
    from_old = train(old, tiny_cfg())
    for (name, a), b in zip(from_new.state_dict().items(), from_old.state_dict().values()):
        assert torch.equal(a, b), name


def test_bad_stored_input_names_the_file_the_episode_and_the_key(tmp_path):
    store = EpisodeStore(tmp_path / "s")
    store.append(depth_episode(0))
    path = tmp_path / "s" / "episodes" / store.records[0]["file"]
    with np.load(path, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    arrays["obs/depth"] = (arrays["obs/depth"] * 1000).astype(np.uint16)  # millimetres, the header says float32
    buf = io.BytesIO()
    np.savez_compressed(buf, **arrays)
    path.write_bytes(buf.getvalue())
    reader = EpisodeStore(tmp_path / "s", create=False, verify=False)
    with pytest.raises(StoreError) as err:
        reader[0]
    message = str(err.value)
    assert str(path) in message and "(episode 0)" in message and "observations['depth']" in message
    assert "declared a float32 depth image, got uint16" in message


# ---------------------------------------------------------------------------------------------- encoders
def test_conv_is_registered_and_reads_channels_and_scale_from_the_feature():
    assert "conv" in encoder_names()
    cfg = ModelConfig(obs_spec={"depth": Feature.depth(H, H, "uint16").spec()}, obs_set="cameras",
                      text_encoder="hash", d_model=16, conv_channels=(8, 8))
    encoder = make_encoder("conv", Feature.depth(H, H, "uint16"), cfg)
    assert encoder.conv[0].in_channels == 1 and encoder.scale == 65535.0
    assert encoder(torch.full((3, H, H, 1), 1000.0)).shape == (3, 16)
    with pytest.raises(ValueError, match="unknown image encoder 'nope'.*register_encoder"):
        ModelConfig(obs_spec={"corner": Feature.image(H, H).spec()}, obs_set="cameras", image_encoder="nope")


def test_a_toy_encoder_in_one_file_trains_through_the_public_api(tmp_path):
    import toy_encoder  # noqa: F401  (its one registration line makes "toy-mean" available)
    from evta.training import train

    store = EpisodeStore(tmp_path / "s")
    for i in range(4):
        store.append(rgb_episode(i))
    spec = {k: v for k, v in store.records[0]["spec"].items()}
    torch.manual_seed(0)
    model = RewardModel(ModelConfig(obs_spec=spec, obs_set="cameras+proprio", text_encoder="hash", d_model=16,
                                    n_layers=1, image_encoder="toy-mean"))
    assert type(model.conv).__name__ == "MeanColourEncoder"
    before = model.conv.proj.weight.detach().clone()
    trained = train(store, tiny_cfg(out_dir=str(tmp_path / "run")), model=model)
    assert not torch.equal(trained.conv.proj.weight, before)  # the toy encoder was trained
    loaded = RewardModel.from_pretrained(tmp_path / "run" / "model")
    assert loaded.config.image_encoder == "toy-mean"
    np.testing.assert_array_equal(loaded.predict(store[1]), trained.eval().predict(store[1]))


def test_a_depth_key_needs_nothing_outside_collection_and_the_encoder(tmp_path):
    """Episodes with a declared depth image go into a store; a model builds from it (an RGB and a
    one-channel encoder), trains, scores and round-trips, with no other change."""
    from evta.training import train

    store = EpisodeStore(tmp_path / "s")
    for i in range(4):
        store.append(depth_episode(i))
    torch.manual_seed(0)
    model = train(store, tiny_cfg(out_dir=str(tmp_path / "run")))
    assert model.observation_keys == ["corner", "depth", "proprio"]
    assert model.config.obs_spec["depth"] == {"kind": "depth", "shape": [H, H, 1], "scale": 2.0}
    assert [enc.conv[0].in_channels for enc in model.image_encoders] == [3, 1]
    assert model.encoder_groups == [["corner"], ["depth"]]
    p = model.eval().predict(store[0])
    assert p.shape == (10,) and np.isfinite(p).all() and ((p > 0) & (p < 1)).all()
    loaded = RewardModel.from_pretrained(tmp_path / "run" / "model")
    np.testing.assert_array_equal(loaded.predict(store[0]), p)
    # an episode whose depth is declared differently is refused by name
    other = Episode(task="push the puck", success=True, name="mm",
                    schema=DEPTH_SCHEMA | {"depth": Feature.depth(H, H, "uint16")},
                    observations=dict(store[0].observations,
                                      depth=(store[0].observations["depth"] * 1000).astype(np.uint16)))
    with pytest.raises(ValueError, match=r"episode 'mm': field 'observations\['depth'\]': declared .*uint16"):
        loaded.predict(other)


def test_the_server_validates_requests_by_the_declared_dtype():
    from evta.serve.server import RequestError, Scorer, ServeConfig

    torch.manual_seed(0)
    model = RewardModel.for_episodes([depth_episode(0)], obs_set="cameras", text_encoder="hash", d_model=16,
                                     n_layers=1)
    scorer = Scorer(model, ServeConfig())
    assert scorer.spec["depth"]["kind"] == "depth"
    entry = {"dtype": "uint8", "shape": [2, H, H, 1], "data": ""}
    with pytest.raises(RequestError, match="the model reads depths as float32"):
        scorer._array("depth", entry, scorer.spec["depth"])


# ---------------------------------------------------------------------------------------------- the base class
def test_make_target_shares_frozen_parameters_and_copies_trainable_ones():
    torch.manual_seed(0)
    model = RewardModel.for_episodes([rgb_episode(0)], text_encoder="hash", d_model=16, n_layers=1)
    model.conv.requires_grad_(False)  # e.g. a frozen pretrained encoder
    target = model.make_target()
    for p, p_t in zip(model.conv.parameters(), target.conv.parameters()):
        assert p_t is p
    for p, p_t in zip(model.head.parameters(), target.head.parameters()):
        assert p_t is not p and torch.equal(p_t, p) and not p_t.requires_grad and p.requires_grad
    frozen = [p.detach().clone() for p in model.conv.parameters()]
    with torch.no_grad():
        for p in model.head.parameters():
            p.add_(1.0)
    model.ema_update(target, 0.1)
    assert all(torch.equal(p, f) for p, f in zip(model.conv.parameters(), frozen))  # untouched by the EMA
    assert not torch.equal(next(target.head.parameters()), next(model.head.parameters()))


def test_optional_capabilities_have_declared_defaults():
    torch.manual_seed(0)
    model = RewardModel.for_episodes([rgb_episode(0)], text_encoder="hash", d_model=16, n_layers=1)
    for cls in (SuccessModel, RewardModel):
        assert cls.frame_features_shared_with_target is False and cls.all_trainable_weights_used is False
        assert cls.prepare_frames is None and cls.enable_gradient_checkpointing is None
        assert cls.training_log is None
    assert SuccessModel.vector_keys == () and model.vector_keys == ["proprio"]
    assert model.obs_set == "cameras+proprio"
    assert model.observation_schema() == rgb_episode(0).schema
    state = model.checkpoint_state()
    assert state.keys() == model.state_dict().keys()
    other = RewardModel(model.config)
    other.load_checkpoint_state(state)
    assert all(torch.equal(a, b) for a, b in zip(other.state_dict().values(), state.values()))


# ---------------------------------------------------------------------------------------------- entry and exit
def test_collection_declares_what_metaworld_renders():
    from evta.data.collect import collection_schema

    schema, cameras, size = collection_schema(None, None, None)
    assert (cameras, size) == (("corner", "gripperPOV"), 64)
    assert schema.spec() == {"corner": {"kind": "image", "shape": [64, 64, 3]},
                             "gripperPOV": {"kind": "image", "shape": [64, 64, 3]},
                             "proprio": {"kind": "vector", "shape": [4]}, "state": {"kind": "vector", "shape": [39]}}


def test_the_hdf5_layout_keeps_a_depth_declaration(tmp_path):
    pytest.importorskip("h5py")
    from evta.data.io.hdf5 import read_paper_hdf5, write_paper_hdf5

    episode = depth_episode(1)
    write_paper_hdf5([episode], tmp_path / "d.hdf5", key_map={"corner": "main"}, allow_incompatible=True)
    (back,) = list(read_paper_hdf5(tmp_path / "d.hdf5"))
    assert back.schema == episode.schema
    for key, value in episode.observations.items():
        np.testing.assert_array_equal(back.observations[key], value)


def test_the_lerobot_exporter_refuses_depth_by_name(tmp_path):
    pytest.importorskip("pyarrow")
    from evta.data.io.lerobot_export import ExportError, write_lerobot

    with pytest.raises(ExportError, match=r"field 'observations\['depth'\]': a depth image"):
        write_lerobot([depth_episode(0)], tmp_path / "ds", images="parquet")
    assert not (tmp_path / "ds").exists()
