"""README's code that claims to run does run."""

import re
from pathlib import Path

import numpy as np
import pytest

README = Path(__file__).resolve().parent.parent / "README.md"


def _block_after(heading):
    text = README.read_text()
    section = text[text.index(heading):]
    return re.search(r"```python\n(.*?)```", section, re.S).group(1)


def test_adding_a_solver_term_runs_and_recovers_the_shape():
    namespace = {}
    exec(compile(_block_after("### Adding a solver term"), "README.md", "exec"), namespace)
    model, k = namespace["model"], namespace["k"]
    error_sd = np.abs((namespace["alpha"] - namespace["truth"][:k]) / model.std[:k])
    # 3D points of 120 vertices pin the shape far better than the prior alone (0.8 sd off at the mean).
    assert error_sd.max() < 0.1
    assert namespace["it"].iteration == 8


# A ```python block whose fence has this on the line before it is not run (it needs a model file
# under a licence that forbids shipping it, say): <!-- readme-test: skip (why) -->
SKIP_MARK = "<!-- readme-test: skip"


def python_blocks(text):
    """Every ```python block of a Markdown text: ``[(first line number, code, skipped), ...]``."""
    out = []
    for match in re.finditer(r"^```python[ \t]*\n(.*?)^```[ \t]*$", text, re.S | re.M):
        before = text[: match.start()].rstrip("\n").rsplit("\n", 1)[-1]
        out.append((text.count("\n", 0, match.start()) + 2, match.group(1), before.strip().startswith(SKIP_MARK)))
    return out


def test_block_extraction_sees_every_block_and_the_skip_mark():
    text = ("intro\n```python\nx = 1\n```\n\n<!-- readme-test: skip (needs the BFM) -->\n```python\nimport bfm\n```\n"
            "```\nnot python\n```\n  ```python  \nindented = 1\n```\n```python\ny = 2\n```\n")
    blocks = python_blocks(text)
    assert [(line, code, skip) for line, code, skip in blocks] == [(3, "x = 1\n", False), (8, "import bfm\n", True),
                                                                    (17, "y = 2\n", False)]


@pytest.fixture
def small_default_fitter(monkeypatch, tmp_path, small_model):
    """``Fitter.default()`` as a small fitter trained here: the README's blocks run as written
    without the minute the built-in one takes to build in the tests' empty cache."""
    import d3dmm.training.default_fitter as default
    from d3dmm.fit.fitter import Fitter
    from d3dmm.training.config import CascadeConfig, Config
    from d3dmm.training.synth import synthesize
    from d3dmm.training.train import load_training_set, train_fitter

    c = Config()
    c.data.identities, c.data.samples_per_identity = 6, 2
    c.data.height, c.data.width, c.data.pixels_per_mm = 240, 320, 0.9
    synthesize(c, tmp_path / "ds", model=small_model, progress=False)
    samples, targets = load_training_set(tmp_path / "ds", progress=False)
    config = CascadeConfig(stages=2, augmentations=2, detector_stages=2, detector_perturbations=2, min_identities=3)
    fitter, _ = train_fitter(small_model, samples, targets, config, progress=False)
    fitter.save(tmp_path / "small.npz")
    monkeypatch.setattr(default, "default_fitter", lambda progress=True: Fitter.load(tmp_path / "small.npz"))


def test_every_python_block_of_the_readme_runs(small_default_fitter, tmp_path, monkeypatch):
    pytest.importorskip("dlib")  # the photos extra (make test installs it)
    monkeypatch.chdir(tmp_path)  # blocks that write files write them here
    blocks = python_blocks(README.read_text())
    assert len(blocks) >= 2
    for line, code, skipped in blocks:
        if skipped:
            continue
        # Each block on its own: a reader copies one, not the README so far.
        exec(compile("\n" * (line - 1) + code, "README.md", "exec"), {"__name__": "readme"})
