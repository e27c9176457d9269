"""README's code that claims to run does run."""

import re
from pathlib import Path

import numpy as np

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
