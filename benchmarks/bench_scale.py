"""Training at scale: the fitter's training time and peak memory by number of augmented samples.

Synthesises one pool of training images (3 per identity), then trains a fitter
(``train_fitter`` with the default ``[cascade]``, so above ``stream_above`` samples the
cascade streams; the images left in their files, ``load_training_set(hold_images=False)``)
on the first images of it for each size, each size in its own process so that its peak
resident memory is its own. ``--quick``: 1302 (434 images x 3 augmentations), 3255 (651 x 5)
and 6510 (1302 x 5) augmented samples; full: 10000 (2000 x 5) and 100000 (20000 x 5).

Prints one JSON object as its last line: ``samples`` (the sizes), ``peak_mb`` and
``train_s`` (the sample count, a string, to the training process's peak RSS in MB and its
whole training time in seconds: detector, starts and cascade), ``cascade_s`` (the cascade
alone), ``cpu_s`` (the training's processor seconds over all its threads; on a loaded
machine the BLAS threads' waiting inflates it: run with one BLAS thread to compare),
``samples_per_s``, ``streamed``, ``stages_kept``, ``held_out_error`` (the cascade's last
held-out error per size), ``per_sample_ratio`` (per-sample training time of the largest size
over the one before it: whole, cascade alone and processor time), ``synth_s`` and the bars.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

SIZES = {"quick": [(434, 3), (651, 5), (1302, 5)], "full": [(2000, 5), (20000, 5)]}
PER_IDENTITY = 3
# Bars: peak MB of the named size, and the largest per-sample time over the one before it.
BARS = {"quick": {"peak_mb": ("6510", 3072), "per_sample_ratio": 1.25},
        "full": {"peak_mb": ("100000", 8192), "per_sample_ratio": 1.2, "train_s": ("100000", 1800)}}


def subset(pool, images, out):
    """A data set of the pool's first ``images`` samples (whole identities): its manifest, and links."""
    manifest = json.loads((pool / "manifest.json").read_text())
    manifest["samples"] = manifest["samples"][:images]
    manifest["n_samples"] = images
    manifest["n_identities"] = len({s["identity"] for s in manifest["samples"]})
    out.mkdir(parents=True)
    for name in ("samples", "model.npz"):
        os.symlink(pool / name, out / name)
    (out / "manifest.json").write_text(json.dumps(manifest))
    return out


def child(data, augmentations):
    """Train on ``data`` in this process; print its time and peak memory as JSON."""
    from d3dmm.io.builtin import builtin_model
    from d3dmm.training.config import CascadeConfig
    from d3dmm.training.train import load_training_set, train_fitter

    model = builtin_model()
    samples, targets = load_training_set(data, progress=False, hold_images=False)  # pixels left in the files
    t, cpu = time.perf_counter(), time.process_time()
    fitter, report = train_fitter(model, samples, targets, CascadeConfig(augmentations=augmentations), progress=False)
    total, cpu = time.perf_counter() - t, time.process_time() - cpu
    print(json.dumps({"samples": report["augmented_samples"], "train_s": total, "cascade_s": report["cascade_seconds"],
                      "cpu_s": cpu,
                      "peak_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0,
                      "stages_kept": len(fitter.cascade.stages),
                      "held_out_error": report["cascade_stage_errors"][-1]["held_out"],
                      "streamed": report["augmented_samples"] > CascadeConfig().stream_above}))


def main():
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--quick", action="store_true", help="1302, 3255 and 6510 samples (within 15 minutes)")
    parser.add_argument("--child", nargs=2, metavar=("DATA", "AUGMENTATIONS"), help=argparse.SUPPRESS)
    parser.add_argument("--scratch", default=None,
                        help="where the synthetic data goes (default: a temporary directory)")
    args = parser.parse_args()
    if args.child:
        return child(args.child[0], int(args.child[1]))
    mode = "quick" if args.quick else "full"
    sizes = SIZES[mode]
    from d3dmm.io.builtin import builtin_model
    from d3dmm.training.config import Config
    from d3dmm.training.synth import synthesize

    out = {"mode": mode, "samples": [], "peak_mb": {}, "train_s": {}, "cascade_s": {}, "cpu_s": {}, "samples_per_s": {},
           "streamed": {}, "stages_kept": {}, "held_out_error": {}}
    with tempfile.TemporaryDirectory(dir=args.scratch) as tmp:
        tmp = Path(tmp)
        c = Config()
        c.data.identities, c.data.samples_per_identity, c.data.seed = sizes[-1][0] // PER_IDENTITY, PER_IDENTITY, 21
        t = time.perf_counter()
        synthesize(c, tmp / "pool", model=builtin_model(), n_jobs=len(os.sched_getaffinity(0)), progress=False)
        out["synth_s"] = round(time.perf_counter() - t, 1)
        for images, augmentations in sizes:
            data = subset(tmp / "pool", images, tmp / f"set{images}")
            run = subprocess.run([sys.executable, __file__, "--child", str(data), str(augmentations)],
                                 capture_output=True, text=True)
            if run.returncode:
                sys.stderr.write(run.stderr)
                raise SystemExit(f"bench_scale: training {images} images x {augmentations} failed")
            r = json.loads(run.stdout.strip().splitlines()[-1])
            key = str(r["samples"])
            out["samples"].append(r["samples"])
            out["peak_mb"][key] = round(r["peak_mb"], 1)
            out["train_s"][key] = round(r["train_s"], 2)
            out["cascade_s"][key] = round(r["cascade_s"], 2)
            out["cpu_s"][key] = round(r["cpu_s"], 2)
            out["samples_per_s"][key] = round(r["samples"] / r["train_s"], 2)
            for name in ("streamed", "stages_kept", "held_out_error"):
                out[name][key] = r[name]
    a, b = (str(n) for n in out["samples"][-2:])
    per = {k: (out[k][b] / int(b)) / (out[k][a] / int(a)) for k in ("train_s", "cascade_s", "cpu_s")}
    out["per_sample_ratio"] = {k: round(v, 3) for k, v in per.items()}
    bars = BARS[mode]
    size, most = bars["peak_mb"]
    ratio = bars["per_sample_ratio"]
    out["bars"] = {f"peak_mb[{size}] <= {most}": out["peak_mb"].get(size, float("inf")) <= most,
                   f"per_sample_ratio.train_s <= {ratio}": per["train_s"] <= ratio}
    if "train_s" in bars:
        size, most = bars["train_s"]
        out["bars"][f"train_s[{size}] <= {most}"] = out["train_s"].get(size, float("inf")) <= most
    print(json.dumps(out))


if __name__ == "__main__":
    main()
