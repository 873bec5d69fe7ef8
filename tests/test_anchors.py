"""Anchor sampling, the terminal-tuple weight, windows of both lengths and early stopping with patience."""

import dataclasses

import numpy as np
import pytest
import torch

from evta.data.windows import PAD
from evta.envs.synthetic import make_dataset
from evta.training.batching import build_batch, epoch_chunks, sampled_anchors
from evta.training.config import TrainConfig
from evta.training.objectives.loss import loss_and_stats
from evta.training.prepare import build_model
from evta.training.source import EpisodeSource
from evta.training.trainer import train


def _cfg(**kw):
    fields = set(TrainConfig().to_dict())  # the nested configs' fields too
    settings = dict(method="td", epochs=2, lr=1e-3, text_encoder="hash", d_model=32, n_layers=1, progress_bar=False)
    if "obs_set" in fields:  # the random walk's state carries its clock: a privileged input
        settings["obs_set"] = "privileged"
    settings.update(kw)
    return TrainConfig(**settings)


@pytest.fixture(scope="module")
def walks():
    torch.set_num_threads(1)
    return make_dataset(60, seed=3)[0]


def test_sampled_anchors_take_every_kth_frame_and_the_terminal_one():
    assert sampled_anchors(20, 5, 2).tolist() == [2, 7, 12, 17, 19]
    assert sampled_anchors(20, 5, 4).tolist() == [4, 9, 14, 19]  # the terminal frame only once
    assert sampled_anchors(3, 5, 4).tolist() == [2]  # shorter than the phase: the terminal frame alone


def test_anchor_sampling_gives_one_tuple_per_chunk_and_every_terminal_frame(walks):
    source = EpisodeSource(walks)
    ids = list(range(len(walks)))
    for epoch in (0, 1):
        chunks = epoch_chunks(source, ids, 8, 0, epoch, stride=2, anchor_every=4)
        assert all(len(c.anchors) == 1 for c in chunks)
        per_episode: dict[int, list[int]] = {}
        for c in chunks:
            per_episode.setdefault(c.episode, []).append(c.anchors[0])
        assert sorted(per_episode) == ids
        for i, anchors in per_episode.items():
            anchors = sorted(anchors)
            last = walks[i].num_frames - 1
            assert anchors[-1] == last
            gaps = np.diff(anchors[:-1])
            assert (gaps == 4).all()
        # the same (seed, epoch) draws the same chunks; another epoch draws other phases
        assert chunks == epoch_chunks(source, ids, 8, 0, epoch, stride=2, anchor_every=4)
    a = epoch_chunks(source, ids, 8, 0, 0, stride=2, anchor_every=4)
    b = epoch_chunks(source, ids, 8, 0, 1, stride=2, anchor_every=4)
    assert sorted(a) != sorted(b)
    # far more terminal tuples than with every stored frame as an anchor
    every = epoch_chunks(source, ids, 8, 0, 0, stride=2)
    n_every = sum(len(c.anchors) for c in every)
    assert len(ids) / len(a) > 2 * len(ids) / n_every


def test_anchor_every_must_match_the_stored_frames(walks):
    source = EpisodeSource([walks[0]])
    source.meta[0] = (*source.meta[0][:4], 2)  # as if every 2nd env step were stored
    with pytest.raises(ValueError, match="anchor_every 3 is not a multiple"):
        epoch_chunks(source, [0], 8, 0, 0, stride=2, anchor_every=3)


def _sampled_td_batch(walks, anchor_every: int, n_chunks: int):
    """A model, its target network and one TD batch of ``n_chunks`` chunks with anchors every
    ``anchor_every`` env steps (one tuple per chunk)."""
    cfg = _cfg(anchor_every=anchor_every)
    source = EpisodeSource(walks)
    ids = list(range(len(walks)))
    model = build_model(source, ids, cfg)
    chunks = epoch_chunks(source, ids, 8, 0, 0, stride=2, anchor_every=anchor_every)[:n_chunks]
    return cfg, source, model, model.make_target(), chunks, build_batch(source, chunks, cfg, model.observation_keys)


