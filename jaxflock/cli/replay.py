"""``jaxflock replay``: the same scene, path and policy in JAX and in the
PyBullet reference environment, compared (SPEC 6.2): re-synchronised
windows, one free run, or the statistical check over random scenes."""

from __future__ import annotations

import json
import os
import sys

import jax

from ..outputs import check_output_file, staged_output
from ..parity.bullet_env import BulletFlockEnv
from ..parity.compare import replay, replay_statistical, replay_windows
from ..parity.viewer import VideoWriter, display_problem
from ..results.evaluation import Suite, describe_rules
from ..runtime import machine_info, progress_printer
from ..sim.paths import LeaderPath
from ..viz import plot_per_scene, plot_position_error
from .args import CliError, rules_of
from .common import (
    REMOVAL_KINDS,
    build_scenes,
    check_result_dir,
    check_suite,
    fmt,
    print_rules_note,
    resolve_policy,
    step_kernel_that_runs,
)

REPLAY_FILES = ("parity_report.json", "position_error.png")
STATISTICAL_FILES = ("parity_report.json", "parity_scenes.png")


def run(args) -> int:
    if args.precision is None:
        args.precision = "float32" if args.scenes is not None else "float64"
    if args.resync is None and args.scenes is None:
        args.resync = 100  # SPEC 6.2: whole episodes are compared in windows
    if args.resync == 0:
        args.resync = None  # a free run
    if args.tolerance is None:
        args.tolerance = 1e-6 if args.resync is not None else 1e-3
    args.step_kernel = step_kernel_that_runs(args, args.precision)
    # every array of this run takes this precision; the caller's setting is restored after
    with jax.enable_x64(args.precision == "float64"):
        if args.scenes is not None:
            return _replay_statistical(args)
        return _replay(args)


def _replay_statistical(args) -> int:
    if args.gui or args.video:
        raise CliError("--scenes runs many scenes headless: drop --gui/--video")
    if args.layout is not None or args.envs != 1:
        raise CliError("--scenes uses the suite's random scenes: drop --layout/--envs")
    check_result_dir(args.out, STATISTICAL_FILES)
    policy, label = resolve_policy(args)
    suite = Suite.named(
        "test",
        path=args.path if args.path != "test" else None,
        obstacles=args.obstacles,
        scenes=args.scenes,
        n_drones=args.drones,
    )
    check_suite(suite, args)
    progress = None if args.quiet else progress_printer("pybullet scene ")
    report = replay_statistical(
        suite,
        policy,
        steps=args.steps,
        key=jax.random.PRNGKey(args.seed),
        progress=progress,
        step_kernel=args.step_kernel,
        rules=rules_of(args),
    )
    result = report.to_json()
    result.update(
        {
            "policy": label,
            "approach": args.approach,
            "step_kernel": args.step_kernel,
            "rules": rules_of(args).as_dict(),
            "machine": machine_info(),
        }
    )
    with staged_output(args.out) as tmp:
        with open(os.path.join(tmp, "parity_report.json"), "w") as fh:
            json.dump(result, fh, indent=1)
        plot_per_scene(
            {
                f"JAX {args.precision}": report.values("alive_end", "jax"),
                "PyBullet": report.values("alive_end", "pybullet"),
            },
            {},
            os.path.join(tmp, "parity_scenes.png"),
            f"{label}: drones alive at the end, random-{args.scenes}",
            "drones alive at end",
        )
    print(
        f"{label} | random-{args.scenes} scenes of suite test ({suite.describe()['key_stream']}) | "
        f"JAX {args.precision} vs PyBullet float64"
    )
    for m, text in (("alive_end", "drones alive at end"), ("mean_leader_distance", "mean leader distance")):
        p = report.paired[m]
        jm, bm = report.mean(m, "jax"), report.mean(m, "pybullet")
        print(
            f"{text:22s} jax {jm:7.2f}  pybullet {bm:7.2f}  paired jax - pybullet {p['mean']:+.2f} "
            f"[{p['ci_low']:+.2f}, {p['ci_high']:+.2f}] ({p['verdict']})"
            if p["ci_low"] is not None
            else f"{text:22s} jax {jm:7.2f}  pybullet {bm:7.2f}  (one scene: no interval)"
        )
    print(
        f"engines {'agree' if report.agree else 'DISAGREE'} statistically "
        f"(every 95 % interval of the paired differences {'contains' if report.agree else 'must contain'} 0)"
    )
    print_rules_line(args)
    print(f"wrote {args.out}/parity_report.json and parity_scenes.png")
    return 0 if report.agree else 1


