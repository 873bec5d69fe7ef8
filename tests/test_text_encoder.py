"""The frozen task-text encoders."""

import subprocess
import sys

import numpy as np

from evta.models.text import embed_texts


def test_minilm_embeds_each_text_once_and_loads_without_a_progress_bar_into_a_log():
    # a fresh process whose stderr is a pipe, as under nohup or a CI log: transformers' weight-loading bar
    # must not be written there
    code = ("from evta.models.text import embed_texts; v = embed_texts(['press the button', 'open the drawer', "
            "'press the button']); print(v.shape, float(abs(v[0] - v[2]).max()))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, check=True)
    assert out.stdout.split() == ["(3,", "384)", "0.0"]
    assert "Loading weights" not in out.stderr and "it/s" not in out.stderr, out.stderr[-500:]


def test_hash_embeddings_are_unit_vectors_and_differ_between_texts():
    v = embed_texts(["press the button", "open the drawer"], "hash")
    assert np.allclose(np.linalg.norm(v, axis=1), 1.0) and not np.allclose(v[0], v[1])
