"""Soft failure targets on small synthetic episodes built directly with numpy."""

import hashlib
import json
import math

import numpy as np
import pytest

from evta import Episode, EpisodeStore, open_store
from evta.cli import main as cli_main
from evta.training.augment import PixelEncoder, _block_mean, augment_store, get_encoder, soft_targets

pytest.importorskip("sklearn")


def _episode(centre, success, task="reach", frames=6, seed=0, camera=True, env_name=None):
    """An episode whose hand position (the robot's own state, ``proprio``) hovers around ``centre``; the
    camera shows a brightness that follows it."""
    rng = np.random.default_rng(seed)
    state = (np.asarray(centre, np.float32) + 0.01 * rng.standard_normal((frames, 2))).astype(np.float32)
    obs = {"proprio": state}
    if camera:
        level = np.clip(128 + 60 * state[:, :1], 0, 255).astype(np.uint8)
        obs["corner"] = np.broadcast_to(level[:, :, None, None], (frames, 16, 16, 3)).copy()
    meta = {"env_name": env_name} if env_name else {}
    return Episode(task=task, observations=obs, success=success, meta=meta, name=f"{task}-{seed}")


def _store_digest(path):
    return {p.name: hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(path.rglob("*")) if p.is_file()}


def test_sigmoid_mapping_and_ordering():
    # successes around (1, 1); failures near, midway and far
    emb = np.array([[1.0, 1.0], [1.02, 0.98], [0.98, 1.01], [0.9, 0.9], [0.0, 0.0], [-1.0, -1.0]])
    tasks = ["t"] * 6
    succ = [True, True, True, False, False, False]
    z, details, summary = soft_targets(emb, tasks, succ)
    assert z[:3].tolist() == [1.0, 1.0, 1.0]
    # normalised distances: nearest failure 0, farthest 1 -> z = 0.6*sigmoid(+-5)
    assert details[3]["normalised_distance"] == pytest.approx(0.0)
    assert details[5]["normalised_distance"] == pytest.approx(1.0)
    assert z[3] == pytest.approx(0.6 / (1 + math.exp(-5)))
    assert z[5] == pytest.approx(0.6 / (1 + math.exp(5)))
    assert z[3] > z[4] > z[5]
    centre = emb[:3].mean(axis=0)
    assert details[4]["distance"] == pytest.approx(float(np.linalg.norm(emb[4] - centre)))
    # standardising one tight group spreads it to unit variance, so eps 0.5 sees only noise and the
    # centre is the mean of all successes (as released)
    assert summary["t"]["clusters"] == 0
    assert details[0]["distance"] is None and details[0]["target"] == 1.0


def test_every_constant_is_an_option():
    emb = np.array([[1.0, 1.0], [1.01, 1.0], [0.5, 0.5], [0.0, 0.0], [-1.0, -1.0]])
    succ = [True, True, False, False, False]
    z, details, _ = soft_targets(emb, ["t"] * 5, succ, scale=0.8, temperature=2.0, center=0.3)
    d = details[3]["normalised_distance"]
    assert z[3] == pytest.approx(0.8 / (1 + math.exp(-2.0 * (0.3 - d))))
    with pytest.raises(ValueError, match="scale"):
        soft_targets(emb, ["t"] * 5, succ, scale=1.5)
    with pytest.raises(ValueError, match="eps"):
        soft_targets(emb, ["t"] * 5, succ, eps=0)


def test_two_success_clusters_use_the_nearest_centre():
    # two tight groups of successes; the global mean (0, 0) would be far from both
    emb = np.array([[1, 1], [1.01, 1], [1, 1.01], [-1, -1], [-1.01, -1], [-1, -1.01],
                    [-0.95, -0.95], [0.0, 0.0], [0.3, -0.2]], dtype=float)
    succ = [True] * 6 + [False] * 3
    z, details, summary = soft_targets(emb, ["t"] * 9, succ)
    assert summary["t"]["clusters"] == 2
    assert details[6]["distance"] == pytest.approx(np.linalg.norm(emb[6] - emb[3:6].mean(axis=0)))
    assert z[6] == max(z[6:])  # next to a cluster, although far from the global mean