def _replay(args) -> int:
    if args.envs != 1:
        raise CliError(f"replay runs one environment, got --envs {args.envs}")
    if args.gui and display_problem():
        raise CliError(f"--gui needs a display ({display_problem()}); use --video FILE.gif to render headless")
    size = _video_size(args.video_size) if args.video else None
    check_result_dir(args.out, REPLAY_FILES)
    if args.video:
        check_output_file(args.video, "--video")
    path = LeaderPath.load(args.path)
    policy, label = resolve_policy(args)
    scenes, layout = build_scenes(args, path)
    scene = scenes[0]
    writer = VideoWriter(args.video) if args.video else None
    bullet = BulletFlockEnv(scene, path, gui=args.gui, visuals=bool(args.gui or args.video), rules=rules_of(args))

    def on_step(t: int):
        if args.gui:
            bullet.chase_camera()
        if writer is not None and t % args.video_every == 0:
            writer.add(bullet.render(*size))

    progress = None if args.quiet else progress_printer("pybullet ")
    try:
        if args.resync is not None:
            report = replay_windows(
                scene,
                path,
                policy,
                window=args.resync,
                steps=args.steps,
                key=jax.random.PRNGKey(args.seed),
                tolerance=args.tolerance,
                bullet=bullet,
                progress=progress,
                on_step=on_step,
                step_kernel=args.step_kernel,
                rules=rules_of(args),
            )
        else:
            report = replay(
                scene,
                path,
                policy,
                steps=args.steps,
                key=jax.random.PRNGKey(args.seed),
                tolerance=args.tolerance,
                bullet=bullet,
                progress=progress,
                on_step=on_step,
                step_kernel=args.step_kernel,
                rules=rules_of(args),
            )
    finally:
        bullet.close()
    result = report.to_json()
    result.update(
        {
            "policy": label,
            "approach": args.approach,
            "path": path.name,
            "obstacles": args.obstacles,
            "n_drones": scene.n_drones,
            "layout": layout,
            "step_kernel": args.step_kernel,
            "rules": rules_of(args).as_dict(),
            "machine": machine_info(),
        }
    )
    with staged_output(args.out) as tmp:
        with open(os.path.join(tmp, "parity_report.json"), "w") as fh:
            json.dump(result, fh, indent=1)
        plot_position_error(
            report.position_error(),
            args.tolerance,
            os.path.join(tmp, "position_error.png"),
            f"{label}, path {path.name}, {args.precision}",
        )
    if writer is not None:
        print(f"wrote {writer.close()}")
    if args.resync is not None:
        return _print_windows(report, result, label, path, args, scene)
    j, b = result["jax"], result["pybullet"]
    rows = [
        ("drones alive at end", f"{j['alive_end']} / {scene.n_drones}", f"{b['alive_end']} / {scene.n_drones}"),
        ("update time per drone (ms)", fmt(j["update_ms"], None, 5), fmt(b["update_ms"], None, 5)),
        ("mean leader distance", fmt(j["mean_leader_distance"]), fmt(b["mean_leader_distance"])),
        ("steps", str(j["steps"]), str(b["steps"])),
        (
            "collisions floor/obstacle/drone",
            "/".join(str(j["collisions"][k]) for k in REMOVAL_KINDS),
            "/".join(str(b["collisions"][k]) for k in REMOVAL_KINDS),
        ),
    ]
    print_side_by_side(
        rows,
        f"{label} | path {path.name} | {args.obstacles} obstacles | {scene.n_drones} drones | "
        f"JAX {args.precision} vs PyBullet",
    )
    verdict = "agree" if report.agree else "DISAGREE"
    print(
        f"engines {verdict}: {len(report.jax.events())} removal events "
        f"{'identical' if report.events_agree else 'differ'}, max position error "
        f"{report.max_position_error:.3g} (tolerance {args.tolerance:g})"
    )
    if not report.events_agree and report.first_disagreement():
        print(f"first difference: {report.first_disagreement()}")
    print_rules_line(args)
    print(f"wrote {args.out}/parity_report.json and position_error.png")
    return 0 if report.agree else 1