def test_terminal_weight_reweights_the_squared_errors(walks):
    cfg, _, model, target, chunks, batch = _sampled_td_batch(walks, anchor_every=2, n_chunks=64)
    assert 0 < float(batch.terminal.sum()) < len(chunks)
    plain, _ = loss_and_stats(model, target, batch, cfg)
    heavy, _ = loss_and_stats(model, target, batch, dataclasses.replace(cfg, terminal_weight=5.0))
    with torch.no_grad():
        from evta.training.objectives import forward_windows
        from evta.training.objectives.loss import regression_targets

        err = (forward_windows(model, batch.tasks, batch.frames, batch.local) - regression_targets(batch, cfg, target)) ** 2
        w = 1 + 4 * batch.terminal
    assert float(plain.detach()) == pytest.approx(float(err.mean()), rel=1e-5)
    assert float(heavy.detach()) == pytest.approx(float((w * err).sum() / w.sum()), rel=1e-5)
    assert float(heavy.detach()) != pytest.approx(float(plain.detach()), rel=1e-3)


def test_long_windows_pad_short_ones_and_a_padded_slot_changes_nothing(walks):
    cfg = _cfg(long_windows=0.5, context="all")
    source = EpisodeSource(walks)
    ids = list(range(len(walks)))
    chunks = epoch_chunks(source, ids, 4, 0, 0, stride=2, long_windows=0.5)
    longs = [c for c in chunks if c.long]
    assert 0.3 < len(longs) / len(chunks) < 0.7
    mixed = [c for c in chunks if c.long][:2] + [c for c in chunks if not c.long][:2]
    batch = build_batch(source, mixed, cfg, ["state"])
    assert batch.local.shape[1] == cfg.window + 1
    n_long = sum(len(c.anchors) for c in mixed[:2])
    short = batch.local[n_long:]
    assert (short[:, 0] == PAD).all()
    # a w-frame window left-padded to w+1 reads as the w-frame window itself
    model = build_model(source, ids, cfg).eval()
    assert model.config.context == "all"
    ep = walks[mixed[2].episode]
    anchors = np.asarray(mixed[2].anchors)
    from evta.data.windows import window_indices

    idx = window_indices(anchors, cfg.window, 2)
    padded = np.concatenate([np.full((len(anchors), 1), PAD), idx], axis=1)
    with torch.no_grad():
        a = model.score_windows(ep.task, ep.observations, idx)
        b = model.score_windows(ep.task, ep.observations, padded)
    assert torch.allclose(a, b, atol=1e-5)


def test_patience_stops_training_and_keeps_the_best_epoch(walks, tmp_path):
    # a learning rate this high makes the validation score stop improving within a few epochs
    cfg = _cfg(epochs=30, val_fraction=0.25, patience=2, lr=0.05, out_dir=str(tmp_path))
    model = train(walks, cfg)
    log = model.training_log
    assert log["stopped_early"]
    epochs = [h["epoch"] for h in log["history"]]
    assert len(epochs) < 30
    assert epochs[-1] - log["best_epoch"] == 2
    scores = [h["val_score"] for h in log["history"]]
    assert log["best_score"] == min(scores)
    # every epoch also logs the terminal MSE and tau_a of the validation split; the returned (best)
    # weights reproduce the best epoch's figures
    from evta.training.source import EpisodeSource
    from evta.training.validation import split_validation, validation_metrics

    source = EpisodeSource(walks)
    _, val_ids = split_validation(source, cfg.val_fraction, cfg.seed)
    best = log["history"][log["best_epoch"]]
    assert all({"val_terminal_mse", "val_tau_a"} <= set(h) for h in log["history"])
    again_scored = validation_metrics(model, source, val_ids, cfg)
    assert again_scored == pytest.approx({k: best[k] for k in again_scored}, abs=1e-6)
    assert len({h["val_terminal_mse"] for h in log["history"]}) > 1  # not a constant
    # rerunning the finished command resumes the checkpoint and trains no further
    again = train(walks, cfg).training_log
    assert [h["epoch"] for h in again["history"]] == epochs


def test_val_metric_terminal_mse_selects_the_epoch_by_the_terminal_error(walks, tmp_path):
    """val_metric="terminal_mse": the epoch kept is the one with the least validation terminal MSE (the
    all-anchor Brier score logged beside it as val_brier), on the same training trajectory as the default."""
    base = dict(epochs=12, val_fraction=0.25, lr=0.01)
    brier = train(walks, _cfg(**base)).training_log
    terminal = train(walks, _cfg(**base, val_metric="terminal_mse")).training_log
    for a, b in zip(brier["history"], terminal["history"]):  # the same weights epoch by epoch
        assert b["val_terminal_mse"] == pytest.approx(a["val_terminal_mse"], abs=1e-6)
        assert b["val_score"] == pytest.approx(a["val_terminal_mse"], abs=1e-6)
        assert b["val_brier"] == pytest.approx(a["val_score"], abs=1e-6)
    by_terminal = min(range(len(brier["history"])), key=lambda e: brier["history"][e]["val_terminal_mse"])
    by_brier = min(range(len(brier["history"])), key=lambda e: brier["history"][e]["val_score"])
    assert terminal["best_epoch"] == by_terminal and brier["best_epoch"] == by_brier
    assert by_terminal != by_brier  # the two scores pick different epochs here, so the option matters
    with pytest.raises(ValueError, match="val_metric"):
        _cfg(val_metric="auc")
    with pytest.raises(ValueError, match="'terminal_mse' needs an objective that predicts the outcome"):
        _cfg(method="progress", val_metric="terminal_mse")  # refused when configured, not after an epoch


