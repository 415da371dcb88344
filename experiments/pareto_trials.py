"""Issue 31, item 4: the trials toward a learned model beside ``formation``,
each one change to a shipped recipe, measured on the validation suite only.

    python experiments/pareto_trials.py            # train what is missing, then evaluate (about 1 h)
    python experiments/pareto_trials.py --table    # the table from the kept record

Each trial is a value (:data:`TRIALS`): a shipped recipe as it was when the
trials began (``experiments/trials/bases/``) and the changes made to it. It is trained and selected as the shipped models are
(``run_experiment``: candidates chosen on validation), its model exported to
``experiments/trials/models/<name>/`` and its record to
``experiments/trials/results/<name>.json``; a trial whose record holds
exactly its configuration is not trained again. Then every trial, its base
models and ``formation`` fly the validation suite (32 scenes, keys
PRNGKey(20000 + k)); each is paired with ``formation`` on the same scenes.
Writes ``experiments/results/pareto_trials.json`` and prints the table of
docs/pareto_trials.md. The test suite is not flown here.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys

HERE = os.path.dirname(os.path.abspath(__file__))
TRIALS_DIR = os.path.join(HERE, "trials")
RECORD = os.path.join(HERE, "results", "pareto_trials.json")
VALIDATION_SCENES = 32


@dataclasses.dataclass(frozen=True)
class Trial:
    """``base``'s recipe with ``changes`` (PPOConfig fields) and, if given,
    the Gaussian policy starting at ``initial_std``."""

    name: str
    base: str
    why: str
    changes: tuple = ()
    initial_std: float | None = None

    def experiment(self):
        from jaxflock.learning.networks import MLPNetworks
        from jaxflock.results.experiment import load_experiment

        exp = load_experiment(os.path.join(TRIALS_DIR, "bases", f"{self.base}.toml"))
        ppo = dataclasses.replace(exp.ppo, **dict(self.changes))
        if self.initial_std is not None:
            net = MLPNetworks(ppo.policy_hidden_layer_sizes, ppo.value_hidden_layer_sizes, initial_std=self.initial_std)
            ppo = dataclasses.replace(ppo, network_factory=net)
        return dataclasses.replace(exp, name=self.name, ppo=ppo, source=None)


LONG = (("episode_length", 6000),)
#: every obstacle count of SPEC 6 on random fields cleared around the path, as validation's
RANDOM_FIELDS = (("training_set", "combi"), ("random_fields", True))
TRIALS = (
    Trial("hybrid_small_std0.25", "hybrid_small", "less exploration noise", initial_std=0.25),
    Trial("hybrid_small_std0.1", "hybrid_small", "less exploration noise", initial_std=0.1),
    Trial("hybrid_small_std0.03", "hybrid_small", "less exploration noise", initial_std=0.03),
    Trial("hybrid_small_ep6000", "hybrid_small", "episodes as long as validation's paths", LONG),
    Trial(
        "hybrid_small_path",
        "hybrid_small",
        "every episode a whole path from its start, as validation flies",
        (("episode_length", 8000), ("random_starts", False)),
    ),
    Trial("hybrid_small_std0.1_ep6000", "hybrid_small", "std 0.1 and long episodes", LONG, 0.1),
    Trial("hybrid_small_std0.03_ep6000", "hybrid_small", "std 0.03 and long episodes", LONG, 0.03),
    Trial(
        "hybrid_rf_std0.1_ep6000", "hybrid_small", "std 0.1, long episodes, random fields", LONG + RANDOM_FIELDS, 0.1
    ),
    Trial(
        "hybrid_rf_std0.1_ep6000_6m",
        "hybrid_small",
        "the same for a quarter of the drone-steps",
        LONG + RANDOM_FIELDS + (("num_timesteps", 6_000_000),),
        0.1,
    ),
    Trial(
        "hybrid_rf_std0.03_ep6000", "hybrid_small", "std 0.03, long episodes, random fields", LONG + RANDOM_FIELDS, 0.03
    ),
    Trial("weights_small_std0.25", "weights_small", "less exploration noise", initial_std=0.25),
    Trial("weights_small_ep6000", "weights_small", "episodes as long as validation's paths", LONG),
)
#: The shipped models the trials started from, as they were (hybrid_small's recipe is
#: now the trial this page chose; its earlier model is kept beside the trials).
BASES = {
    "hybrid_small_before": os.path.join(TRIALS_DIR, "models", "hybrid_small_before"),
    "weights_small": "weights_small",
}
#: The corner of the weight box the decentralised weights models' actions are clipped to
#: (experiments/NOTES.md): alignment, cohesion and separation at the floor, leader and
#: avoidance at 1, as a fixed rule; what learning adds beyond finding it.
CORNER = "weights:0.0001,0.0001,0.0001,1,1"


def train_missing(trials, quiet: bool) -> None:
    from jaxflock.results.experiment import run_experiment

    models, results = os.path.join(TRIALS_DIR, "models"), os.path.join(TRIALS_DIR, "results")
    for trial in trials:
        exp = trial.experiment()
        path = os.path.join(results, f"{trial.name}.json")
        if os.path.exists(path):
            with open(path) as fh:
                kept = json.load(fh)["experiment"]
            if kept == json.loads(json.dumps(exp.to_json())):
                print(f"[{trial.name}] kept ({path})", flush=True)
                continue
        run_experiment(exp, os.path.join(HERE, "runs", "trials"), models, results, quiet=quiet)


def evaluate_all(trials) -> dict:
    from jaxflock.outputs import write_json
    from jaxflock.results.evaluation import Suite, evaluate
    from jaxflock.results.policy_specs import parse_policy

    names = ["formation", CORNER, *BASES, *(t.name for t in trials)]
    specs = ["formation", CORNER, *BASES.values(), *(os.path.join(TRIALS_DIR, "models", t.name) for t in trials)]
    suite = Suite.named("validation", scenes=VALIDATION_SCENES)

    def progress(name, done, total, seconds):
        if done == total:
            print(f"  {name}: validation flown ({total:,} steps)", flush=True)

    print(f"flying {len(names)} policies on the validation suite ({VALIDATION_SCENES} scenes)", flush=True)
    policies = {n: parse_policy(s) for n, s in zip(names, specs)}
    result = evaluate(policies, suite, baseline="formation", progress=progress)
    data = result.to_json()
    data["policies"] = {p["name"]: p for p in data["policies"]}
    record = {
        "command": "python experiments/pareto_trials.py",
        "suite": data["suite"],
        "trials": [
            {"name": t.name, "base": t.base, "why": t.why, "train": t.experiment().ppo.to_json()} for t in trials
        ],
        "policies": {n: data["policies"][n] for n in names},
    }
    write_json(RECORD, record)
    return record


def table(record: dict) -> str:
    why = {t["name"]: (t["base"], t["why"]) for t in record["trials"]}
    rows = [
        "| model | change from its base | alive of 30 | removed by a drone | leader distance "
        "| alive - formation | distance - formation |",
        "|---|---|---|---|---|---|---|",
    ]
    for name, p in record["policies"].items():
        rand = p["random"]
        alive, dist = rand["alive_end"]["mean"], rand["mean_leader_distance"]["mean"]
        by_drone = rand["collisions"]["drone"]["mean"]
        pair = p.get("paired_vs_baseline")
        if pair is None:
            diffs = "(baseline) | (baseline)"
        else:
            a, d = pair["alive_end"], pair["mean_leader_distance"]
            diffs = (
                f"{a['mean']:+.2f} [{a['ci_low']:+.2f}, {a['ci_high']:+.2f}] | "
                f"{d['mean']:+.2f} [{d['ci_low']:+.2f}, {d['ci_high']:+.2f}]"
            )
        fixed = {"formation": "the six-gain rule", CORNER: "the weights models' corner, as a fixed rule"}
        change = f"{why[name][0]}: {why[name][1]}" if name in why else fixed.get(name, "shipped")
        rows.append(f"| `{name}` | {change} | {alive:.2f} | {by_drone:.2f} | {dist:.2f} | {diffs} |")
    return "\n".join(rows)


def main(argv=None) -> int:
    from jaxflock.runtime import enable_compilation_cache, quiet_cache_warnings

    quiet_cache_warnings()
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--table", action="store_true", help="print the table of the kept record and stop")
    parser.add_argument("--quiet", action="store_true")
    args = parser.parse_args(argv)
    if args.table:
        with open(RECORD) as fh:
            print(table(json.load(fh)))
        return 0
    enable_compilation_cache()
    train_missing(TRIALS, args.quiet)
    print(table(evaluate_all(TRIALS)))
    return 0


if __name__ == "__main__":
    sys.exit(main())
