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
from d3dmm.fit.fitter import FITTER_FORMAT_VERSION, Fitter

from .config import CascadeConfig, Config

IDENTITIES = 150
SAMPLES_PER_IDENTITY = 2
SEED = 0
# Part of the cache key, with the fitter format and the settings here: raise it whenever the
# default fitter is built in a way those do not show, so that no fitter built otherwise is reused.
RECIPE = 4
# The cascade starts from the landmark fit with fixed jaw vertices and a 2 mm landmark noise,
# as its renders' landmarks lie exactly on their vertices (below), and landmark detectors of
# photographs put the jaw where dlib's learned it rather than on the outline.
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
    from dataclasses import replace

    from d3dmm.fit.fitter_meta import DefaultFitterRecipe

    from .synth import synthesize
    from .train import load_training_set, train_complete_fitter

    start = time.perf_counter()
    print(f"building the default fitter (first use, about a minute): {path}", file=sys.stderr)
    config = Config()
    config.cascade = CASCADE
    config.data.identities, config.data.samples_per_identity, config.data.seed = IDENTITIES, SAMPLES_PER_IDENTITY, SEED
    # Renders as plain as the photographs' fits were measured with (benchmarks/bench_photos.py):
    # landmarks at their vertices, matte, shadowless, no albedo detail.
    config.data.landmarks, config.data.specular, config.data.shadows, config.data.albedo_detail = \
        "vertices", 0.0, False, 0.0
    model = builtin_model()
    with tempfile.TemporaryDirectory() as tmp:
        synthesize(config, tmp, n_jobs=2, model=model, progress=progress)
        samples, targets = load_training_set(tmp, progress=progress)
        # With the box corrections for photographs, as d3dmm train; not the baselines' lambdas:
        # d3dmm evaluate alone reads them (the middle of the grids without them), and fitting the
        # lambda samples with every grid value would lengthen the first use.
        fitter, _ = train_complete_fitter(model, samples, targets, config, progress=progress)
    fitter.meta = replace(fitter.meta, default_fitter=DefaultFitterRecipe(IDENTITIES, SAMPLES_PER_IDENTITY, SEED,
                                                                          "synthetic ground truth"))
    fitter.save(path)
    print(f"default fitter built in {time.perf_counter() - start:.0f} s", file=sys.stderr)
    return Fitter.load(path)