def test_patience_needs_a_validation_split():
    with pytest.raises(ValueError, match="patience needs a validation split"):
        _cfg(patience=3)


def test_lambda_returns_inside_chunks():
    from evta.training.objectives import lambda_returns

    bootstrap = torch.tensor([0.5, 0.4, 0.3, 0.0, 0.9, 0.8, 0.7])
    terminal = torch.tensor([0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0])
    target = torch.tensor([0.0] * 4 + [1.0] * 3)
    one_step = terminal * target + (1 - terminal) * bootstrap
    segments = (4, 3)  # a chunk ending at a failed episode's terminal frame, and one cut short
    assert torch.equal(lambda_returns(one_step, bootstrap, terminal, segments, 0.0), one_step)
    full = lambda_returns(one_step, bootstrap, terminal, segments, 1.0)
    # λ = 1: the whole first chunk takes the outcome; the second the bootstrap at its end
    assert full.tolist() == pytest.approx([0.0, 0.0, 0.0, 0.0, 0.7, 0.7, 0.7])
    half = lambda_returns(one_step, bootstrap, terminal, segments, 0.5)
    assert float(half[2]) == pytest.approx(0.5 * 0.3 + 0.5 * 0.0)
    assert float(half[1]) == pytest.approx(0.5 * 0.4 + 0.5 * float(half[2]))
    assert float(half[6]) == pytest.approx(0.7)


def test_td_lambda_targets_come_from_consecutive_anchors(walks):
    with pytest.raises(ValueError, match=r"td_lambda: 0.8 has no effect with anchor_every=16.*--anchor-every 0"):
        _cfg(td_lambda=0.8, anchor_every=16)  # sampled anchors: one tuple a chunk, nothing for λ to run over
    cfg = _cfg(td_lambda=0.8, chunk=4, anchor_every=0)
    source = EpisodeSource(walks)
    ids = list(range(len(walks)))
    chunks = epoch_chunks(source, ids, 4, 0, 0, stride=2)
    assert all(np.all(np.diff(c.anchors) == 2) for c in chunks)
    model = build_model(source, ids, cfg)
    batch = build_batch(source, chunks[:8], cfg, model.observation_keys)
    assert sum(batch.segments) == len(batch.tasks)
    from evta.training.objectives.loss import regression_targets

    y = regression_targets(batch, cfg, model.make_target())
    y0 = regression_targets(batch, dataclasses.replace(cfg, td_lambda=0.0), model.make_target())
    last = np.cumsum(batch.segments) - 1
    assert torch.allclose(y[last], y0[last])  # the chunk's last anchor keeps its one-step target
    # every other anchor: G_j = (1 - λ)·p̂⁻(x_j⁺) + λ·G_{j+1} (the one-step target y0 is p̂⁻(x_j⁺) off the
    # terminal, z at it), computed here from the one-step targets alone, walking each chunk backwards
    terminal = batch.terminal.numpy() > 0.5
    want, start = y0.clone(), 0
    for n in batch.segments:
        for j in range(start + n - 2, start - 1, -1):
            if not terminal[j]:
                want[j] = 0.2 * y0[j] + 0.8 * want[j + 1]
        start += n
    torch.testing.assert_close(y, want)
    assert not torch.allclose(y, y0)  # λ changed the targets


