"""Experiments as files: one TOML file fixes a model's training and selection.

``experiments/<name>.toml``::

    name = "weights_small"            # optional; default the file name
    [train]                           # PPOConfig fields (brax names)
    approach = "weights"
    training_set = "small"
    num_timesteps = 12_000_000
    seed = 0
    [selection]
    candidates = 4                    # policies kept along training: after each quarter
    validation_scenes = 16            # random scenes of the validation suite

Training is cut into ``candidates`` equal segments (each a resume of the
last, so the run equals one uninterrupted run bit for bit); the policy after
each segment is a candidate. Every candidate is evaluated on the
*validation* suite (random fields on the three training paths, keys
``PRNGKey(20000 + k)``), never on the test suite, and the one with the best
:func:`selection_score` is exported as the model.
"""

from __future__ import annotations

import dataclasses
import os
import tomllib

from ..learning.networks import recorded_mlp
from ..learning.ppo import PPOConfig

#: The mean leader distance (units) the selection score tolerates for free.
TARGET_DISTANCE = 8.0
SELECTION_KEYS = {"candidates", "validation_scenes", "validation_steps", "checkpoint_every"}


@dataclasses.dataclass(frozen=True)
class Experiment:
    """One model's recipe: its PPO configuration and how it is selected."""

    name: str
    ppo: PPOConfig
    candidates: int = 4
    validation_scenes: int = 16
    checkpoint_every: int = 10
    validation_steps: int | None = None
    source: str | None = None

    def __post_init__(self):
        for field in ("candidates", "validation_scenes", "checkpoint_every", "validation_steps"):
            v = getattr(self, field)
            if v is None and field == "validation_steps":
                continue
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"{self._where()}: selection.{field} must be a positive integer, got {v!r}")
        if self.ppo.trainer == "brax" and self.candidates != 1:
            raise ValueError(
                f"{self._where()}: {self.ppo.approach.name!r} trains through brax's ppo.train, which "
                "cannot resume: set selection.candidates = 1"
            )
        if not self.name or os.sep in self.name or self.name.startswith("."):
            raise ValueError(f"{self._where()}: name {self.name!r} must be a plain file name")

    def _where(self) -> str:
        return f"experiment {self.source or self.name!r}"

    def segment_steps(self) -> list[int]:
        """``num_timesteps`` at each segment's end (the last is the config's).

        Ends fall on multiples of ``checkpoint_every`` iterations where they
        can, so every segment runs the programs of an uninterrupted run."""
        per_it, iters, k = self.ppo.drone_steps_per_iteration, self.ppo.num_iterations, self.checkpoint_every
        ends = set()
        for c in range(1, self.candidates + 1):
            end = iters * c // self.candidates
            end = end if c == self.candidates else max(k, end // k * k)
            ends.add(min(end, iters))
        return [e * per_it for e in sorted(ends)]

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "train": self.ppo.to_json(),
            "selection": {
                "candidates": self.candidates,
                "validation_scenes": self.validation_scenes,
                "validation_steps": self.validation_steps,
                "checkpoint_every": self.checkpoint_every,
            },
        }


