"""The authors' released eVTA0 format: its prompt style, its checkpoint file, and scoring equal to a forward
built the way the released code builds it, on a tiny randomly initialised Qwen3-VL (no download).

``ReleaseReference`` below is an independent re-implementation of the released model's behaviour (messages
through the chat template, the stock processor on the whole window with black padding frames, the full
``Qwen3VLForConditionalGeneration`` forward, the hidden state at the reward token, ``Linear + sigmoid``),
and ``save_release_checkpoint`` writes what the released code's ``torch.save`` writes. evta's path shares
none of it: it caches per-frame vision features and lays the sequence out token by token.
"""

from __future__ import annotations

import hashlib
import json

import numpy as np
import pytest

pytest.importorskip("transformers")
pytest.importorskip("peft")
torch = pytest.importorskip("torch")

from evta.data.episode import Episode  # noqa: E402
from evta.models.base import CheckpointError  # noqa: E402

pytestmark = pytest.mark.vlm
CAMERAS = ("agentview_image", "robot0_eye_in_hand_image")
TOKEN = "<|reward_token|>"
TASK = "open the drawer"


@pytest.fixture(scope="module")
def base(tmp_path_factory):
    from evta.models.tiny_qwen import build_tiny_qwen3vl

    torch.set_num_threads(1)
    # A processor range as the real defaults have: images keep (about) their own size.
    return build_tiny_qwen3vl(tmp_path_factory.mktemp("tiny-qwen3vl"), seed=0, pixel_range=(32 * 32, 64 * 64))


class ReleaseReference(torch.nn.Module):
    """The released model's forward, rebuilt from its description (see the module docstring)."""

    def __init__(self, base_dir, seed: int):
        super().__init__()
        from peft import LoraConfig, get_peft_model
        from transformers import AutoTokenizer, Qwen3VLForConditionalGeneration
        from transformers.models.qwen2_vl.image_processing_pil_qwen2_vl import Qwen2VLImageProcessorPil

        from evta.models.qwen3vl import RELEASE_PROMPT
        from evta.models.tiny_qwen import image_only_processor

        tokenizer = AutoTokenizer.from_pretrained(base_dir)
        self.processor = image_only_processor(Qwen2VLImageProcessorPil.from_pretrained(base_dir), tokenizer)
        self.processor.chat_template = tokenizer.chat_template
        tokenizer.add_special_tokens({"additional_special_tokens": [TOKEN]})
        self.token_id = tokenizer.convert_tokens_to_ids(TOKEN)
        vlm = Qwen3VLForConditionalGeneration.from_pretrained(base_dir, dtype=torch.float32)
        vlm.resize_token_embeddings(len(tokenizer))  # as released: to the tokenizer's length

        class RewardEmbedding(torch.nn.Module):
            def __init__(self, embed, token_id):
                super().__init__()
                self.embed, self.token_id = embed, token_id
                self.vector = torch.nn.Parameter(embed.weight[token_id].detach().float().clone())

            @property
            def weight(self):
                return self.embed.weight

            def forward(self, ids):
                out = self.embed(ids)
                return torch.where(ids.eq(self.token_id)[..., None], self.vector.to(out.dtype), out)

        vlm.set_input_embeddings(RewardEmbedding(vlm.get_input_embeddings(), self.token_id))
        self.initial_vector = vlm.get_input_embeddings().vector.detach().clone()
        for p in vlm.parameters():
            p.requires_grad_(False)
        targets = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"]
        self.vlm = get_peft_model(vlm, LoraConfig(r=4, lora_alpha=8, lora_dropout=0.05, target_modules=targets,
                                                  bias="none", task_type="FEATURE_EXTRACTION"))
        hidden = vlm.config.text_config.hidden_size
        self.head = torch.nn.Module()  # the released head: `net` = Linear + sigmoid
        self.head.net = torch.nn.Sequential(torch.nn.Linear(hidden, 1), torch.nn.Sigmoid())
        self.prompt = RELEASE_PROMPT
        gen = torch.Generator().manual_seed(seed)  # "trained" weights: LoRA B, the vector and the head move
        with torch.no_grad():
            for name, p in self.vlm.named_parameters():
                if "lora_" in name:
                    p.copy_(torch.randn(p.shape, generator=gen) * 0.3)
            vec = self.vlm.get_input_embeddings().vector
            vec.add_(torch.randn(vec.shape, generator=gen))
            for p in self.head.parameters():
                p.copy_(torch.randn(p.shape, generator=gen) * 0.2)  # keeps the sigmoid off saturation

    def state(self) -> dict:
        from peft import get_peft_model_state_dict

        return {"reward_head": self.head.state_dict(), "goal_prompt": self.prompt, "pretrained_path": "unused",
                "reward_token": TOKEN, "reward_token_id": self.token_id,
                "reward_token_embedding": self.vlm.get_input_embeddings().vector.detach().cpu(),
                "context_window": 5, "frame_interval": 2, "target_horizon": 2, "protocol_version": "eVTA0",
                "prompt_version": "eVTA0", "goal_prompt_sha256": hashlib.sha256(self.prompt.encode()).hexdigest(),
                "padding_policy": "zero_left", "peft_state_dict": get_peft_model_state_dict(self.vlm)}

    @torch.no_grad()
    def forward(self, tasks, main, wrist) -> torch.Tensor:
        """``main[i]`` / ``wrist[i]``: the w images of window i (black where padded), oldest first."""
        from PIL import Image

        messages, images = [], []
        for task, m, w in zip(tasks, main, wrist):
            content = [{"type": "text", "text": self.prompt}, {"type": "text", "text": f"Task prompt: {task}"}]
            for a, b in zip(m, w):
                content += [{"type": "image", "image": Image.fromarray(a)}, {"type": "image", "image": Image.fromarray(b)}]
            content.append({"type": "text", "text": TOKEN})
            messages.append([{"role": "user", "content": content}])
            images.append([c["image"] for c in content if c["type"] == "image"])
        texts = [self.processor.apply_chat_template(msg, tokenize=False, add_generation_prompt=True)
                 for msg in messages]
        inputs = self.processor(text=texts, images=images, padding=True, return_tensors="pt")
        out = self.vlm.eval()(**inputs, output_hidden_states=True, return_dict=True, use_cache=False,
                              logits_to_keep=1)
        hidden = out.hidden_states[-1]
        at = inputs["input_ids"].eq(self.token_id).int().argmax(dim=1)
        return self.head.net(hidden[torch.arange(len(tasks)), at]).squeeze(-1), texts


