"""Evaluation suites (SPEC 6.1): policies run on fixed sets of scenes, with
95 % confidence intervals, and paired comparisons on the same scenes.

One run on one scene is a single draw from a chaotic system, so every number
this project reports comes from a suite:

- ``test``: the reference layout (the paper's starts and 750 obstacles) on
  path ``test``, plus ``scenes`` random scenes. Random scene k has random
  drone starts in the start box and a random field of ``obstacles`` obstacles
  cleared around the path, both drawn from ``PRNGKey(10_000 + k)``.
- ``validation``: no reference scene; random scene k flies training path
  ``TRAIN_PATHS[k % 3]`` through a random field from ``PRNGKey(20_000 + k)``.
  For model selection: the test suite is run once per final model.

Training never draws from these keys: training derives every key by
splitting ``PRNGKey(seed)`` with ``seed < 10_000`` (the CLI enforces it), so
no training key equals a suite key.

Intervals are Student t intervals of the mean over the random scenes
(``n - 1`` degrees of freedom). "A beats B" means the 95 % interval of the
per-scene differences A - B lies above zero (SPEC 6.1).

All policies of one evaluation run on the same scenes; each policy is one
vmapped rollout over all of them (:class:`jaxflock.task.env.FlockEnv`).
"""

from __future__ import annotations

import dataclasses
import time
from typing import Callable, Mapping, Sequence

import numpy as np

from .. import checks
from ..sim.dynamics import KIND_NAMES
from ..sim.paths import TRAIN_PATHS, LeaderPath
from ..sim.rules import DEFAULT, Rules, check_rules
from ..sim.scene import MAX_TRAINING_SEED, SUITE_KEY_BASE, Scene, check_count  # noqa: F401 (re-exported)
from .paper import PAPER_TABLE2, describe_rules, paper_figures, paper_note  # noqa: F401 (re-exported)
from .policy_specs import parse_policy  # noqa: F401 (re-exported)
from .statistics import mean_ci, paired, verdict  # noqa: F401 (the suite's statistics, used and re-exported)

#: Key streams of the suites: random scene k is drawn from PRNGKey(base + k).
KEY_BASE = SUITE_KEY_BASE
#: Random scenes of a suite by default (SPEC 6.1's random-32).
DEFAULT_SCENES = 32
#: Metrics with an interval, in table order.
METRICS = ("alive_end", "mean_leader_distance", "steps")
REMOVAL_KINDS = tuple(KIND_NAMES[1:])
CI_METHOD = "Student t, 95 %, over the random scenes"