def load_experiment(path: str) -> Experiment:
    """Read ``path`` (TOML); every error names the file and the key."""
    if os.path.exists(path) and not os.path.isdir(path) and not os.path.isfile(path):
        raise ValueError(f"experiment file {path!r} is not a regular file")
    try:
        with open(path, "rb") as fh:
            data = tomllib.load(fh)
    except FileNotFoundError:
        raise ValueError(f"experiment file {path!r} does not exist") from None
    except IsADirectoryError:
        raise ValueError(f"experiment file {path!r} is a directory") from None
    except OSError as err:
        raise ValueError(f"experiment file {path!r} is unreadable ({err.strerror})") from None
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as err:
        raise ValueError(f"experiment file {path!r} is not valid TOML ({err})") from None
    unknown = set(data) - {"name", "train", "selection"}
    if unknown:
        raise ValueError(
            f"experiment file {path!r}: unknown top-level keys {sorted(unknown)} (use name, [train], [selection])"
        )
    train = data.get("train")
    if not isinstance(train, dict) or "approach" not in train:
        raise ValueError(f"experiment file {path!r} needs a [train] table with at least 'approach'")
    selection = data.get("selection", {})
    if not isinstance(selection, dict):
        raise ValueError(f"experiment file {path!r}: 'selection' must be a table")
    bad = set(selection) - SELECTION_KEYS
    if bad:
        raise ValueError(
            f"experiment file {path!r}: unknown [selection] keys {sorted(bad)} "
            f"(use {', '.join(sorted(SELECTION_KEYS))})"
        )
    train = dict(train)
    network = train.pop("network", None)  # as a record names it: "mlp:silu:gaussian:std=0.5"
    if network is not None:
        sizes = [train.get(f"{k}_hidden_layer_sizes", (64, 64)) for k in ("policy", "value")]
        try:
            mlp = recorded_mlp(network, *sizes) if isinstance(network, str) else None
        except ValueError as err:
            raise ValueError(f"experiment file {path!r}: {err}") from None
        if mlp is None:
            raise ValueError(
                f"experiment file {path!r}: network {network!r} is not an MLP record "
                "(mlp:ACTIVATION[:gaussian|tanh][:std=S], e.g. mlp:silu:gaussian:std=0.5)"
            )
    known = set(PPOConfig.setting_names())
    bad = set(train) - known
    if bad:
        raise ValueError(
            f"experiment file {path!r}: unknown [train] keys {sorted(bad)} "
            f"(PPOConfig fields and network: {', '.join(sorted(known))})"
        )
    if network is not None:
        train["network_factory"] = mlp
    try:
        ppo = PPOConfig(**train)
    except (TypeError, ValueError) as err:
        raise ValueError(f"experiment file {path!r}: {err}") from None
    name = data.get("name", os.path.splitext(os.path.basename(path))[0])
    if not isinstance(name, str):
        raise ValueError(f"experiment file {path!r}: name must be a string, got {name!r}")
    return Experiment(name=name, ppo=ppo, source=path, **selection)


def selection_score(alive_mean: float, distance_mean: float) -> float:
    """Validation score of a candidate: mean survivors, less one drone per
    unit of mean leader distance beyond :data:`TARGET_DISTANCE` (a flock that
    survives by trailing far behind the leader is not following it)."""
    return float(alive_mean) - max(0.0, float(distance_mean) - TARGET_DISTANCE)


#: How :func:`choose` reads the candidates, as the records state it.
SELECTION_RULE = "mean survivors - max(0, mean leader distance - 8); a tie goes to the closer"


def choose(rows: list[dict]) -> int:
    """The index of the chosen candidate among ``rows`` (each with ``score``,
    ``mean_leader_distance`` and ``drone_steps``): the best score; among equal
    scores the smaller mean leader distance (the score is blind below 8 units,
    where flocks that keep every drone differ only in how closely they follow);
    then the later candidate (rows without ``drone_steps``, rules, keep their order)."""

    def distance(row) -> float:
        d = row["mean_leader_distance"]
        d = d.get("mean") if isinstance(d, dict) else d
        return float("inf") if d is None else float(d)

    return max(range(len(rows)), key=lambda i: (rows[i]["score"], -distance(rows[i]), rows[i].get("drone_steps", 0)))


