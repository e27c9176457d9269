"""Synthetic data generation: throughput on both cores, defect fractions, model floor.

Prints one JSON object as its last line:
``samples_per_s`` (2 workers), ``samples_per_s_1_worker``, ``invalid_fraction_mean``,
``invalid_fraction_min``/``max``, ``hard_invalid_fraction_mean``, ``model_floor_rms_mm``.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
from pathlib import Path

import numpy as np

from d3dmm.io.builtin import builtin_model
from d3dmm.training.config import Config
from d3dmm.training.synth import synthesize


def run(n_identities, per, jobs, out, defects="typical"):
    c = Config()
    c.data.identities, c.data.samples_per_identity, c.data.defects = n_identities, per, defects
    start = time.perf_counter()
    manifest = synthesize(c, out, n_jobs=jobs, model=builtin_model(), progress=False)
    elapsed = time.perf_counter() - start
    return manifest, manifest["n_samples"] / elapsed


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="fewer samples (under a minute)")
    args = parser.parse_args()
    n_ids = 20 if args.quick else 100
    builtin_model()  # build or load the cached model outside the timed runs
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        m2, rate2 = run(n_ids, 3, 2, tmp / "j2")
        _, rate1 = run(n_ids // 2, 3, 1, tmp / "j1")
        hard, _ = run(max(4, n_ids // 5), 3, 2, tmp / "hard", defects="hard")
    fractions = [s["invalid_fraction"] for s in m2["samples"]]
    result = {
        "samples": m2["n_samples"],
        "samples_per_s": round(rate2, 2),
        "samples_per_s_1_worker": round(rate1, 2),
        "invalid_fraction_mean": round(float(np.mean(fractions)), 4),
        "invalid_fraction_min": round(float(np.min(fractions)), 4),
        "invalid_fraction_max": round(float(np.max(fractions)), 4),
        "hard_invalid_fraction_mean": round(hard["invalid_fraction_mean"], 4),
        "model_floor_rms_mm": round(m2["model_floor_rms_mm"], 4),
    }
    print(json.dumps(result))


if __name__ == "__main__":
    main()