# ===================================================================== suites
@dataclasses.dataclass(frozen=True)
class Suite:
    """A fixed set of scenes every policy of an evaluation runs on.

    Attributes:
      name: ``test`` or ``validation`` (fixes the key stream and default paths).
      paths: leader paths; random scene k flies ``paths[k % len(paths)]``,
        the reference scene ``paths[0]``.
      obstacles: obstacles per field (random fields: drawn, then cleared
        around the scene's path).
      scenes: number of random scenes.
      reference: include the reference layout as an extra first scene.
      n_drones: swarm size N.
    """

    name: str = "test"
    paths: tuple = ("test",)
    obstacles: int = 750
    scenes: int = DEFAULT_SCENES
    reference: bool = True
    n_drones: int = 30

    def __post_init__(self):
        if self.name not in KEY_BASE:
            raise ValueError(f"unknown suite {self.name!r}: use one of {', '.join(KEY_BASE)}")
        check_count("obstacles", self.obstacles)
        check_count("scenes", self.scenes, minimum=1)
        check_count("n_drones", self.n_drones, minimum=2)
        if isinstance(self.paths, (str, LeaderPath)):  # one path, not a string's characters
            object.__setattr__(self, "paths", (self.paths,))
        if not isinstance(self.paths, (tuple, list)) or not self.paths:
            raise ValueError(f"a suite needs a tuple of one or more paths, got {self.paths!r}"[:200])
        object.__setattr__(self, "paths", tuple(self.paths))
        checks.boolean("reference", self.reference)

    @classmethod
    def named(
        cls,
        name: str = "test",
        path=None,
        obstacles: int | None = None,
        scenes: int = DEFAULT_SCENES,
        n_drones: int = 30,
    ) -> "Suite":
        """The ``test`` or ``validation`` suite, optionally on another path
        (a name, file or :class:`LeaderPath`) or obstacle count."""
        if name not in KEY_BASE:
            raise ValueError(f"unknown suite {name!r}: use one of {', '.join(KEY_BASE)}")
        paths = ("test",) if name == "test" else tuple(TRAIN_PATHS)
        if path is not None:
            paths = (LeaderPath.load(path),)
        return cls(
            name=name,
            paths=paths,
            obstacles=750 if obstacles is None else obstacles,
            scenes=scenes,
            reference=name == "test",
            n_drones=n_drones,
        )

    @property
    def key_base(self) -> int:
        return KEY_BASE[self.name]

    def scene_keys(self) -> list[int | None]:
        """The PRNG seed of every scene (None: the reference layout)."""
        return ([None] if self.reference else []) + [self.key_base + k for k in range(self.scenes)]

    def build(self) -> tuple[list[Scene], list[LeaderPath]]:
        """Every scene and its path, the reference first (if any)."""
        import jax

        loaded = [LeaderPath.load(p) for p in self.paths]
        scenes, paths = [], []
        if self.reference:
            scenes.append(Scene.reference(self.obstacles, n_drones=self.n_drones))
            paths.append(loaded[0])
        for k in range(self.scenes):
            path = loaded[k % len(loaded)]
            scenes.append(
                Scene.random(
                    jax.random.PRNGKey(self.key_base + k),
                    self.obstacles,
                    n_drones=self.n_drones,
                    clear_path=path.trajectory(),
                )
            )
            paths.append(path)
        return scenes, paths

    def describe(self) -> dict:
        names = [p if isinstance(p, str) else p.name for p in self.paths]
        return {
            "name": self.name,
            "paths": names,
            "obstacles": self.obstacles,
            "scenes": self.scenes,
            "reference": self.reference,
            "n_drones": self.n_drones,
            "key_stream": f"random scene k: jax.random.PRNGKey({self.key_base} + k), k = 0..{self.scenes - 1}",
            "ci": CI_METHOD,
        }


# ================================================================ evaluation
@dataclasses.dataclass
class PolicyResult:
    """One policy on a suite.

    ``per_scene`` holds one dict per scene (reference first), with
    ``scene`` ("reference" or the key), ``alive_end``, ``mean_leader_distance``,
    ``steps`` and ``collisions``. ``alive`` and ``leader_distance`` are
    per-step arrays [S, E] over all scenes (NaN where no member is alive).
    """

    name: str
    per_scene: list[dict]
    alive: np.ndarray
    leader_distance: np.ndarray
    update_ms: float | None
    seconds: float

    def reference(self, suite: Suite) -> dict | None:
        return self.per_scene[0] if suite.reference else None

    def random(self, suite: Suite) -> list[dict]:
        return self.per_scene[1:] if suite.reference else self.per_scene

    def random_summary(self, suite: Suite) -> dict:
        rows = self.random(suite)
        out = {m: mean_ci([r[m] for r in rows]) for m in METRICS}
        out["collisions"] = {k: mean_ci([r["collisions"][k] for r in rows]) for k in REMOVAL_KINDS}
        return out


