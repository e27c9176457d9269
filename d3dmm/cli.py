"""The ``d3dmm`` command line.

Subcommands that generate or learn live in ``training`` and are imported inside
their handlers, so ``d3dmm`` itself imports neither ``training`` nor ``registration``.
"""

from __future__ import annotations

import argparse
import json
import sys

from ._version import __version__


def _add_config(p):
    p.add_argument("--config", metavar="FILE", help="TOML config (every key has a default)")


def _cmd_synth(args):
    from .config import load_config
    from .model_io import load_model

    config = load_config(args.config)
    data = config.data
    for key in ("identities", "samples_per_identity", "seed"):
        value = getattr(args, key)
        if value is not None:
            setattr(data, key, value)
    data.validate("command line")
    from training.synth import synthesize

    model, source = None, "builtin"
    if args.model:
        model, source = load_model(args.model, landmarks=args.landmarks, regions=args.regions), args.model
    manifest = synthesize(config, args.out, n_jobs=args.jobs, previews=args.previews or None, model=model,
                          model_source=source)
    summary = {k: manifest[k] for k in ("n_samples", "invalid_fraction_mean", "model_floor_rms_mm", "seconds")}
    summary["failures"] = len(manifest["failures"])
    print(json.dumps(summary))
    return 1 if manifest["failures"] else 0


def _cmd_model(args):
    from .config import load_config
    from .model_io import load_model, save_model_npz

    if args.model:
        model = load_model(args.model, landmarks=args.landmarks, regions=args.regions)
    else:
        from .builtin import builtin_model

        c = load_config(args.config).model
        model = builtin_model(c.seed, c.identities, c.spacing_mm, c.components or None)
    if args.out:
        save_model_npz(model, args.out)
    info = {
        "n_vertices": model.n_vertices,
        "n_triangles": int(len(model.triangles)),
        "n_components": model.n_components,
        "landmarks_defined": int(len(model.defined_landmarks)),
        "regions": {k: int(v.sum()) for k, v in sorted(model.regions.items())},
        "std_mm_first": [round(float(s), 3) for s in model.std[:5]],
        "metadata": model.metadata,
    }
    print(json.dumps(info, indent=2))
    return 0


def _cmd_register(args):
    from .config import load_config

    config = load_config(args.config)
    from registration.batch import register_dataset

    summary = register_dataset(args.data, args.out, model_path=args.model, config=config.registration,
                               n_jobs=args.jobs, scheduler=args.scheduler)
    print(json.dumps({k: v for k, v in summary.items() if k != "failures"}))
    for failure in summary["failures"]:
        print(f"failed: {failure['sample']}: {failure['error']}", file=sys.stderr)
    return 1 if summary["failed"] else 0


def build_parser():
    parser = argparse.ArgumentParser(prog="d3dmm", description="Discriminative 3D Morphable Model fitting.")
    parser.add_argument("--version", action="version", version=f"d3dmm {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("synth", help="write a synthetic depth/image data set",
                       description="Write a synthetic data set of depth/image samples with ground truth.")
    _add_config(p)
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (reruns resume)")
    p.add_argument("--model", metavar="PATH", help="model file (.npz, BFM 2009 .mat, BFM 2017 .h5); default built-in")
    p.add_argument("--landmarks", metavar="TOML", help="eos landmark mapping, for BFM files")
    p.add_argument("--regions", metavar="JSON", help="region file, optional")
    p.add_argument("--identities", type=int, help="number of identities (overrides [data])")
    p.add_argument("--samples-per-identity", type=int, dest="samples_per_identity", help="samples per identity")
    p.add_argument("--seed", type=int, help="data set seed")
    p.add_argument("--previews", action="store_true", help="also write preview PNGs")
    p.add_argument("-j", "--jobs", type=int, default=1, metavar="N", help="worker processes (default 1)")
    p.set_defaults(func=_cmd_synth)

    p = sub.add_parser("register", help="register the model onto every scan of a data set (regression targets)",
                       description="Non-rigid ICP with a 3DMM prior: one target file per sample, resumable.")
    _add_config(p)
    p.add_argument("--data", required=True, metavar="DIR", help="data set directory (manifest.json, samples/)")
    p.add_argument("--out", required=True, metavar="DIR", help="output directory (reruns resume)")
    p.add_argument("--model", metavar="PATH", help="model file; default the data set's own model.npz")
    p.add_argument("-j", "--jobs", type=int, default=1, metavar="N", help="worker processes (default 1)")
    p.add_argument("--scheduler", metavar="ADDRESS", help="Dask scheduler address: run the batch on that cluster")
    p.set_defaults(func=_cmd_register)

    p = sub.add_parser("model", help="describe or export a morphable model",
                       description="Build or load a model, print its summary, optionally save it as .npz.")
    _add_config(p)
    p.add_argument("--model", metavar="PATH", help="model file; default the built-in model of [model]")
    p.add_argument("--landmarks", metavar="TOML", help="eos landmark mapping, for BFM files")
    p.add_argument("--regions", metavar="JSON", help="region file, optional")
    p.add_argument("--out", metavar="FILE.npz", help="write the model in the d3dmm .npz format")
    p.set_defaults(func=_cmd_model)
    return parser


def main(argv=None):
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ValueError as exc:
        print(f"d3dmm {args.command}: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
