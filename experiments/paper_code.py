"""Differential test: the paper's own code (``felixgriebel/ML_Improved_flocking_for_dronesa``) against
jaxflock's paper rule set, from identical states. What it does and what it found: docs/paper_code.md.

    python experiments/paper_code.py --paper-code /work/paper_code               # everything
    python experiments/paper_code.py --paper-code DIR --draws 0 --steps 400    # step by step only
    python experiments/paper_code.py --paper-code DIR --rules paper --draws 16 --options 1,2,3,4 --out DIR

The paper's ``Environment`` runs headless, imported from ``--paper-code`` (none of its code is
copied here), stepped by its own ``run()``; a stand-in for ``p.stepSimulation`` records it between
steps. *Fixes* (:data:`FIXES`) each remove one quirk of its world without touching its code.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import hashlib
import importlib
import json
import math
import os
import pathlib
import sys
import time
import types

import numpy as np

SPEED, RADIUS, QUERY = 0.1, 5.0, 1e-4
SINK = 9.8 / 240**2  # what one stepSimulation moves a resting body under the paper's gravity (units)
#: The fixes: each removes one quirk of the paper's world, touching none of its code.
FIXES = {
    "velocity": "drones start with v = speed * d, not (1, 1, 0)",
    "gravity": "g = 0: bodies not yet reset in a step do not sink 0.00017 per step",
    "push": "drone bodies take no contact impulses (collision filter 0; broadphase boxes unchanged, measured)",
    "skip": "the collided drones its end-of-step loop skips are removed too",
    "avoid-drones": "its avoidance query does not return drone bodies",
    "avoid-floor": "its avoidance query does not return the two floor bodies",
    "static-boxes": "its contact query sees obstacle and floor boxes without the 0.02 each stepSimulation adds",
}
KIND = {"none": 0, "floor": 1, "obstacle": 2, "drone": 3}
PLOTS = ("plot_columns_adjacent_no_space", "plot_time_series_with_avg", "plot_leader_dist")


class _Stop(Exception):
    pass


def _patched(module, **replaced):
    """A copy of ``module`` with some functions replaced (installed as a paper module's ``p``)."""
    copy = types.ModuleType(module.__name__)
    copy.__dict__.update(vars(module), **replaced)
    return copy


# --------------------------------------------------------------- the paper's code
def load_paper(paper_dir: str):
    """The paper's ``main_orig`` module imported from ``paper_dir``. Its training and plotting
    imports (and ``leader_print.py``, unpublished: .gitignore) are stubbed only while it imports,
    so no other code (or test) later finds a stub ``stable_baselines3``."""
    paper_dir = os.path.abspath(paper_dir)
    if not os.path.isfile(os.path.join(paper_dir, "main_orig.py")):
        raise FileNotFoundError(f"{paper_dir} has no main_orig.py: not a checkout of the paper's code")
    if "main_orig" not in sys.modules:
        stubs = {"stable_baselines3": {"PPO": None}, "visualize_tests": {n: lambda *a, **k: None for n in PLOTS}}
        if not os.path.isfile(os.path.join(paper_dir, "leader_print.py")):
            stubs["leader_print"] = {"meteorite": [], "print3": []}
        saved = {name: sys.modules.get(name) for name in stubs}
        for name, attrs in stubs.items():
            sys.modules[name] = types.ModuleType(name)
            sys.modules[name].__dict__.update(attrs)
        sys.path.insert(0, paper_dir)
        try:
            importlib.import_module("main_orig")
        finally:
            sys.path.remove(paper_dir)
            for name, module in saved.items():
                if module is None:
                    del sys.modules[name]
                else:
                    sys.modules[name] = module
    main = sys.modules["main_orig"]
    if os.path.dirname(os.path.abspath(main.__file__)) != paper_dir:
        raise RuntimeError(f"main_orig is already imported from {main.__file__}, not from {paper_dir}")
    return main


def paper_run(paper_dir, starts, weights, codes, steps, fixes=(), trace_steps=(), obstacles=750) -> dict:
    """The paper's ``Environment.run()`` for ``steps`` steps, recorded.

    Args:
      starts: [N, 3] start positions (units), row 0 the leader; weights: [5] alignment,
        cohesion, separation, leader-following, avoidance; codes: leader action codes 0..4;
      fixes: names from :data:`FIXES`; trace_steps: steps whose member updates are traced.
    Returns:
      ``pos``/``dir`` [S+1, N, 3], ``alive`` (not collided) and ``listed`` (in its drone list)
      [S+1, N], ``kind`` [S+1, N] int8 (jaxflock's codes, at the removal step), ``yaw``/``pitch``
      [S+1] (rad), ``found`` {(t, i): what its contact query returned}, ``trace`` {(t, i): see
      :func:`_trace`}, ``steps`` (S, fewer if its leader was removed). Row t is after step t.
    """
    import pybullet

    if set(fixes) - set(FIXES):
        raise ValueError(f"unknown fixes {sorted(set(fixes) - set(FIXES))}: use {', '.join(FIXES)}")
    main, vanilla = load_paper(paper_dir), sys.modules["drone_vanilla"]
    with contextlib.chdir(paper_dir):  # the drone mesh is "./object/triangle.obj"
        env = main.Environment(numdro=len(starts), drone_version=0, numberObjects=obstacles, graphical=False)
    drones = list(env.drones)
    body = {env.plane_id: ("plane", -1), env.fixed_objects[0]: ("floor box", -1)}
    body.update({b: ("obstacle", k) for k, b in enumerate(env.fixed_objects[1:])})
    body.update({d.drone_id: ("drone", i) for i, d in enumerate(drones)})
    for i, d in enumerate(drones):
        if not np.array_equal(d.position, starts[i]):  # the reference starts are its own draws
            d.position = np.array(starts[i], dtype=float)
            pybullet.resetBasePositionAndOrientation(d.drone_id, d.position.tolist(), [0.0, 0.0, 0.0, 1.0])
        d.matchingfactor, d.centeringfactor, d.seperationfactor, d.followfactor, d.avoidancefactor = map(float, weights)
        if "velocity" in fixes:
            d.velocity = d.speed * d.direction
        if "push" in fixes:  # no contact response; the broadphase boxes stay as they were (measured)
            pybullet.setCollisionFilterGroupMask(d.drone_id, -1, 0, 0)
    drones[0].leaderbp = [int(c) for c in codes]
    if "gravity" in fixes:
        pybullet.setGravity(0, 0, 0)
    hidden = {d.drone_id for d in drones} if "avoid-drones" in fixes else set()
    hidden |= {env.plane_id, env.fixed_objects[0]} if "avoid-floor" in fixes else set()

    def overlapping(lo, hi):
        found = pybullet.getOverlappingObjects(lo, hi) or []
        if hi[0] - lo[0] > 1.0:  # the avoidance query (cube of R)
            return [f for f in found if f[0] not in hidden]
        if "static-boxes" in fixes:  # the contact query (cube of 1e-4): static boxes as getAABB has them
            centre = np.add(lo, QUERY)
            return [f for f in found if body[f[0]][0] == "drone" or _outside(pybullet.getAABB(f[0]), centre) <= QUERY]
        return found

    n, clock = len(drones), {"t": 0}
    rec = {k: np.full((steps + 1, n, 3), np.nan) for k in ("pos", "dir")}
    rec.update(alive=np.zeros((steps + 1, n), bool), listed=np.zeros((steps + 1, n), bool))
    rec.update(yaw=np.zeros(steps + 1), pitch=np.zeros(steps + 1), kind=np.zeros((steps + 1, n), np.int8))
    rec.update(found={}, trace={})

    def record(t):
        listed = {id(d) for d in env.drones}
        for i, d in enumerate(drones):
            rec["pos"][t, i], rec["dir"][t, i] = d.position, d.direction
            rec["alive"][t, i], rec["listed"][t, i] = not d.is_collided, id(d) in listed
        rec["yaw"][t], rec["pitch"][t] = drones[0].yaw, drones[0].pitch

    def step_hook():
        t = clock["t"]
        if "skip" in fixes:  # what its removal loop skipped goes before anything else happens
            for d in [d for d in env.drones if d.is_collided]:
                env.drones.remove(d)
                pybullet.removeBody(d.drone_id)
        record(t)
        if t >= steps:
            raise _Stop
        clock["t"] = t + 1
        pybullet.stepSimulation()

    def watch(i, d):
        contact, avoid = d.collision_detected, d.calculate_avoidance_vector

        def collision_detected(others):
            reason = contact(others)
            if reason:
                p = np.asarray(d.position, dtype=float)
                hits = []  # each body, and how far the centre lies outside its getAABB (the box without growth)
                for b, _ in overlapping(*_cube(p, QUERY)):
                    hits += [[*body[b], _outside(pybullet.getAABB(b), p)]] if b != d.drone_id else []
                names = {h[0] for h in hits}
                kind = "floor" if p[2] < QUERY else "drone" if reason == 2 or "drone" in names else None
                kind = kind or ("obstacle" if "obstacle" in names else "floor")
                rec["kind"][clock["t"], i] = KIND[kind]
                rec["found"][(clock["t"], i)] = {"reason": int(reason), "at": p.tolist(), "bodies": hits}
            return reason

        def calculate_avoidance_vector():
            if clock["t"] in trace_steps:
                rec["trace"][(clock["t"], i)] = _trace(d, drones, env.drones, body, overlapping)
            return avoid()

        d.collision_detected, d.calculate_avoidance_vector = collision_detected, calculate_avoidance_vector

    for i, d in enumerate(drones):
        watch(i, d)
    main.p = _patched(pybullet, stepSimulation=step_hook)
    vanilla.p = _patched(pybullet, getOverlappingObjects=overlapping)
    try:
        env.run()
        record(clock["t"])  # run() ended by itself: its leader was removed
    except _Stop:
        pass
    finally:
        main.p = vanilla.p = pybullet
        if pybullet.isConnected():
            pybullet.disconnect()
    s = clock["t"]
    return dict({k: (v[: s + 1] if isinstance(v, np.ndarray) else v) for k, v in rec.items()}, steps=s)


def _cube(p, half):
    return (np.asarray(p) - half).tolist(), (np.asarray(p) + half).tolist()


def _outside(box, p) -> float:
    """How far point ``p`` [3] lies outside the box (lo [3], hi [3]) along its farthest axis (units; <= 0 inside)."""
    return float(np.max(np.maximum(np.asarray(box[0]) - p, np.asarray(p) - box[1])))


def _trace(d, drones, listed, body, overlapping) -> dict:
    """What member ``d`` steers from as its update sees it: ``avoidance``, the bodies of its sum
    (base within R; a drone's ``drift`` [3] is its body's base minus its own position, units);
    ``neighbours`` (indices); ``stale_velocity``: its alignment differs from one with v = speed * d."""
    import pybullet

    p, bodies = np.asarray(d.position, dtype=float), []
    for b, _ in overlapping(*_cube(p, RADIUS)) or []:
        base = np.array(pybullet.getBasePositionAndOrientation(b)[0])
        dist = float(np.linalg.norm(p - base))
        if b != d.drone_id and dist < RADIUS:
            kind, k = body[b]
            entry = {"body": kind, "index": k, "distance": dist}
            if kind == "drone":
                entry.update(drift=(base - drones[k].position).tolist(), collided=bool(drones[k].is_collided))
            bodies.append(entry)
    index = {o.drone_id: k for k, o in enumerate(drones)}
    near = [index[b] for b, *_ in d.get_closest_drones(listed)]
    ali = lambda v, own: np.mean(v, axis=0) - own  # noqa: E731
    paper = ali([drones[k].velocity for k in near], d.velocity) if near else 0.0
    fixed = ali([drones[k].speed * drones[k].direction for k in near], d.speed * d.direction) if near else 0.0
    return {"avoidance": bodies, "neighbours": near, "stale_velocity": bool(np.abs(paper - fixed).max() > 1e-12)}


# ------------------------------------------------------------------- jaxflock
def x64():
    """float64 for everything built and run inside (as jaxflock's own float64 tests)."""
    import jax

    return jax.enable_x64(True)


def jax_env(starts, rules, obstacles=750):
    """A :class:`jaxflock.FlockEnv` on the reference field with these starts [N, 3] (build it in
    :func:`x64`); row 0 is the ``test`` path's start, so the swarm is not translated."""
    import jaxflock

    ref = jaxflock.Scene.reference(obstacles, n_drones=len(starts))
    scene = jaxflock.Scene(np.asarray(starts, float), ref.centres, ref.radii, ref.world, name="paper-code")
    return jaxflock.FlockEnv(scene, "test", rules=jaxflock.Rules.parse(rules) if isinstance(rules, str) else rules)


_MAKE_STATE = None


def paper_state(env, run: dict, t: int):
    """jaxflock's state for the paper's state after step t (to start or re-synchronise)."""
    global _MAKE_STATE
    import jax

    from jaxflock.sim import dynamics

    _MAKE_STATE = _MAKE_STATE or jax.jit(dynamics.make_state)
    alive = run["alive"][t]
    removed_at = np.where(alive, -1, np.argmax(~run["alive"][: t + 1], axis=0) - 1).astype(np.int32)
    kind = np.where(alive, 0, run["kind"][: t + 1].max(axis=0)).astype(np.int8)
    pos, dirs = np.nan_to_num(run["pos"][t]), np.nan_to_num(run["dir"][t])
    return _MAKE_STATE(env.params, pos, dirs, alive, run["yaw"][t], run["pitch"][t], t, removed_at, kind)


def first_difference(paper: dict, jax: dict, tol: float = 1e-9):
    """The lowest-index drone where one step of the engines differs (drones update in index order,
    so it holds the cause), or None. ``paper``/``jax``: ``pos`` [N, 3] (units), ``dir`` [N, 3],
    ``alive`` [N], ``kind`` [N] after the step; ``tol`` bounds position and direction errors."""
    for i in range(len(paper["alive"])):
        what = None
        if bool(paper["alive"][i]) != bool(jax["alive"][i]):
            what = "alive"
        elif int(paper["kind"][i]) != int(jax["kind"][i]):
            what = "kind"
        elif paper["alive"][i] and max(np.abs(paper[k][i] - jax[k][i]).max() for k in ("pos", "dir")) > tol:
            what = "position"
        if what:
            values = lambda s: {k: np.asarray(s[k][i]).tolist() for k in ("pos", "dir", "alive", "kind")}  # noqa: E731
            err = float(np.abs(paper["pos"][i] - jax["pos"][i]).max())
            return {"drone": i, "what": what, "error": err, "paper": values(paper), "jaxflock": values(jax)}
    return None


def lockstep(env, policy, run: dict, tol=1e-9, window=None, max_events=1) -> dict:
    """jaxflock stepped beside a recorded paper run, from its step-0 state.

    Without ``window`` it stops at the first difference; with one it restarts from the paper's
    state after each difference and every ``window`` steps (rounding then never grows near
    ``tol``), up to ``max_events``. Returns ``events`` (step, drone, what, error, both values),
    ``agreed_steps`` (before the first) and ``max_error`` (units, over the agreeing steps).
    """
    state, events, worst, agreed = paper_state(env, run, 0), [], 0.0, None
    for t in range(1, run["steps"] + 1):
        state, kinds = env.step(state, policy)
        got = {"pos": np.asarray(state.pos), "dir": np.asarray(state.dir), "alive": np.asarray(state.alive)}
        want = {k: run[k][t] for k in ("pos", "dir", "alive", "kind")}
        diff = first_difference(want, dict(got, kind=np.asarray(kinds)), tol)
        if diff is None:
            both = want["alive"] & got["alive"]
            worst = max(worst, float(np.abs(want["pos"][both] - got["pos"][both]).max(initial=0.0)))
        else:
            events.append(dict(diff, step=t))
            agreed = t - 1 if agreed is None else agreed
            if window is None or len(events) >= max_events:
                break
        if diff is not None or (window and t % window == 0):
            state = paper_state(env, run, t)
    return {"events": events, "agreed_steps": run["steps"] if agreed is None else agreed, "max_error": worst}


def diagnose(event: dict, run: dict, rules) -> list[str]:
    """Why the paper's update of the event's drone differs, from ``run`` traced at that step: the
    fixes (:data:`FIXES`) whose quirk was at work (``static-boxes``: its contact found a static body
    only by the 0.02 every stepSimulation adds to each box), else ``contact`` or ``rounding``."""
    t, i = event["step"], event["drone"]
    info, hints = run["trace"].get((t, i), {}), []
    bodies = info.get("avoidance", [])
    drones = [b for b in bodies if b["body"] == "drone"]
    stale = lambda k: not run["alive"][t - 1, k] and run["listed"][t - 1, k]  # noqa: E731
    take = getattr(rules, "avoidance", "obstacles")  # a rule set from before the switch took obstacles only
    drift = [np.asarray(b["drift"]) for b in drones if not b["collided"] and take != "obstacles"]
    checks = {
        "velocity": info.get("stale_velocity"),  # (1, 1, 0): a drone not yet updated at step 1
        "skip": any(map(stale, info.get("neighbours", []))) or any(stale(b["index"]) for b in drones),
        "avoid-drones": bool(drones) and take == "obstacles",
        "avoid-floor": any(b["body"] in ("plane", "floor box") for b in bodies) and take != "bodies",
        "gravity": any(np.abs(v - [0, 0, -SINK]).max() < 1e-12 for v in drift),
        "push": any(np.abs(v).max() > 0 and np.abs(v - [0, 0, -SINK]).max() > 1e-12 for v in drift),
        "static-boxes": any(
            b[0] != "drone" and b[2] > 0 for b in (run["found"].get((t, i)) or {}).get("bodies", [])
        ),  # fmt: skip
    }
    hints = [name for name, hit in checks.items() if hit]
    if event["what"] in ("alive", "kind") and not hints:
        hints.append("contact")
    if not hints and event["error"] < 1e-6:  # float64 rounding grown by the chaos (e-fold in ~20 steps)
        hints.append("rounding")
    return hints


def ladder(paper_dir, starts, option, codes, steps, rules, tol=1e-9, window=50, rung_steps=1000, max_events=40):
    """Step by step from ``starts``: rungs of up to ``rung_steps`` steps, each adding the fixes
    that explain its first difference; then passes of re-synchronised windows over ``steps``,
    each adding the fixes its differences call for, until one calls for none."""
    import jaxflock
    from jaxflock.task.policies import BOIDS_OPTIONS

    rules = jaxflock.Rules.parse(rules) if isinstance(rules, str) else rules
    weights, policy, fixes, rungs, passes = BOIDS_OPTIONS[option], jaxflock.BoidsPolicy.option(option), [], [], []

    def explained(found, fixes):
        at = {e["step"] for e in found["events"]}
        if not at:
            return dict(found, fixes=list(fixes)), []
        traced = paper_run(paper_dir, starts, weights, codes, max(at), fixes, trace_steps=at)
        for e in found["events"]:
            e["hints"] = diagnose(e, traced, rules)
            e["paper_update"] = traced["trace"].get((e["step"], e["drone"]))
            e["paper_contact"] = traced["found"].get((e["step"], e["drone"]))
        new = sorted({h for e in found["events"] for h in e["hints"] if h in FIXES} - set(fixes))
        return dict(found, fixes=list(fixes)), new

    with x64():
        env = jax_env(starts, rules)
        for length, store, win in ((min(steps, rung_steps), rungs, None), (steps, passes, window)):
            while True:
                run = paper_run(paper_dir, starts, weights, codes, length, fixes)
                found, new = explained(lockstep(env, policy, run, tol, win, max_events), fixes)
                store.append(dict(found, steps=run["steps"]))
                if not new:
                    break
                fixes = fixes + new
    return {"option": option, "rules": rules.as_dict(), "rungs": rungs, "windows": passes}


# -------------------------------------------------------------- distributions
def member_starts(draw: int, n=30) -> np.ndarray:
    """[N, 3] starts. Draw 0: the reference starts; draw k: members uniform in the start box from
    ``RandomState(k)``, x, y, z per drone as the paper drew them; the leader at the path start."""
    import jaxflock

    starts = jaxflock.Scene.reference(0, n_drones=n).starts.copy()
    rng = np.random.RandomState(draw)
    for i in range(1, n if draw else 1):
        starts[i] = [rng.uniform(-10, 10), rng.uniform(-10, 10), rng.uniform(5, 10)]
    return starts


def welch(a, b) -> dict:
    """Mean of ``a`` minus mean of ``b`` (two samples) with Welch's t 95 % interval."""
    from scipy import stats

    a, b = np.asarray(a, float), np.asarray(b, float)
    va, vb = a.var(ddof=1) / len(a), b.var(ddof=1) / len(b)
    dof = (va + vb) ** 2 / (va**2 / (len(a) - 1) + vb**2 / (len(b) - 1)) if va + vb > 0 else 1.0
    d, h = a.mean() - b.mean(), stats.t.ppf(0.975, dof) * math.sqrt(va + vb)
    return {"diff": float(d), "lo": float(d - h), "hi": float(d + h)}


def wilson(k: int, n: int, z=1.959964) -> tuple[float, float]:
    """Wilson score 95 % interval of the proportion k / n."""
    p, d = k / n, 1 + z * z / n
    c, h = (p + z * z / (2 * n)) / d, z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return max(0.0, c - h), min(1.0, c + h)


def newcombe(k1, n1, k2, n2) -> dict:
    """k1/n1 - k2/n2 with Newcombe's hybrid score 95 % interval (built from Wilson's)."""
    p1, p2 = k1 / n1, k2 / n2
    (l1, u1), (l2, u2) = wilson(k1, n1), wilson(k2, n2)
    return {"diff": p1 - p2, "lo": p1 - p2 - math.hypot(p1 - l1, u2 - p2), "hi": p1 - p2 + math.hypot(u1 - p1, p2 - l2)}


def distributions(paper_dir, draws, options, codes, steps, rules, fixes=(), log=print) -> dict:
    """Per option and start draw, both engines over ``steps``: survivors at the end (of N, the
    leader included; the paper's: drones not collided, ``listed`` its own count) and leader loss."""
    import jaxflock
    from jaxflock.sim import dynamics
    from jaxflock.task.policies import BOIDS_OPTIONS

    rules = jaxflock.Rules.parse(rules) if isinstance(rules, str) else rules
    table = {}
    with x64():
        env = jax_env(member_starts(0), rules)  # one compiled program: a start draw is a start state
        for option in options:
            rows = []
            for draw in draws:
                starts = member_starts(draw)
                start = dynamics.make_state(env.params, starts, np.tile([1.0, 0, 0], (len(starts), 1)),
                                            np.ones(len(starts), bool), 0.0, 0.0, 0)  # fmt: skip
                final = env.rollout(jaxflock.BoidsPolicy.option(option), steps=steps, state=start).final_state
                t0, alive = time.perf_counter(), np.asarray(final.alive)
                run = paper_run(paper_dir, starts, BOIDS_OPTIONS[option], codes, steps, fixes)
                paper = {"alive": int(run["alive"][-1].sum()), "listed": int(run["listed"][-1].sum()),
                         "leader_lost": bool(not run["alive"][-1, 0]), "steps": run["steps"],
                         "skipped_steps": int((run["listed"] & ~run["alive"]).any(axis=1).sum()),
                         "seconds": time.perf_counter() - t0}  # fmt: skip
                jax = {"alive": int(alive.sum()), "leader_lost": bool(not alive[0]), "steps": int(final.t)}
                rows.append({"draw": draw, "paper": paper, "jaxflock": jax})
                log(f"option {option} draw {draw}: paper {paper} jaxflock {jax}")
            table[option] = summarise(rows)
    return {"rules": rules.as_dict(), "paper_fixes": list(fixes), "draws": list(draws), "steps": steps,
            "options": table}  # fmt: skip


def summarise(rows) -> dict:
    """Per engine: survivors' mean and t interval, leader losses and Wilson's interval; the
    differences (paper minus jaxflock): Welch's for survivors, Newcombe's for the loss rate."""
    from jaxflock.results.statistics import mean_ci, paired

    n, out = len(rows), {"rows": rows}
    for e in ("paper", "jaxflock"):
        lost = sum(r[e]["leader_lost"] for r in rows)
        out[e] = {"survivors": mean_ci([r[e]["alive"] for r in rows]), "leader_lost": lost,
                  "loss_interval": wilson(lost, n)}  # fmt: skip
    a, b = ([r[e]["alive"] for r in rows] for e in ("paper", "jaxflock"))
    out["survivors_diff"] = welch(a, b) if n > 1 else None
    out["survivors_paired"] = paired(a, b)  # the same start draws in both engines
    out["loss_diff"] = newcombe(out["paper"]["leader_lost"], n, out["jaxflock"]["leader_lost"], n)
    return out


def table(dist) -> str:
    """The distributions as a plain-text table."""
    lines = ["option | paper alive [95%]   | jaxflock alive [95%] | paper - jaxflock [Welch] | leader lost p, j [diff]"]
    cell = lambda x: f"{x['mean']:5.2f} [{x['ci_low'] or 0:5.2f}, {x['ci_high'] or 0:5.2f}]"  # noqa: E731
    for option, s in dist["options"].items():
        d, n, ld = s["survivors_diff"] or {"diff": 0, "lo": 0, "hi": 0}, len(s["rows"]), s["loss_diff"]
        lines.append(
            f"{option:>6} | {cell(s['paper']['survivors'])} | {cell(s['jaxflock']['survivors'])}  | "
            f"{d['diff']:+5.2f} [{d['lo']:+5.2f}, {d['hi']:+5.2f}]    | {s['paper']['leader_lost']}/{n}, "
            f"{s['jaxflock']['leader_lost']}/{n} [{ld['lo']:+.2f}, {ld['hi']:+.2f}]"
        )
    return "\n".join(lines)


def source_digest() -> str:
    """sha256 (12 hex) of jaxflock's sources as they are now: the package changes under edits."""
    root = pathlib.Path(__file__).resolve().parent.parent / "jaxflock"
    h = hashlib.sha256()
    for f in sorted(root.rglob("*.py")):
        h.update(f.relative_to(root).as_posix().encode() + f.read_bytes())
    return h.hexdigest()[:12]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--paper-code", required=True, help="checkout of felixgriebel/ML_Improved_flocking_for_dronesa")
    parser.add_argument("--rules", default="paper", help="jaxflock's rule set (jaxflock.Rules.parse)")
    parser.add_argument("--draws", type=int, default=16, help="member-start draws for the distributions (0: none)")
    parser.add_argument("--options", default="1,2,3,4", help="boids options, comma-separated")
    parser.add_argument("--steps", type=int, default=None, help="steps of the test path (default: all)")
    parser.add_argument("--ladder", default=None, help="options stepped side by side (default: --options; none: skip)")
    parser.add_argument("--paper-fixes", default="", help="fixes for the paper's world in the distributions")
    parser.add_argument("--tol", type=float, default=1e-9, help="position and direction tolerance (units)")
    parser.add_argument("--window", type=int, default=50, help="re-synchronise every W steps after the rungs")
    parser.add_argument("--rung-steps", type=int, default=1000, help="steps of each rung")
    parser.add_argument("--out", default="runs/paper_code", help="folder for report.json")
    args = parser.parse_args(argv)
    import jax

    jax.config.update("jax_enable_x64", True)
    import jaxflock
    from jaxflock.sim.paths import load_path

    rules, codes = jaxflock.Rules.parse(args.rules), load_path("test").codes
    steps = min(args.steps or len(codes), len(codes))
    options = [int(o) for o in args.options.split(",")]
    stepped = [] if args.ladder == "none" else [int(o) for o in (args.ladder or args.options).split(",")]
    report = {"rules": rules.as_dict(), "rule_fields": [f.name for f in dataclasses.fields(jaxflock.Rules)],
              "jaxflock_sources": source_digest(), "steps": steps, "ladder": []}  # fmt: skip
    for option in stepped:
        t0 = time.perf_counter()
        found = ladder(args.paper_code, member_starts(0), option, codes, steps, rules, args.tol, args.window,
                       args.rung_steps)  # fmt: skip
        report["ladder"].append(dict(found, seconds=time.perf_counter() - t0))
        for part, r in [(part, r) for part in ("rungs", "windows") for r in found[part]]:
            shown = ", ".join(f"{e['step']}/{e['drone']} {e['what']} {'+'.join(e['hints'])}" for e in r["events"][:8])
            print(f"option {option} {part:<7} fixes {','.join(r['fixes']) or '-':<28} agreed {r['agreed_steps']:>5}"
                  f" of {r['steps']}; {len(r['events'])} differences: {shown}", flush=True)  # fmt: skip
    if args.draws:
        fixes = [f for f in args.paper_fixes.split(",") if f]
        log = lambda m: print(m, file=sys.stderr, flush=True)  # noqa: E731
        dist = distributions(args.paper_code, range(1, args.draws + 1), options, codes, steps, rules, fixes, log)
        report["distributions"] = dist
        print(table(dist))
    os.makedirs(args.out, exist_ok=True)
    with open(os.path.join(args.out, "report.json"), "w") as fh:
        json.dump(report, fh, indent=1, default=_json)
    print(f"wrote {os.path.join(args.out, 'report.json')}")
    return 0


def _json(x):
    return x.tolist() if isinstance(x, (np.ndarray, np.generic)) else list(x)  # sets and tuples


if __name__ == "__main__":
    sys.exit(main())