# ================================================================== running
def run_experiment(
    exp: Experiment, runs_root: str, models_dir: str, results_dir: str | None = None, quiet: bool = False, stream=None
) -> dict:
    """Train ``exp`` (resuming whatever part is already in ``runs_root``),
    select its candidate on the validation suite and export the model to
    ``models_dir/<name>``; returns (and writes to ``results_dir/<name>.json``,
    with the run's ``metrics.csv`` beside it) the training and selection record.
    """
    import json
    import shutil
    import sys
    import time

    from ..learning import checkpoint, shipped
    from ..learning.run import METRICS_FILE, config_json, is_run_dir, train
    from ..outputs import write_json
    from .evaluation import Suite, evaluate

    stream = stream or sys.stderr
    root = os.path.join(runs_root, exp.name)
    run_dir = os.path.join(root, "run")  # the training run; candidates/<drone-steps>/ beside it
    cand_root = os.path.join(root, "candidates")
    if os.path.isdir(run_dir) and is_run_dir(run_dir):
        saved = _read_json(os.path.join(root, "experiment.json"))
        if saved is None or saved.get("train") != json.loads(json.dumps(exp.ppo.to_json())):
            raise ValueError(f"{root!r} holds another run than experiment {exp.name!r}: remove it first")
    os.makedirs(root, exist_ok=True)
    write_json(os.path.join(root, "experiment.json"), exp.to_json())
    seconds_file = os.path.join(root, "train_seconds.json")
    spent = _read_json(seconds_file) or {}
    candidates = []
    for end in exp.segment_steps():
        cand = os.path.join(cand_root, str(end))
        if not shipped.is_model_dir(cand):
            cfg = dataclasses.replace(exp.ppo, num_timesteps=end)
            resume = cfg.trainer == "jaxflock" and checkpoint.has_checkpoint(run_dir)
            if resume and checkpoint.load_config(run_dir)[1] > cfg.num_iterations:
                raise ValueError(
                    f"{run_dir!r} has trained past {end:,} drone-steps, a candidate of experiment "
                    f"{exp.name!r}: remove it (train_all.py --retrain) to train it again"
                )
            if not quiet:
                stream.write(f"[{exp.name}] training to {end:,} drone-steps{' (resumed)' if resume else ''}\n")
            t0 = time.perf_counter()
            train(
                cfg,
                run_dir,
                resume=resume,
                overwrite=not resume,
                checkpoint_every=exp.checkpoint_every,
                quiet=quiet,
                stream=stream,
            )
            spent[str(end)] = time.perf_counter() - t0
            write_json(seconds_file, spent)
            shipped.export(
                checkpoint.load_policy(run_dir), config_json(cfg, _trainer(cfg)), cand, meta={"drone_steps": end}
            )
        candidates.append((end, cand))
    suite = Suite.named("validation", scenes=exp.validation_scenes)
    if not quiet:
        stream.write(
            f"[{exp.name}] selecting among {len(candidates)} candidates on the validation suite "
            f"({exp.validation_scenes} scenes)\n"
        )
    t0 = time.perf_counter()
    ev = evaluate(
        [(str(end), shipped.load_model_dir(c)) for end, c in candidates],
        suite,
        steps=exp.validation_steps,
        rules=exp.ppo.rules,
    )
    rows = []
    for (end, _), res in zip(candidates, ev.results):
        summary = res.random_summary(suite)
        alive, dist = summary["alive_end"], summary["mean_leader_distance"]
        rows.append(
            {
                "drone_steps": end,
                "alive_end": alive,
                "mean_leader_distance": dist,
                "score": selection_score(alive["mean"], dist["mean"] if dist["mean"] is not None else 1e9),
            }
        )
    best = choose(rows)
    record = {
        "name": exp.name,
        "experiment": exp.to_json(),
        "train_seconds": sum(spent.values()),
        "drone_steps": candidates[-1][0],
        "validation": {
            "suite": suite.describe(),
            "steps": exp.validation_steps,
            "seconds": time.perf_counter() - t0,
            "score": SELECTION_RULE,
            "candidates": rows,
        },
        "chosen": {"drone_steps": rows[best]["drone_steps"], "score": rows[best]["score"]},
    }
    chosen_dir = candidates[best][1]
    out = os.path.join(models_dir, exp.name)
    if os.path.isdir(out):
        shutil.rmtree(out)
    shutil.copytree(chosen_dir, out)  # the candidate is already an exported model: add how it was chosen
    write_json(
        os.path.join(out, shipped.MODEL_FILE),
        {
            **shipped.read_meta(chosen_dir),
            "name": exp.name,
            "drone_steps": rows[best]["drone_steps"],
            "selected_by": "validation suite score " + record["validation"]["score"],
            "validation": rows[best],
        },
    )
    if results_dir is not None:
        os.makedirs(results_dir, exist_ok=True)
        write_json(os.path.join(results_dir, f"{exp.name}.json"), record)
        if os.path.exists(os.path.join(run_dir, METRICS_FILE)):
            shutil.copyfile(os.path.join(run_dir, METRICS_FILE), os.path.join(results_dir, f"{exp.name}_metrics.csv"))
    if not quiet:
        stream.write(
            f"[{exp.name}] chose the policy after {rows[best]['drone_steps']:,} drone-steps "
            f"(validation score {rows[best]['score']:.2f}); exported to {out}\n"
        )
    return record


def _read_json(path: str):
    import json

    try:
        with open(path) as fh:
            return json.load(fh)
    except (OSError, ValueError):
        return None


def _trainer(cfg: PPOConfig) -> str:
    return cfg.trainer
