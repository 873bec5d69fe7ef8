"""GVL and TOPReward zero-shot baselines: parsing, unshuffling and the plumbing over a tiny Qwen3-VL."""

from __future__ import annotations

import numpy as np
import pytest

from evta.eval.zero_shot import fill_missing, parse_percentages, subsample


def test_parse_percentages_is_robust():
    assert np.array_equal(parse_percentages("Frame 1: 10%\nFrame 2: 55 %\nframe 3 - 100", 3), [10, 55, 100])
    out = parse_percentages("Frame 2: 40%\nFrame 9: 20%\nFrame 2: 99%\nFrame #1 is 150%", 3)
    assert out[0] == 100 and out[1] == 40 and np.isnan(out[2])  # clipped, out-of-range ignored, first kept
    assert np.array_equal(parse_percentages("0, 35, 70", 3), [0, 35, 70])  # no labels: numbers in order
    assert np.isnan(parse_percentages("garbage ##", 2)).all()
    assert np.array_equal(fill_missing(np.array([np.nan, 20.0, np.nan, 60.0, np.nan])), [20, 20, 40, 60, 60])
    assert np.array_equal(fill_missing(np.array([np.nan, np.nan])), [0, 0])
    assert list(subsample(np.arange(10), 4)) == [0, 3, 6, 9]


vlm = pytest.mark.vlm


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    pytest.importorskip("transformers")
    torch = pytest.importorskip("torch")
    from evta.models.qwen3vl import load_base_vlm
    from evta.models.tiny_qwen import build_tiny_qwen3vl

    torch.set_num_threads(1)
    path = build_tiny_qwen3vl(tmp_path_factory.mktemp("tiny-zero-shot"), seed=0)
    return load_base_vlm(str(path), local_files_only=True)


def episode():
    from evta.data.episode import Episode

    rng = np.random.default_rng(0)
    return Episode(task="push the puck to the goal", success=True, name="demo",
                   observations={"corner": rng.integers(0, 256, (9, 48, 48, 3), dtype=np.uint8)})


@vlm
def test_gvl_plumbing_unshuffles_parsed_answers(tiny):
    from evta.eval.zero_shot import GVLBaseline

    model, processor = tiny
    gvl = GVLBaseline(model, processor, camera="corner", image_size=(64, 64), max_frames=4, max_new_tokens=6)
    ep = episode()
    p = gvl.predict(ep)  # a real generate() call; the tiny model's answer is garbage, the parser copes
    assert p.shape == (ep.num_frames,) and np.all((p >= 0) & (p <= 1))
    assert isinstance(gvl.last_answer, str)

    # With a well-formed answer, values land on the frames they were given for.
    class Scripted(GVLBaseline):
        def generate(self, task, images, initial):
            self.shown = [int(img[0, 0, 0]) for img in images]
            return "\n".join(f"Frame {i + 1}: {v}%" for i, v in enumerate(self.shown))

    frames = np.zeros((5, 8, 8, 3), dtype=np.uint8)
    frames[:, 0, 0, 0] = [0, 10, 20, 30, 40]  # each frame carries its own "true" percentage
    from evta.data.episode import Episode

    ep2 = Episode(task="t", observations={"corner": frames}, success=True)
    s = Scripted(model, processor, camera="corner", image_size=(64, 64), max_frames=5, seed=3)
    assert np.allclose(s.predict(ep2), [0, 0.1, 0.2, 0.3, 0.4])
    assert s.shown != sorted(s.shown)  # the frames really were shuffled


@vlm
def test_topreward_plumbing(tiny):
    from evta.eval.zero_shot import TOPRewardBaseline

    model, processor = tiny
    ep = episode()
    top = TOPRewardBaseline(model, processor, camera="corner", image_size=(64, 64), max_frames=3)
    anchors = np.array([0, 4, 8])
    p = top.predict(ep, anchors)
    assert p.shape == (3,) and np.all((p > 0) & (p < 1)) and np.ptp(p) > 0
    lp_true, lp_false = top.log_probs(ep.task, [ep.observations["corner"][j] for j in [0, 4, 8]])
    assert np.isclose(p[2], np.exp(lp_true), rtol=1e-5)  # anchor 8, prefix subsampled to frames 0, 4, 8
    binary = TOPRewardBaseline(model, processor, camera="corner", image_size=(64, 64), max_frames=3,
                               normalize="binary").predict(ep, anchors)
    assert np.isclose(binary[2], 1 / (1 + np.exp(lp_false - lp_true)), rtol=1e-5)
    with pytest.raises(ValueError, match="camera 'wrist'"):
        TOPRewardBaseline(model, processor, camera="wrist").predict(ep)