def _print_windows(report, result, label, path, args, scene) -> int:
    j = result["jax"]
    print(
        f"{label} | path {path.name} | {args.obstacles} obstacles | {scene.n_drones} drones | JAX {args.precision} "
        f"vs PyBullet, re-synchronised every {args.resync} steps"
    )
    print(
        f"steps {result['steps']}, JAX: alive at end {j['alive_end']} / {scene.n_drones}, mean leader distance "
        f"{fmt(j['mean_leader_distance'])}, removals floor/obstacle/drone "
        + "/".join(str(j["collisions"][k]) for k in REMOVAL_KINDS)
    )
    if report.jax.alive.size and not report.jax.alive[-1, 0]:
        print(f"the leader was removed at step {int(report.jax.removed_at[0])}, which ended the episode (SPEC 7)")
    verdict = "agree" if report.agree else "DISAGREE"
    print(
        f"engines {verdict}: {report.windows_agree} of {report.windows} windows agree ({result['events']} removal "
        f"events), max position error in a window {report.max_window_position_error:.3g} "
        f"(tolerance {args.tolerance:g})"
    )
    if not report.agree:
        bad = next(r for r in result["per_window"] if not r["agree"])
        print(
            f"first disagreeing window {bad['window']} (steps {bad['start']}-{bad['start'] + bad['steps'] - 1}): "
            f"jax {bad['events_jax']} pybullet {bad['events_pybullet']}, error {bad['max_position_error']:.3g}"
        )
        for r in result["per_window"]:
            if r.get("control_error") is not None:
                print(
                    f"window {r['window']}: PyBullet {r['max_position_error']:.3g} apart, JAX from its snapshot one "
                    f"ulp moved {r['control_error']:.3g} apart (the dynamics' conditioning; "
                    f"{'within it' if r['max_position_error'] <= r['control_error'] else 'beyond it'})"
                )
    print_rules_line(args)
    print(f"wrote {args.out}/parity_report.json and position_error.png")
    return 0 if report.agree else 1


def _video_size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise CliError(f"--video-size must look like 320x240, got {text!r}") from None
    if not (16 <= w <= 4096 and 16 <= h <= 4096):
        raise CliError(f"--video-size must be between 16 and 4096 pixels a side, got {text!r}")
    return w, h


def print_side_by_side(rows: list[tuple[str, str, str]], head: str, stream=None):
    stream = stream or sys.stdout
    w0 = max(len(r[0]) for r in rows)
    w1 = max(max(len(r[1]) for r in rows), len("jax"))
    print(head, file=stream)
    print(f"{'':<{w0}}  {'jax':>{w1}}  pybullet", file=stream)
    for a, b, c in rows:
        print(f"{a:<{w0}}  {b:>{w1}}  {c}", file=stream)


def print_rules_line(args) -> None:
    rules = rules_of(args)
    print(f"rules: {rules.name} ({describe_rules(rules)})")
    if args.policy is not None:
        print_rules_note(args.policy, rules)