class NotPlain:
    """An object a weights-only load refuses (loading it would mean importing and running this module)."""


def save_release_checkpoint(path, online: ReleaseReference, target: ReleaseReference | None) -> None:
    checkpoint = {"checkpoint_schema_version": 1, "model_state": online.state(), "current_epoch": 3,
                  "global_step": 160, "supervision": "td_bootstrap_ema_v1",
                  "config": {"model": {"lora_rank": 4, "lora_alpha": 8, "lora_dropout": 0.05}}}
    if target is not None:
        checkpoint["target_model_state"] = target.state()
    torch.save(checkpoint, path)


def release_episode(frames=12):
    rng = np.random.default_rng(7)
    # Native sizes differ per camera: 64x64 (4 visual tokens) and 32x64 (2 visual tokens).
    obs = {CAMERAS[0]: rng.integers(0, 256, (frames, 64, 64, 3), dtype=np.uint8),
           CAMERAS[1]: rng.integers(0, 256, (frames, 32, 64, 3), dtype=np.uint8)}
    return Episode(task=TASK, observations=obs, success=True, name="release")


def windows_of(ep, anchors, w=5, s=2):
    main, wrist = [], []
    for a in anchors:
        idx = [a - (w - 1 - i) * s for i in range(w)]
        main.append([ep.observations[CAMERAS[0]][j] if j >= 0 else np.zeros_like(ep.observations[CAMERAS[0]][0])
                     for j in idx])
        wrist.append([ep.observations[CAMERAS[1]][j] if j >= 0 else np.zeros_like(ep.observations[CAMERAS[1]][0])
                      for j in idx])
    return main, wrist


