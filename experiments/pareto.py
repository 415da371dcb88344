"""The Pareto view of the results page (issue 23): survivors against leader
distance, who is on the front, and whether issue 23's target is met.

Helpers of ``experiments/make_results.py`` (the one command that regenerates
the page): the sweep of fixed boids weights drawn as a curve, the fresh
autopilot path no model was trained or selected on, the front, the target's
conditions and the figure. They read the page's ``results.json`` only.
"""

from __future__ import annotations

SEPARATION_SCALES = (0.125, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
#: Issue 23's target for the best learned model.
TARGET = {"reference_alive": 28, "random_alive": 27, "distance": 8.0, "alive_1500": 25}


def sweep_policies() -> list[tuple[str, object]]:
    """Boids option 2 with its separation weight scaled: what fixed weights trade."""
    from jaxflock.task.policies import BOIDS_OPTIONS, BoidsPolicy

    base = BOIDS_OPTIONS[2]
    out = []
    for s in SEPARATION_SCALES:
        w = (base[0], base[1], base[2] * s, base[3], base[4])
        out.append((f"weights:{','.join(f'{x:g}' for x in w)}", BoidsPolicy.custom(w)))
    return out


def fresh_path():
    """A leader path in a style no shipped path has, planned like the shipped ones."""
    import numpy as np

    from jaxflock.sim.autopilot import SHIPPED_MARGIN, AutopilotConfig, Style, autopilot, shipped_clearance_scene

    style = Style(
        "swoop",
        "long swoops across the field while slowly descending",
        lambda x: -18.0 + 30.0 * np.sin(2 * np.pi * (x - 30.0) / 420.0) ** 2,
        lambda x: 28.0 - 0.012 * (x - 30.0) + 0 * x,
    )
    return autopilot(shipped_clearance_scene(), style, config=AutopilotConfig(clearance=SHIPPED_MARGIN), name="swoop")


def points_of(test: dict, names) -> dict:
    """Random-K means of ``names`` from the page's test-suite JSON."""
    by_name = {p["name"]: p for p in test["policies"]}
    return {
        n: {
            "alive": by_name[n]["random"]["alive_end"]["mean"],
            "distance": by_name[n]["random"]["mean_leader_distance"]["mean"],
        }
        for n in names
    }


def pareto_front(points: dict) -> list[str]:
    """Names no other dominates (at least as many survivors at no greater
    distance, one of the two strictly), by increasing distance."""
    front = []
    for a, pa in points.items():
        if not any(
            pb["alive"] >= pa["alive"] and pb["distance"] <= pa["distance"] and pb != pa
            for b, pb in points.items()
            if b != a
        ):
            front.append(a)
    return sorted(front, key=lambda n: points[n]["distance"])


def verdicts(best: dict, at_1500: dict | None) -> dict:
    """Issue 23's conditions, each met or not, for the best learned model.

    Args:
      best: its entry of the test-suite JSON (reference, random, paired).
      at_1500: its entry of the obstacle sweep at 1500 (random-8), or None.
    """
    ref, rnd, paired = best["reference"], best["random"], best["paired_vs_baseline"]
    checks = {
        "reference: at least 28 alive": ref["alive_end"] >= TARGET["reference_alive"],
        "reference: mean leader distance at most 8": ref["mean_leader_distance"] <= TARGET["distance"],
        "random: mean alive at least 27": rnd["alive_end"]["mean"] >= TARGET["random_alive"],
        "random: mean leader distance at most 8": rnd["mean_leader_distance"]["mean"] <= TARGET["distance"],
        "paired: survivors interval above 0": paired["alive_end"]["ci_low"] > 0,
        "paired: leader distance interval's upper end at most 0": paired["mean_leader_distance"]["ci_high"] <= 0,
        "1500 obstacles (random-8): at least 25 alive": at_1500 is not None
        and at_1500["alive_end"]["mean"] >= TARGET["alive_1500"],
    }
    return {"checks": checks, "met": all(checks.values())}


#: Issue 31's targets: learning alone (an approach with no hand rule in it) and
#: a learned model on the Pareto front beside the formation rule.
TARGET_31 = {"reference_alive": 28, "random_alive": 28, "distance": 8.0, "survivors_low_end": -0.5}
#: Approaches that hold a hand rule (the formation rule's steering inside them).
WITH_A_RULE = ("hybrid",)


def against_formation(test: dict, models: dict) -> dict:
    """Issue 31's two conditions for every shipped model, from the page's
    test-suite JSON (per-scene rows; the first is the reference scene).

    Args:
      test: the test suite's JSON (``Evaluation.to_json``), formation among its policies.
      models: model name -> its approach's name.

    Returns ``{"rows": {name: {...}}, "learning_alone": [names], "pareto_vs_formation": [names]}``:
    learning alone means an approach without a hand rule, at least 28 of 30 on the
    reference scene and a random-K mean of at least 28 at a mean leader distance
    of at most 8; on the front beside formation means, paired on the random
    scenes, a survivors interval whose low end is at least -0.5 and a
    leader-distance interval wholly below 0."""
    from jaxflock.results.statistics import paired

    by_name = {p["name"]: p for p in test["policies"]}
    base = by_name["formation"]["per_scene"][1:]
    rows = {}
    for name, approach in models.items():
        p = by_name[name]
        scenes = p["per_scene"][1:]
        pair = {m: paired([r[m] for r in scenes], [r[m] for r in base]) for m in ("alive_end", "mean_leader_distance")}
        ref, rnd = p["reference"], p["random"]
        alone = (
            approach not in WITH_A_RULE
            and ref["alive_end"] >= TARGET_31["reference_alive"]
            and rnd["alive_end"]["mean"] >= TARGET_31["random_alive"]
            and rnd["mean_leader_distance"]["mean"] <= TARGET_31["distance"]
        )
        front = (
            pair["alive_end"]["ci_low"] is not None
            and pair["alive_end"]["ci_low"] >= TARGET_31["survivors_low_end"]
            and pair["mean_leader_distance"]["ci_high"] is not None
            and pair["mean_leader_distance"]["ci_high"] < 0
        )
        rows[name] = {
            "approach": approach,
            "paired_vs_formation": pair,
            "learning_alone": alone,
            "beside_formation": front,
        }
    return {
        "rows": rows,
        "learning_alone": [n for n, r in rows.items() if r["learning_alone"]],
        "pareto_vs_formation": [n for n, r in rows.items() if r["beside_formation"]],
    }


def make_figure(res: dict, path: str):
    """Survivors against leader distance (log scale) of every policy of the
    page's test suite, with 95 % intervals both ways."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    by_name = {p["name"]: p for p in res["test"]["policies"]}
    pareto = res["pareto"]
    fig, ax = plt.subplots(figsize=(9, 6.2))
    ax.axvspan(1e-3, TARGET["distance"], color="0.94", zorder=0)
    ax.axhline(TARGET["random_alive"], color="0.6", lw=0.8, ls="--", zorder=1)
    ax.text(
        1.05, TARGET["random_alive"] + 0.4, "target: at least 27 alive within a distance of 8", fontsize=8, color="0.35"
    )

    def errbar(name, **kw):
        a, d = by_name[name]["random"]["alive_end"], by_name[name]["random"]["mean_leader_distance"]
        ax.errorbar(
            d["mean"],
            a["mean"],
            xerr=[[d["mean"] - d["ci_low"]], [d["ci_high"] - d["mean"]]],
            yerr=[[a["mean"] - a["ci_low"]], [a["ci_high"] - a["mean"]]],
            capsize=2,
            **kw,
        )

    def label(name, text=None, dy=3):
        r = by_name[name]["random"]
        ax.annotate(
            text or name,
            (r["mean_leader_distance"]["mean"], r["alive_end"]["mean"]),
            fontsize=7,
            xytext=(4, dy),
            textcoords="offset points",
        )

    sweep = pareto["sweep"]
    pts = points_of(res["test"], sweep)
    ax.plot(
        [pts[n]["distance"] for n in sweep],
        [pts[n]["alive"] for n in sweep],
        "-",
        color="tab:gray",
        lw=1,
        label="boids option 2, separation weight x 1/8 .. x 8",
    )
    for n in sweep:
        errbar(n, fmt=".", color="tab:gray", ms=4, lw=0.6)
    for n in pareto["boids"]:
        errbar(n, fmt="s", color="tab:blue", ms=5, lw=0.8)
        label(n, dy=-9)
    for n in pareto["rules"]:
        errbar(n, fmt="D", color="tab:green", ms=6, lw=0.8)
        label(n, f"{n} (a rule, not learned)")
    for n in pareto["models"]:
        best = n == res["best_model"]
        errbar(n, fmt="*" if best else "o", color="tab:red" if best else "tab:orange", ms=12 if best else 5, lw=0.8)
        label(n)
    fp = points_of(res["test"], pareto["front"])
    ax.scatter(
        [v["distance"] for v in fp.values()],
        [v["alive"] for v in fp.values()],
        s=260,
        facecolors="none",
        edgecolors="k",
        linewidths=1.0,
        zorder=5,
        label="on the Pareto front",
    )
    ax.set_xscale("log")
    ax.set_xlim(1.0, None)
    ax.set_ylim(0, 31)
    ax.set_xlabel("mean leader distance (units, log scale; left is closer)")
    ax.set_ylabel("drones alive at the end, of 30")
    ax.set_title(f"Test suite, random-{res['scenes']} (path test, 750 obstacles): mean and 95 % interval")
    ax.legend(loc="upper right", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