def test_noise_only_successes_fall_back_to_global_mean():
    emb = np.array([[0.0, 0.0], [5.0, 5.0], [1.0, 1.0], [9.0, 9.0]])
    z, details, summary = soft_targets(emb, ["t"] * 4, [True, True, False, False], min_samples=3)
    assert summary["t"]["clusters"] == 0
    assert details[2]["distance"] == pytest.approx(np.linalg.norm(emb[2] - [2.5, 2.5]))


def test_edge_cases_per_task():
    emb = np.array([[0.0], [1.0], [0.2], [3.0], [4.0], [7.0]])
    tasks = ["one-failure", "one-failure", "one-failure", "no-success", "no-success", "no-failure"]
    succ = [True, True, False, False, False, True]
    z, details, summary = soft_targets(emb, tasks, succ)
    # a single failure: min-max undefined -> normalised 0.5 -> z = 0.6 * sigmoid(0) = 0.3
    assert details[2]["normalised_distance"] == 0.5 and z[2] == pytest.approx(0.3)
    assert "one failure" in summary["one-failure"]["note"]
    # no successes: hard 0.0, no distance
    assert z[3] == 0.0 and z[4] == 0.0 and details[3]["distance"] is None
    assert "no successes" in summary["no-success"]["note"]
    assert z[5] == 1.0 and "no failures" in summary["no-failure"]["note"]


def test_pixel_encoder_thumbnail_and_state():
    frames = np.zeros((2, 16, 16, 3), np.uint8)
    frames[:, :8] = 255  # top half white
    ep = Episode(task="t", observations={"cam": frames, "state": np.ones((2, 3), np.float32)}, success=True)
    vec = PixelEncoder(size=2)(ep)
    np.testing.assert_allclose(vec, [1.0, 1.0, 0.0, 0.0, 1.0, 1.0, 1.0], atol=1e-6)
    assert get_encoder("pixels").name == "pixels:8" and len(get_encoder("pixels")(ep)) == 64 + 3
    assert len(get_encoder("state")(ep)) == 3
    # images smaller than the thumbnail: nearest pixel, no crash
    assert _block_mean(np.ones((1, 3, 5)), 8).shape == (1, 8, 8)
    with pytest.raises(ValueError, match="unknown encoder"):
        get_encoder("nope")
    state_only = Episode(task="t", observations={"state": np.ones((2, 3), np.float32)}, success=True, name="e7")
    with pytest.raises(ValueError, match="'e7'.*no camera images"):
        PixelEncoder(size=4, vectors=False)(state_only)


def _make_store(path):
    store = EpisodeStore(path)
    for i in range(3):
        store.append(_episode([1.0, 1.0], True, seed=i, env_name="reach-v3"), source="test", seed=i)
    store.append(_episode([0.95, 0.95], False, seed=10, env_name="reach-v3"), seed=10)
    store.append(_episode([0.0, 0.0], False, seed=11, env_name="reach-v3"), seed=11)
    store.append(_episode([-1.0, -1.0], False, seed=12, env_name="reach-v3"), seed=12)
    store.append(_episode([0.0, 0.0], False, task="push", seed=13), seed=13)  # no successes for push
    return store


def test_augment_store_writes_new_store_and_report(tmp_path):
    src = _make_store(tmp_path / "src")
    before = _store_digest(tmp_path / "src")
    report = augment_store(tmp_path / "src", tmp_path / "dst")
    assert _store_digest(tmp_path / "src") == before  # the source is never modified
    out = open_store(tmp_path / "dst")
    assert len(out) == len(src)
    targets = [r["target"] for r in out.records]
    assert targets[:3] == [1.0, 1.0, 1.0]
    assert targets[3] > targets[4] > targets[5] > 0.0
    assert targets[6] == 0.0  # push has no successes
    assert out[3].target == pytest.approx(targets[3]) and out[3].success is False
    assert out[0].meta["env_name"] == "reach-v3"
    assert [r["provenance"]["seed"] for r in out.records] == [0, 1, 2, 10, 11, 12, 13]

    saved = json.loads((tmp_path / "dst" / "augment-report.json").read_text())
    assert saved["options"] == {"encoder": "pixels:8", "obs_set": "cameras+proprio", "distance": "mean", "eps": 0.5, "min_samples": 2,
                                "scale": 0.6, "temperature": 10.0, "center": 0.5}
    rows = saved["assignments"]
    assert [r["id"] for r in rows] == list(range(7))
    assert rows[3]["task"] == "reach-v3" and rows[3]["normalised_distance"] == pytest.approx(0.0)
    assert rows[5]["normalised_distance"] == pytest.approx(1.0)
    assert rows[4]["clusters"] == saved["tasks"]["reach-v3"]["clusters"]
    assert [r["target"] for r in rows] == pytest.approx(targets)
    assert saved["tasks"]["push"]["n_failure"] == 1 and "no successes" in saved["tasks"]["push"]["note"]
    assert report["assignments"] == rows

    with pytest.raises(ValueError, match="already exists"):
        augment_store(tmp_path / "src", tmp_path / "dst")
    with pytest.raises(ValueError, match="must differ"):
        augment_store(tmp_path / "src", tmp_path / "src")


