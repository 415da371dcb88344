"""A shipped recipe trained with several seeds: the spread of what it learns.

    python experiments/seeds.py hybrid_small            # seeds 0, 1, 2 (about 20 minutes on 2 cores)
    python experiments/seeds.py vector1_small --shipped  # the recipe's own seed is the shipped model

Each seed is the whole recipe (``experiments/<name>.toml`` with only its
``seed`` changed): training, the candidates, the choice on the validation
suite and the export, into ``experiments/runs/seeds/`` (not committed). With
``--shipped`` the recipe's own seed is not trained again: the shipped model
stands for it (recorded as such). Each chosen policy then runs on the validation suite (16 scenes) and on the test
suite (reference + random-32). The seed of the recipe itself, when trained, must reproduce
the shipped model bit for bit; that is checked and recorded. Writes
``experiments/results/<name>_seeds.json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))


def spread(values: list[float]) -> dict:
    return {
        "values": values,
        "mean": statistics.fmean(values),
        "sd": statistics.stdev(values) if len(values) > 1 else None,
        "min": min(values),
        "max": max(values),
    }


def same_arrays(a_dir: str, b_dir: str) -> bool:
    import numpy as np

    from jaxflock.learning.shipped import PARAMS_FILE

    with np.load(os.path.join(a_dir, PARAMS_FILE)) as a, np.load(os.path.join(b_dir, PARAMS_FILE)) as b:
        return set(a.files) == set(b.files) and all(np.array_equal(a[k], b[k]) for k in a.files)


def main(argv=None) -> int:
    from jaxflock.runtime import enable_compilation_cache, machine_info, quiet_cache_warnings

    quiet_cache_warnings()
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("name", help="a recipe in experiments/ (e.g. hybrid_small)")
    p.add_argument("--seeds", type=int, default=3)
    p.add_argument("--runs", default=os.path.join(HERE, "runs", "seeds"))
    p.add_argument("--shipped", action="store_true", help="use the shipped model for the recipe's own seed")
    args = p.parse_args(argv)
    if args.seeds < 1:
        print(f"seeds: --seeds must be at least 1, got {args.seeds}", file=sys.stderr)
        return 2
    enable_compilation_cache()
    from jaxflock.learning.shipped import MODELS_DIR, is_model_dir, load
    from jaxflock.results.evaluation import Suite, evaluate
    from jaxflock.results.experiment import load_experiment, run_experiment

    try:
        exp = load_experiment(os.path.join(HERE, f"{args.name}.toml"))
    except ValueError as err:
        print(f"seeds: error: {err}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    base_seed = exp.ppo.seed
    rows = []
    for k in range(args.seeds):
        seed = base_seed + k
        e = dataclasses.replace(exp, name=f"{exp.name}_seed{seed}", ppo=dataclasses.replace(exp.ppo, seed=seed))
        models = os.path.join(args.runs, "models")
        shipped_dir = os.path.join(MODELS_DIR, exp.name)
        if args.shipped and seed == base_seed:
            with open(os.path.join(HERE, "results", f"{exp.name}.json")) as fh:
                rec = json.load(fh)
            model_dir = shipped_dir
            print(f"[{e.name}] the shipped model (not trained again)", flush=True)
        else:
            rec = run_experiment(e, args.runs, models, os.path.join(args.runs, "records"), quiet=True)
            model_dir = os.path.join(models, e.name)
            print(f"[{e.name}] trained and chosen: {rec['chosen']['drone_steps']:,} drone-steps", flush=True)
        policy = load(model_dir)
        val = evaluate([(e.name, policy)], Suite.named("validation", scenes=16)).results[0]
        test_suite = Suite.named("test", scenes=32)
        test = evaluate([(e.name, policy)], test_suite).results[0]
        vs, ts = val.random_summary(Suite.named("validation", scenes=16)), test.random_summary(test_suite)
        ref = test.reference(test_suite)
        row = {
            "seed": seed,
            "chosen_drone_steps": rec["chosen"]["drone_steps"],
            "train_seconds": rec["train_seconds"],
            "validation": {
                "alive_end": vs["alive_end"]["mean"],
                "mean_leader_distance": vs["mean_leader_distance"]["mean"],
            },
            "test_random": {
                "alive_end": ts["alive_end"]["mean"],
                "mean_leader_distance": ts["mean_leader_distance"]["mean"],
            },
            "test_reference": {"alive_end": ref["alive_end"], "mean_leader_distance": ref["mean_leader_distance"]},
        }
        if model_dir == shipped_dir:
            row["shipped_model"] = True
        elif seed == base_seed and is_model_dir(shipped_dir):
            row["reproduces_shipped_model_bit_for_bit"] = same_arrays(model_dir, shipped_dir)
        rows.append(row)
        print(f"[{e.name}] {json.dumps({k: v for k, v in row.items() if k != 'seed'})}", flush=True)
    out = {
        "experiment": exp.name,
        "command": f"python experiments/seeds.py {exp.name} --seeds {args.seeds}"
        + (" --shipped" if args.shipped else ""),
        "machine": machine_info(),
        "seeds": rows,
        "spread": {
            f"{where}.{metric}": spread([r[where][metric] for r in rows])
            for where in ("validation", "test_random", "test_reference")
            for metric in ("alive_end", "mean_leader_distance")
        },
        "seconds": time.perf_counter() - t0,
    }
    path = os.path.join(HERE, "results", f"{exp.name}_seeds.json")
    with open(path, "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"wrote {path} ({out['seconds'] / 60:.0f} min)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