@dataclasses.dataclass
class Evaluation:
    suite: Suite
    results: list[PolicyResult]
    baseline: str | None
    n_drones: int
    step_kernel: bool = False
    rules: Rules = DEFAULT

    def result(self, name: str) -> PolicyResult:
        for r in self.results:
            if r.name == name:
                return r
        raise KeyError(name)

    def paired_vs_baseline(self, name: str) -> dict | None:
        if self.baseline is None or name == self.baseline:
            return None
        a, b = self.result(name).random(self.suite), self.result(self.baseline).random(self.suite)
        out = {"baseline": self.baseline}
        for m in ("alive_end", "mean_leader_distance"):
            out[m] = paired([r[m] for r in a], [r[m] for r in b])
        return out

    def to_json(self) -> dict:
        policies = []
        for r in self.results:
            ref = r.reference(self.suite)
            policies.append(
                {
                    "name": r.name,
                    "reference": None
                    if ref is None
                    else {k: ref[k] for k in ("alive_end", "mean_leader_distance", "steps", "collisions")},
                    "random": r.random_summary(self.suite),
                    "paired_vs_baseline": self.paired_vs_baseline(r.name),
                    "paper_table2": (
                        dict(zip(("alive_end", "update_ms", "mean_leader_distance"), paper_figures(r.name)))
                        if paper_figures(r.name)
                        else None
                    ),
                    "update_ms_per_drone": r.update_ms,
                    "seconds": r.seconds,
                    "per_scene": r.per_scene,
                }
            )
        return {
            "suite": self.suite.describe(),
            "scenes": self.suite.scenes,
            "n_drones": self.n_drones,
            "baseline": self.baseline,
            "step_kernel": self.step_kernel,
            "rules": self.rules.as_dict(),
            "policies": policies,
        }

    # ------------------------------------------------------------------ table
    def table(self) -> str:
        """One plain-text table, every policy a column."""
        s = self.suite
        k = s.scenes
        rand = f"random-{k}"
        summaries = [r.random_summary(s) for r in self.results]
        rows: list[tuple[str, list[str]]] = []

        def ci_text(c, digits):
            if c["mean"] is None:
                return "-"
            if c["ci_low"] is None:
                return f"{c['mean']:.{digits}f}"
            return f"{c['mean']:.{digits}f} [{c['ci_low']:.{digits}f}, {c['ci_high']:.{digits}f}]"

        def ref_text(v, digits):
            return "-" if v is None else f"{v:.{digits}f}"

        labels = {
            "alive_end": f"alive at end (of {self.n_drones})",
            "mean_leader_distance": "mean leader distance",
            "steps": "steps flown",
        }
        digits = {"alive_end": 1, "mean_leader_distance": 2, "steps": 0}
        for m in METRICS:
            if s.reference:
                rows.append(
                    (
                        f"{labels[m]}, reference",
                        [ref_text(r.per_scene[0][m], 0 if m != "mean_leader_distance" else 2) for r in self.results],
                    )
                )
            rows.append((f"{labels[m]}, {rand}", [ci_text(x[m], digits[m]) for x in summaries]))
        for kind in REMOVAL_KINDS:
            rows.append((f"removed by {kind}, {rand}", [ci_text(x["collisions"][kind], 1) for x in summaries]))
        if self.rules.leader == "exposed":
            lost = [sum(bool(x.get("leader_removed")) for x in r.random(s)) for r in self.results]
            rows.append((f"leader removed, episodes of {rand}", [str(v) for v in lost]))
        papers = [paper_figures(r.name) for r in self.results]
        paper_rows = any(papers) and s.name == "test" and s.n_drones == 30
        if paper_rows:
            rows.append(("paper Table 2: alive at end", ["-" if p is None else str(p[0]) for p in papers]))
            rows.append(("paper Table 2: leader distance", ["-" if p is None else f"{p[2]:.2f}" for p in papers]))
        if self.baseline is not None:
            for m in ("alive_end", "mean_leader_distance"):
                cells = []
                for r in self.results:
                    p = self.paired_vs_baseline(r.name)
                    cells.append("(baseline)" if p is None else f"{ci_text(p[m], digits[m])} {p[m]['verdict']}")
                rows.append((f"paired vs {self.baseline}: {labels[m].split(' (')[0]}", cells))
        names = [r.name for r in self.results]
        w0 = max(len(r[0]) for r in rows)
        widths = [max(len(n), *(len(r[1][i]) for r in rows)) for i, n in enumerate(names)]
        paths = ",".join(s.describe()["paths"])
        head = (
            f"suite {s.name}: path {paths}, {s.obstacles} obstacles, {self.n_drones} drones, "
            f"{'reference + ' if s.reference else ''}{rand} (keys PRNGKey({s.key_base} + k)); "
            f"[95 % CI, Student t]"
        )
        lines = [head, "  ".join([" " * w0] + [n.rjust(w) for n, w in zip(names, widths)])]
        for label, cells in rows:
            lines.append("  ".join([label.ljust(w0)] + [c.rjust(w) for c, w in zip(cells, widths)]))
        lines.append(f"rules: {self.rules.name} ({describe_rules(self.rules)})")
        if paper_rows:
            lines.append(paper_note(self.rules))
        return "\n".join(lines)