def test_augment_is_idempotent_on_an_augmented_store(tmp_path):
    _make_store(tmp_path / "src")
    augment_store(tmp_path / "src", tmp_path / "a")
    augment_store(tmp_path / "a", tmp_path / "b")
    a, b = open_store(tmp_path / "a"), open_store(tmp_path / "b")
    assert [r["target"] for r in a.records] == pytest.approx([r["target"] for r in b.records])


def test_augment_cli(tmp_path, capsys):
    _make_store(tmp_path / "src")
    code = cli_main(["augment", "--store", str(tmp_path / "src"), "--out", str(tmp_path / "dst"),
                     "--report", str(tmp_path / "rep.json"), "--encoder", "state", "--scale", "0.5"])
    assert code == 0
    rep = json.loads((tmp_path / "rep.json").read_text())
    assert rep["options"]["encoder"] == "state" and rep["options"]["scale"] == 0.5
    assert max(r["target"] for r in rep["assignments"] if not r["success"]) < 0.5
    assert "push: no successes" in capsys.readouterr().out
    assert cli_main(["augment", "--store", str(tmp_path / "missing"), "--out", str(tmp_path / "x")]) == 1


def test_hf_encoder_from_local_tiny_vit(tmp_path):
    pytest.importorskip("transformers")
    torch = pytest.importorskip("torch")
    from transformers import ViTConfig, ViTImageProcessorPil, ViTModel

    torch.manual_seed(0)
    cfg = ViTConfig(hidden_size=16, num_hidden_layers=1, num_attention_heads=2, intermediate_size=32,
                    image_size=32, patch_size=8)
    ViTModel(cfg).save_pretrained(tmp_path / "vit")
    ViTImageProcessorPil(size={"height": 32, "width": 32}).save_pretrained(tmp_path / "vit")
    encoder = get_encoder(f"hf:{tmp_path / 'vit'}", max_frames=4)
    ep = _episode([1.0, 1.0], True, frames=9)
    vec = encoder(ep)
    assert vec.shape == (16,) and np.isfinite(vec).all()
    np.testing.assert_allclose(encoder(ep), vec, rtol=1e-5)  # frozen and deterministic
    with pytest.raises(FileNotFoundError, match="never downloads"):
        get_encoder(f"hf:{tmp_path / 'absent'}")


def test_episodes_whose_embeddings_differ_in_size_are_named(tmp_path):
    """In memory and in a store, one embedding pass: an episode embedded to another size than the first is
    refused with its name (in memory) or its file and index (in a store)."""
    from evta.training.augment import soft_target_episodes

    odd = Episode(task="reach", observations={"proprio": np.zeros((6, 3), np.float32)}, success=False,
                  name="reach-2")  # a 3-d hand state among 2-d ones
    eps = [_episode([1.0, 1.0], True, seed=0, camera=False), _episode([0.0, 0.0], False, seed=1, camera=False), odd]
    with pytest.raises(ValueError, match=r"episode 'reach-2': embedding has .* values but the first episode's"):
        soft_target_episodes(eps, encoder="state", obs_set="cameras+proprio")
    store = EpisodeStore(tmp_path / "src")
    for i, ep in enumerate(eps):
        store.append(ep, seed=i)
    with pytest.raises(ValueError, match=r"episodes/.* \(episode 2\): embedding has"):
        augment_store(store, tmp_path / "dst", encoder="state", obs_set="cameras+proprio")
    assert not (tmp_path / "dst" / "evta-store.json").exists()  # nothing written