@pytest.fixture(scope="module")
def converted(base, tmp_path_factory):
    from evta.models.release import convert_release

    tmp = tmp_path_factory.mktemp("release")
    online, target = ReleaseReference(base, seed=1), ReleaseReference(base, seed=2)
    path = tmp / "checkpoint_epoch_3.pth"
    save_release_checkpoint(path, online, target)
    out = convert_release(path, tmp / "converted", cameras=CAMERAS, base_model=str(base), local_files_only=True,
                          image_size=(64, 64))
    return online, target, path, out


def test_release_checkpoint_scores_as_the_released_forward(converted):
    from evta.models.factory import load_model

    online, target, path, out = converted
    model = load_model(out)
    assert model.config.prompt_style == "release" and model.config.lora_rank == 4
    assert model.config.lora_alpha == 8 and model.reward_token == TOKEN
    ep = release_episode()
    anchors = np.array([0, 3, 8, 11])  # 1, 2, 5, 5 real frames: the others are black images
    main, wrist = windows_of(ep, anchors)
    ref, texts = online([TASK] * len(anchors), main, wrist)
    got = model.predict(ep, anchors)
    assert np.abs(got - ref.numpy()).max() <= 1e-5, (got, ref)
    assert ref.std() > 1e-3  # windows differ, so the comparison can fail
    # The EMA target converted too: the target adapter scores as the released target network.
    ref_target, _ = target([TASK] * len(anchors), main, wrist)
    from evta.models.qwen3vl import Qwen3VLTarget

    got_target = Qwen3VLTarget(model).score_windows(  # make_target() would reset it to the online weights
        TASK, ep.observations, np.array([[a - (4 - i) * 2 if a - (4 - i) * 2 >= 0 else -1 for i in range(5)]
                                         for a in anchors])).numpy()
    assert np.abs(got_target - ref_target.numpy()).max() <= 1e-5
    assert np.abs(got_target - got).max() > 1e-3
    # evta's token layout is the chat template's text, token for token
    assert model.prompt_text(TASK, 5) == texts[0]
    source = json.loads((out / "release_source.json").read_text())
    assert source["global_step"] == 160 and source["has_target"] is True


def test_release_prompt_layout_and_embedding_start(base):
    from evta.models.qwen3vl import RELEASE_PROMPT, Qwen3VLRewardConfig, Qwen3VLRewardModel

    cfg = Qwen3VLRewardConfig(base_model=str(base), local_files_only=True, cameras=CAMERAS, image_size=(64, 64),
                              prompt_style="release")
    assert cfg.prompt == RELEASE_PROMPT and "[0, 1]" in cfg.prompt
    assert cfg.protocol()["prompt_style"] == "release" and cfg.protocol()["reward_token"] == TOKEN
    assert "prompt_style" not in Qwen3VLRewardConfig(base_model="x").protocol()  # evta checkpoints unchanged
    model = Qwen3VLRewardModel(cfg)
    ref = ReleaseReference(base, seed=0)
    assert torch.equal(model.reward_embedding.detach(), ref.initial_vector)  # a copy of the token's own row
    text = model.prompt_text(TASK, 1)
    assert text == ("<|im_start|>user\n" + RELEASE_PROMPT + "Task prompt: open the drawer"
                    "<|vision_start|><|image_pad|><|vision_end|><|vision_start|><|image_pad|><|vision_end|>"
                    "<|reward_token|><|im_end|>\n<|im_start|>assistant\n")
    evta_style = Qwen3VLRewardModel(Qwen3VLRewardConfig(base_model=str(base), local_files_only=True,
                                                        cameras=CAMERAS, image_size=(64, 64)))
    assert not torch.equal(evta_style.reward_embedding.detach(), ref.initial_vector)  # the mean row
    # Native sizes: each camera keeps its own token count (4 and 2), recorded in row 0 of the features.
    ep = release_episode(frames=3)
    feats = model.encode_frames(model.frames_to_tensors(ep.observations, np.arange(3)))
    assert feats.shape[1] == 1 + 4 + 2 and feats[0, 0, :4].tolist() == [4.0, 4.0, 2.0, 4.0]