def test_terminal_tuples_get_no_target_pass_and_the_same_targets(walks):
    """A terminal tuple's target is z, so its x_t⁺ is not encoded; every other row's bootstrap equals the
    target network's p̂ on its own x_t⁺ window, scored alone."""
    from evta.data.windows import compact, index_stride, next_window_indices
    from evta.training.objectives import forward_windows
    from evta.training.objectives.loss import regression_targets

    cfg, source, model, target, chunks, batch = _sampled_td_batch(walks, anchor_every=4, n_chunks=24)
    terminal = batch.terminal.numpy() > 0.5
    assert terminal.any() and not terminal.all()
    assert batch.next_rows.tolist() == np.flatnonzero(~terminal).tolist()
    assert len(batch.next_local) == (~terminal).sum()
    y = regression_targets(batch, cfg, target)
    for row, (i, anchors, *_) in enumerate(chunks):
        ep = source[i]
        if terminal[row]:
            assert float(y[row]) == ep.target
            continue
        step = index_stride(cfg.stride, ep.frame_skip)
        window = next_window_indices(np.asarray(anchors), ep.num_frames - 1, cfg.window, step, cfg.shifted_next)
        uniq, local = compact(window)
        frames = {k: torch.from_numpy(ep.observations[k][uniq]) for k in model.observation_keys}
        with torch.no_grad():
            alone = forward_windows(target, [ep.task], frames, local)
        assert float(y[row]) == pytest.approx(float(alone[0]), abs=1e-5)


def _camera_episodes(n=6, frames=12, side=12):
    from evta.data.episode import Episode

    rng = np.random.default_rng(0)
    return [Episode(task="t", observations={"cam": rng.integers(0, 256, (frames, side, side, 3), dtype=np.uint8),
                                            "state": rng.standard_normal((frames, 3)).astype(np.float32)},
                    success=bool(i % 2), name=f"ep{i}") for i in range(n)]


def test_shift_images_moves_the_picture_and_repeats_its_border():
    from evta.training.batching import shift_images

    images = np.random.default_rng(1).integers(0, 256, (3, 10, 10, 3), dtype=np.uint8)
    assert shift_images(images, None) is images and shift_images(images, (0, 0)) is images
    out = shift_images(images, (2, -1))
    assert out.shape == images.shape and out.dtype == np.uint8
    assert np.array_equal(out[:, :8, 1:], images[:, 2:, :9])  # row r, column c shows row r+2, column c-1
    assert np.array_equal(out[:, 8:, 1:], np.repeat(images[:, 9:, :9], 2, axis=1))  # the bottom edge, repeated
    assert np.array_equal(out[:, :8, 0], images[:, 2:, 0])  # the left edge, repeated


def test_random_shifts_change_only_the_images_and_leave_the_anchors_alone():
    episodes = _camera_episodes()
    source = EpisodeSource(episodes)
    ids = list(range(len(episodes)))
    plain = epoch_chunks(source, ids, 1, 0, 3, stride=2, anchor_every=4, long_windows=0.5)
    shifted = epoch_chunks(source, ids, 1, 0, 3, stride=2, anchor_every=4, long_windows=0.5, shift_pixels=3)
    assert [c._replace(shift=None) for c in shifted] == plain  # same anchors, order and window lengths
    offsets = np.array([c.shift for c in shifted])
    assert np.abs(offsets).max() <= 3 and len({tuple(o) for o in offsets}) > 3
    again = epoch_chunks(source, ids, 1, 0, 4, stride=2, anchor_every=4, long_windows=0.5, shift_pixels=3)
    assert [c.shift for c in again] != [c.shift for c in shifted]  # drawn anew every epoch

    from evta.training.batching import shift_images

    cfg = _cfg(anchor_every=4, long_windows=0.0, shift_pixels=3, obs_set="privileged")
    chunks = [c for c in shifted if c.shift != (0, 0) and c.anchors[0] != episodes[c.episode].num_frames - 1][:4]
    a = build_batch(source, chunks, cfg, ["cam", "state"])
    b = build_batch(source, [c._replace(shift=None) for c in chunks], cfg, ["cam", "state"])
    assert torch.equal(a.frames["state"], b.frames["state"]) and np.array_equal(a.local, b.local)
    assert not torch.equal(a.frames["cam"], b.frames["cam"])
    first = chunks[0]  # one anchor per chunk: row 0's frames lead each frame set
    n_online = len(np.unique(b.local[0][b.local[0] >= 0]))
    n_next = len(np.unique(b.next_local[0][b.next_local[0] >= 0]))
    assert np.array_equal(a.frames["cam"].numpy()[:n_online], shift_images(b.frames["cam"].numpy()[:n_online],
                                                                            first.shift))
    assert np.array_equal(a.next_frames["cam"].numpy()[:n_next],  # x_t+ moves with x_t
                          shift_images(b.next_frames["cam"].numpy()[:n_next], first.shift))


def test_a_run_logged_before_the_shift_option_resumes_as_unshifted():
    cfg = _cfg()
    logged = {k: v for k, v in cfg.resume_key().items() if k != "shift_pixels"}
    assert cfg.same_run(logged)
    assert not dataclasses.replace(cfg, shift_pixels=2).same_run(logged)