def _path_episode(points, success, seed=0):
    """An episode whose ``proprio`` visits ``points`` in order (one frame each)."""
    return Episode(task="reach", observations={"proprio": np.asarray(points, np.float32)}, success=success,
                   name=f"path-{seed}")


def test_closest_distance_sees_a_near_miss_that_the_mean_misses():
    """Successes end at (1, 1). ``near`` passes through (1, 1) for one frame and spends the rest of the episode
    at the origin; ``far`` stays at (0.5, 0.5) the whole time, nearer on average. The mean distance ranks
    ``far`` closer; the closest approach to the successes' last frames ranks ``near`` closer, with its
    distance the least over its frames."""
    from evta.training.augment import embed_episodes, soft_target_episodes

    successes = [_path_episode([[0.0, 0.0], [0.5, 0.5], [1.0, 1.0], [1.0, 1.0]], True, seed=s) for s in range(3)]
    near = _path_episode([[0.0, 0.0], [0.0, 0.0], [1.0, 1.01], [0.0, 0.0]], False, seed=10)
    far = _path_episode([[0.5, 0.5]] * 4, False, seed=11)
    mid = _path_episode([[0.0, 0.0], [0.2, 0.2], [0.7, 0.7], [0.2, 0.2]], False, seed=12)
    episodes = [*successes, near, far, mid]
    by_mean, _ = soft_target_episodes(episodes, "state", "privileged")
    by_closest, summary = soft_target_episodes(episodes, "state", "privileged", distance="closest")
    assert by_mean[3].target < by_mean[4].target  # the mean puts the near miss farther than the far failure
    assert by_closest[3].target > by_closest[5].target > by_closest[4].target
    assert [ep.target for ep in by_closest[:3]] == [1.0, 1.0, 1.0]
    # the centre is the successes' last frame (1, 1): the distances are the failures' least over their frames
    embeddings, _, _, _, frames = embed_episodes(
        episodes, get_encoder("state"), "privileged", distance="closest")
    assert embeddings[0].tolist() == [1.0, 1.0] and frames[0] is None and frames[3].shape == (4, 2)
    _, details, _ = soft_targets(embeddings, ["reach"] * 6, [True] * 3 + [False] * 3, frames=frames)
    assert details[3]["distance"] == pytest.approx(0.01, abs=1e-6)
    assert details[4]["distance"] == pytest.approx(np.hypot(0.5, 0.5), abs=1e-6)
    assert details[5]["distance"] == pytest.approx(np.hypot(0.3, 0.3), abs=1e-6)
    assert summary["reach"]["n_failure"] == 3


def test_closest_distance_errors_name_the_episode():
    emb = np.array([[1.0, 1.0], [0.0, 0.0]])
    with pytest.raises(ValueError, match="episode 1 .*frame embeddings"):
        soft_targets(emb, ["t", "t"], [True, False], frames=[None, None])
    with pytest.raises(ValueError, match="episode 1 .*frame embeddings"):
        soft_targets(emb, ["t", "t"], [True, False], frames=[None, np.zeros((3, 5))])
    with pytest.raises(ValueError, match="2 episodes"):
        soft_targets(emb, ["t", "t"], [True, False], frames=[None])
    from evta.training.augment import embed_episodes

    class MeanOnly:
        name = "mean-only"

        def __call__(self, episode):
            return episode.observations["proprio"].mean(axis=0)

    with pytest.raises(ValueError, match="mean-only.*per-frame"):
        embed_episodes([_path_episode([[0.0, 0.0]], False)], MeanOnly(), "privileged", distance="closest")
    with pytest.raises(ValueError, match="one of"):
        embed_episodes([_path_episode([[0.0, 0.0]], False)], MeanOnly(), "privileged", distance="nearest")


def test_pixel_encoder_frames_average_to_the_trajectory_embedding():
    ep = _episode([0.3, -0.2], False, frames=5)
    enc = PixelEncoder(size=4)
    frames = enc.frames(ep)
    assert frames.shape == (5, 4 * 4 + 2)
    np.testing.assert_allclose(frames.mean(axis=0), enc(ep))