def test_release_checkpoint_refusals(base, converted, tmp_path):
    from evta.models.factory import load_model
    from evta.models.release import convert_release, read_release_checkpoint

    online, _, path, _ = converted
    with pytest.raises(CheckpointError, match="convert-release"):
        load_model(path)  # the .pth itself
    with pytest.raises(CheckpointError, match="convert-release"):
        load_model(path.parent)  # a directory of released checkpoints

    bad = tmp_path / "code.pth"
    torch.save({"model_state": {}, "extra": NotPlain()}, bad)
    with pytest.raises(CheckpointError, match=r"code\.pth.*other than tensors"):
        read_release_checkpoint(bad)
    state = online.state()
    for field, value, message in (("padding_policy", "none", "padding_policy"),
                                  ("goal_prompt", "another prompt", "goal_prompt_sha256"),
                                  ("reward_token_id", 3, "reward_token_id")):
        edited = tmp_path / f"{field}.pth"
        torch.save({"model_state": {**state, field: value}}, edited)
        with pytest.raises(CheckpointError, match=rf"{edited.name}.*{message}"):
            convert_release(edited, tmp_path / f"out-{field}", cameras=CAMERAS, base_model=str(base),
                            local_files_only=True)
    missing = tmp_path / "missing.pth"
    torch.save({"model_state": {k: v for k, v in state.items() if k != "reward_head"}}, missing)
    with pytest.raises(CheckpointError, match=r"missing\.pth: field 'model_state\.reward_head'"):
        convert_release(missing, tmp_path / "out-missing", cameras=CAMERAS, base_model=str(base),
                        local_files_only=True)
    truncated = tmp_path / "truncated.pth"
    truncated.write_bytes(path.read_bytes()[:2000])
    with pytest.raises(CheckpointError, match="truncated"):
        read_release_checkpoint(truncated)


def test_convert_release_command_then_score(converted, base, tmp_path):
    from evta.cli import main
    from evta.models.factory import load_model

    _, _, path, _ = converted
    out = tmp_path / "cli-converted"
    assert main(["convert-release", str(path), "--out", str(out), "--cameras", *CAMERAS, "--base-model", str(base),
                 "--local-files-only", "--image-size", "64", "64"]) == 0
    model = load_model(out)
    ep = release_episode(frames=6)
    p = model.predict(ep)
    assert p.shape == (6,) and np.all((p > 0) & (p < 1))
    assert main(["convert-release", str(tmp_path / "nope.pth"), "--out", str(out), "--cameras", "a"]) == 1


def test_a_converted_release_checkpoint_scores_through_evta_score_and_the_rlinf_plugin(converted, tmp_path):
    """Two of the commands a user reaches the model through, each against the release-style forward."""
    from evta.cli import main
    from evta.data.store import EpisodeStore
    from evta.integrations.rlinf import EvtaRewardModel

    online, _, _, out = converted
    ep = release_episode(frames=9)
    EpisodeStore(tmp_path / "store").append(ep, source="test")
    assert main(["score", "--model", str(out), "--store", str(tmp_path / "store"), "--out",
                 str(tmp_path / "p.jsonl"), "--no-progress"]) == 0
    scored = np.array(json.loads((tmp_path / "p.jsonl").read_text().splitlines()[0])["p"])
    anchors = np.arange(9)
    ref, _ = online([TASK] * len(anchors), *windows_of(ep, anchors))
    assert np.abs(scored - ref.numpy()).max() <= 1e-5
    # RLinf: the window ending at the newest of 9 history entries, one per env step
    plugin = EvtaRewardModel({"model_path": str(out), "device": "cpu", "steps_per_history_entry": 1,
                              "obs_key_map": {"main_images": CAMERAS[0], "wrist_images": CAMERAS[1]},
                              "history_buffers": {"h": {"history_size": 9, "input_interval": 1,
                                                        "history_keys": ["main_images", "wrist_images"]}}})
    history = {"h": {"main_images": [list(ep.observations[CAMERAS[0]])],
                     "wrist_images": [list(ep.observations[CAMERAS[1]])]}}
    reward = plugin.compute_reward({"history_input": history, "task_descriptions": [TASK]})
    assert abs(reward[0].item() - (ref[-1].item() - 1.0)) <= 1e-5