def _per_scene(run, keys: list[int | None]) -> list[dict]:
    out = []
    for key, e in zip(keys, run.per_env()):
        out.append(
            {
                "scene": "reference" if key is None else key,
                "alive_end": e["alive_end"],
                "mean_leader_distance": e["mean_leader_distance"],
                "steps": e["steps"],
                "collisions": e["collisions"],
                "leader_removed": e["leader_removed"],
            }
        )
    return out


def evaluate(
    policies: Sequence[tuple[str, object]],
    suite: Suite | None = None,
    baseline: str | None = None,
    steps: int | None = None,
    seed: int = 0,
    progress: Callable[[str, int, int, float], None] | None = None,
    step_kernel: bool = False,
    rules: Rules = DEFAULT,
) -> Evaluation:
    """Run every policy on every scene of ``suite`` (one vmapped rollout each).

    Args:
      policies: (name, policy) pairs, e.g. ``[("boids:4", BoidsPolicy.option(4))]``,
        or a dict of them (name -> policy).
      suite: a :class:`Suite` or a suite's name (``"test"``, ``"validation"``);
        default ``Suite.named("test")``.
      baseline: a name of ``policies``; the others are compared with it, paired.
      steps: stop every rollout after this many steps (default: whole paths).
      seed: key of stochastic policies.
      progress: ``progress(name, done, total, seconds)`` after each chunk.
      step_kernel: step with the CPU step kernel (:mod:`jaxflock.native.kernels`;
        recorded in the result).
      rules: the rule set (:class:`~jaxflock.sim.rules.Rules`; recorded).
    """
    import jax

    from ..task.env import FlockEnv

    if suite is None or isinstance(suite, str):
        suite = Suite.named("test" if suite is None else suite)
    if not isinstance(suite, Suite):
        raise ValueError(f"suite must be a Suite or a suite's name, got {type(suite).__name__}")
    seed = checks.seed("seed", seed)
    rules = check_rules(rules)
    if isinstance(policies, Mapping):
        policies = list(policies.items())
    policies = list(policies)
    for item in policies:
        if not (isinstance(item, (tuple, list)) and len(item) == 2 and isinstance(item[0], str)):
            raise ValueError(f"policies must be (name, policy) pairs or a dict name -> policy, got {item!r}"[:200])
    names = [n for n, _ in policies]
    if not names:
        raise ValueError("no policies to evaluate")
    if len(set(names)) != len(names):
        raise ValueError(f"policy names must differ, got {names}")
    if baseline is not None and baseline not in names:
        raise ValueError(f"baseline {baseline!r} is not among the policies {names}")
    scenes, paths = suite.build()
    env = FlockEnv(scenes, paths, step_kernel=step_kernel, rules=rules)
    keys = suite.scene_keys()
    results = []
    for name, policy in policies:
        t0 = time.perf_counter()
        cb = None if progress is None else (lambda d, t, s, _n=name: progress(_n, d, t, s))
        run = env.rollout(policy, steps=steps, key=jax.random.PRNGKey(seed), progress=cb)
        m = run.metrics
        dist = np.where(m["members_alive"] > 0, m["leader_distance"], np.nan).astype(np.float64)
        ms = run.update_ms_per_step()
        results.append(
            PolicyResult(
                name=name,
                per_scene=_per_scene(run, keys),
                alive=m["alive"].astype(np.float64),
                leader_distance=dist,
                update_ms=float(np.nanmean(ms)) if np.isfinite(ms).any() else None,
                seconds=time.perf_counter() - t0,
            )
        )
    return Evaluation(suite, results, baseline, env.n_drones, step_kernel, rules)
