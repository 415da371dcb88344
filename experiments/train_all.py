"""Train, select and export every shipped model.

    python experiments/train_all.py                    # all 15, resuming what is done
    python experiments/train_all.py weights_small vector1_big

Each model is one file ``experiments/<name>.toml`` (see
``jaxflock.results.experiment``). Training runs go to ``experiments/runs/``
(not committed; rerunning resumes them), the selected policy of each model to
``jaxflock/data/models/<name>/`` and its training and validation record to
``experiments/results/<name>.json`` (with ``<name>_metrics.csv``). A model
whose record and export already exist is skipped unless ``--retrain``.

    python experiments/train_all.py --spread vector1_small --seeds 3 --steps 8e6

trains one experiment's configuration with several seeds side by side
(``jaxflock train --seeds``) for learning curves with their spread, into
``experiments/results/seeds/`` (``metrics.csv``, ``about.json``).
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def main(argv=None) -> int:
    from jaxflock.runtime import enable_compilation_cache, quiet_cache_warnings

    quiet_cache_warnings()  # before jax loads
    from jaxflock.learning.shipped import MODELS_DIR, SHIPPED_NAMES, is_model_dir
    from jaxflock.results.experiment import load_experiment, run_experiment

    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("names", nargs="*", help=f"models to train (default all: {', '.join(SHIPPED_NAMES)})")
    p.add_argument("--runs", default=os.path.join(HERE, "runs"), help="training run directories")
    p.add_argument("--models", default=MODELS_DIR, help="where the selected models are exported")
    p.add_argument("--results", default=os.path.join(HERE, "results"), help="training and selection records")
    p.add_argument("--retrain", action="store_true", help="train again from scratch (deletes the runs)")
    p.add_argument("--quiet", action="store_true")
    p.add_argument("--spread", default=None, metavar="NAME", help="train NAME with several seeds instead")
    p.add_argument("--seeds", type=int, default=3, help="seeds of --spread (default 3)")
    p.add_argument("--steps", type=float, default=8e6, help="drone-steps per seed of --spread (default 8e6)")
    args = p.parse_args(argv)
    enable_compilation_cache()
    if args.spread:
        return spread(args)
    names = args.names or list(SHIPPED_NAMES)
    try:
        experiments = [load_experiment(os.path.join(HERE, f"{n}.toml")) for n in names]
    except ValueError as err:
        print(f"train_all: error: {err}", file=sys.stderr)
        return 2
    t_all = time.perf_counter()
    for exp in experiments:
        record = os.path.join(args.results, f"{exp.name}.json")
        if args.retrain:
            shutil.rmtree(os.path.join(args.runs, exp.name), ignore_errors=True)
        elif os.path.exists(record) and is_model_dir(os.path.join(args.models, exp.name)):
            print(f"[{exp.name}] done already ({record}); --retrain to train it again", flush=True)
            continue
        t0 = time.perf_counter()
        out = run_experiment(exp, args.runs, args.models, args.results, quiet=args.quiet)
        print(
            f"[{exp.name}] {out['drone_steps']:,} drone-steps, {out['train_seconds']:.0f} s training, "
            f"{time.perf_counter() - t0:.0f} s in all",
            flush=True,
        )
    print(f"all done in {time.perf_counter() - t_all:.0f} s", flush=True)
    return 0


def spread(args) -> int:
    import dataclasses
    import json

    from jaxflock.learning.run import train
    from jaxflock.results.experiment import load_experiment

    exp = load_experiment(os.path.join(HERE, f"{args.spread}.toml"))
    cfg = dataclasses.replace(exp.ppo, num_timesteps=int(args.steps))
    run_dir = os.path.join(args.runs, f"seeds_{exp.name}")
    t0 = time.perf_counter()
    train(cfg, run_dir, overwrite=True, seeds=args.seeds, checkpoint_every=exp.checkpoint_every, quiet=args.quiet)
    out = os.path.join(args.results, "seeds")
    os.makedirs(out, exist_ok=True)
    shutil.copyfile(os.path.join(run_dir, "metrics.csv"), os.path.join(out, "metrics.csv"))
    about = {
        "experiment": exp.name,
        "seeds": list(range(cfg.seed, cfg.seed + args.seeds)),
        "drone_steps_per_seed": cfg.num_iterations * cfg.drone_steps_per_iteration,
        "seconds": time.perf_counter() - t0,
        "command": f"python experiments/train_all.py --spread {exp.name} --seeds {args.seeds} --steps {args.steps:g}",
    }
    with open(os.path.join(out, "about.json"), "w") as fh:
        json.dump(about, fh, indent=1)
    print(f"[{exp.name}] {args.seeds} seeds in {about['seconds']:.0f} s; wrote {out}/metrics.csv", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
