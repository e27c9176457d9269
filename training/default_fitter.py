"""The default fitter for the built-in model, built on first use and cached.

``d3dmm fit`` without ``--fitter`` uses it. It is trained on a synthetic data set
(``IDENTITIES`` identities, ``SAMPLES_PER_IDENTITY`` images each) against the
synthetic ground truth rather than registration targets, which keeps the first use
to about a minute on two cores; it is deterministic and cached beside the built-in
model.
"""

from __future__ import annotations

import hashlib
import json
import sys
import tempfile
import time
from dataclasses import asdict

from d3dmm.io.builtin import builtin_key, builtin_model, cache_dir
from d3dmm.config import CascadeConfig, Config
from d3dmm.fit.fitter import FITTER_FORMAT_VERSION, Fitter

IDENTITIES = 150
SAMPLES_PER_IDENTITY = 2
SEED = 0
# Bumped when what goes into the default fitter changes (3: the face detectors' box corrections;
# 4: the cascade starts from the landmark fit).
RECIPE = 4
# Its cascade's settings: the defaults of RECIPE 4's time (the start from the fixed-vertex
# landmark fit; landmark detectors of photographs put the jaw where dlib's learned it).
CASCADE = CascadeConfig(start="landmark_fit", start_sigma_mm=2.0)


def default_fitter_path():
    """Where the default fitter is cached."""
    desc = json.dumps([FITTER_FORMAT_VERSION, builtin_key(), IDENTITIES, SAMPLES_PER_IDENTITY, SEED,
                       asdict(CASCADE), RECIPE], sort_keys=True)
    return cache_dir() / "fitters" / f"default-{hashlib.sha1(desc.encode()).hexdigest()[:12]}.npz"


def default_fitter(progress=True):
    """Load the cached default fitter, or build it (about a minute) and cache it."""
    path = default_fitter_path()
    if path.is_file():
        try:
            return Fitter.load(path)
        except ValueError:
            pass  # a corrupt cache entry is rebuilt
    from .box_correction import learn_box_corrections
    from .synth import synthesize
    from .train import load_training_set, train_fitter

    start = time.perf_counter()
    print(f"building the default fitter (first use, about a minute): {path}", file=sys.stderr)
    config = Config()
    config.data.identities, config.data.samples_per_identity, config.data.seed = IDENTITIES, SAMPLES_PER_IDENTITY, SEED
    # The world it was built and measured on photographs in (RECIPE 4): landmarks at their
    # vertices, matte and shadowless renders, no albedo detail.
    config.data.landmarks, config.data.specular, config.data.shadows, config.data.albedo_detail = \
        "vertices", 0.0, False, 0.0
    model = builtin_model()
    with tempfile.TemporaryDirectory() as tmp:
        synthesize(config, tmp, n_jobs=2, model=model, progress=progress)
        samples, targets = load_training_set(tmp, progress=progress)
        fitter, _ = train_fitter(model, samples, targets, CASCADE, progress=progress)
        fitter.meta["box_corrections"] = learn_box_corrections(samples)
    fitter.meta["default_fitter"] = {"identities": IDENTITIES, "samples_per_identity": SAMPLES_PER_IDENTITY,
                                     "seed": SEED, "targets": "synthetic ground truth"}
    fitter.save(path)
    print(f"default fitter built in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return Fitter.load(path)
