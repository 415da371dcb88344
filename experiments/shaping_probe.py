"""A first probe for issue 23: does a comfort-radius penalty pull movement vector I closer?

    python experiments/shaping_probe.py                  # K = 2, comfort 6: 2 runs x 16 M drone-steps (about 4 minutes)
    python experiments/shaping_probe.py --k 0.5          # writes shaping_probe_k0.5.json

Trains movement vector I on set ``small`` (the ``vector1_small`` recipe's
hyperparameters, seed 0) twice for the same drone-steps: with SPEC 5's reward,
and with SPEC 5's reward less ``K`` per unit of leader distance beyond
``COMFORT`` (removed drones keep SPEC 5's penalties). Both are scored on the
validation suite (16 scenes, whole paths) with SPEC 5's metrics, never the test
suite. Writes ``experiments/results/shaping_probe.json``. A probe, not a
shipped model: one seed, a third of vector1_small's budget.
"""

from __future__ import annotations

import json
import os
import sys
import time

HERE = os.path.dirname(os.path.abspath(__file__))
COMFORT, K = 6.0, 2.0
STEPS = 16_000_000


def comfort_reward(before, after, kinds, params):  # K and COMFORT as set by main()
    import jax.numpy as jnp

    from jaxflock.learning.rewards import spec5_reward

    dist = jnp.sqrt(jnp.sum((after.pos - after.pos[0]) ** 2, axis=-1))
    penalty = K * jnp.maximum(dist - COMFORT, 0.0)
    return spec5_reward(before, after, kinds, params) - jnp.where(kinds == 0, penalty, 0.0)


def main(argv=None) -> int:
    import argparse
    import tempfile

    global K, COMFORT
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--k", type=float, default=K, help="penalty per unit of leader distance beyond --comfort")
    ap.add_argument("--comfort", type=float, default=COMFORT, help="comfort radius (units)")
    args = ap.parse_args(argv)
    K, COMFORT = args.k, args.comfort

    import jaxflock
    from jaxflock.learning.ppo import PPOConfig
    from jaxflock.learning.rewards import register_reward
    from jaxflock.learning.run import train
    from jaxflock.results import evaluation
    from jaxflock.results.experiment import selection_score
    from jaxflock.runtime import machine_info

    register_reward(f"comfort{COMFORT:g}_k{K:g}", comfort_reward)
    base = dict(approach="vector1", training_set="small", num_envs=64, batch_size=32, num_minibatches=4, seed=0)
    runs = {
        "spec5": PPOConfig(num_timesteps=STEPS, **base),
        "comfort": PPOConfig(num_timesteps=STEPS, reward=comfort_reward, **base),
    }
    suite = evaluation.Suite.named("validation", scenes=16)
    out = {"machine": machine_info(), "comfort": COMFORT, "k": K, "drone_steps": STEPS, "runs": {}}
    with tempfile.TemporaryDirectory() as tmp:
        policies = []
        for name, cfg in runs.items():
            t0 = time.perf_counter()
            train(cfg, os.path.join(tmp, name), quiet=True)
            print(f"{name}: trained in {time.perf_counter() - t0:.0f}s", file=sys.stderr, flush=True)
            policies.append((name, jaxflock.load_policy(os.path.join(tmp, name))))
        ev = evaluation.evaluate(policies, suite, baseline="spec5")
    for p in ev.to_json()["policies"]:
        rand = p["random"]
        out["runs"][p["name"]] = {
            "alive_end": rand["alive_end"],
            "mean_leader_distance": rand["mean_leader_distance"],
            "score": selection_score(rand["alive_end"]["mean"], rand["mean_leader_distance"]["mean"]),
            "paired_vs_spec5": p["paired_vs_baseline"],
        }
        print(p["name"], json.dumps(out["runs"][p["name"]], default=str)[:300])
    suffix = "" if (K, COMFORT) == (2.0, 6.0) else f"_k{K:g}" + ("" if COMFORT == 6.0 else f"_c{COMFORT:g}")
    path = os.path.join(HERE, "results", f"shaping_probe{suffix}.json")
    with open(path, "w") as fh:
        json.dump(out, fh, indent=1)
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
