"""Command line: tracker run | compare | umbmark | reproduce | sweep | validate | keys | list.

Exit codes: 0 done; 2 bad input (one message naming the file, key, value and what
is allowed; nothing written); 1 a run that failed (its files are kept).
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import os
import re
import sys
import tempfile
from pathlib import Path

from tracker import assets
from tracker.core import scenario as scenario_mod

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
#: umbmark's options: runs per direction and the square's side (its budget is checked too).
MAX_UMBMARK_RUNS = 100
MAX_UMBMARK_SIDE_M = 100.0

SCENARIO_DIR = assets.scenarios_dir()


class BadInput(Exception):
    """Raised for anything the user must fix; becomes one message and exit 2."""


#: Longest name a run folder gets from a scenario name.
MAX_FOLDER_NAME = 100


def _exists(path: Path) -> bool:
    try:
        return path.exists()
    except (OSError, ValueError):  # a name too long, a NUL
        return False


def resolve_scenario_path(text: str) -> Path:
    """A path, or the name of a bundled scenario (``tracker list`` shows them).

    A bundled name is looked up only inside scenarios/ (no separators, no ``..``).
    """
    shown = text if text.isprintable() and len(text) <= 200 else repr(text[:200])
    if not text.strip():
        raise BadInput("scenario '': give a scenario file or a bundled scenario's name")
    path = Path(text)
    if _exists(path):
        return path
    try:
        bundled = assets.bundled_scenario(text)
    except (OSError, ValueError):  # a name the file system cannot hold
        bundled = None
    if bundled is not None:
        return bundled
    names = ", ".join(p.stem for p in bundled_scenarios())
    raise BadInput(f"{shown}: no such file, nor a bundled scenario (bundled: {names})")


def safe_folder_name(name: str) -> str:
    """A scenario name as one folder name: letters, digits and ``_.+-`` kept, anything
    else (separators, ``..``, spaces, control characters) as ``_``; at most
    MAX_FOLDER_NAME characters, never hidden, never empty."""
    safe = re.sub(r"[^A-Za-z0-9_.+-]", "_", name)[:MAX_FOLDER_NAME].lstrip(".")
    return safe or "unnamed"


def bundled_scenarios() -> list[Path]:
    return assets.bundled_scenario_files()


def summary_line(path: Path) -> str:
    """The scenario's description, or its first comment line."""
    try:
        sc = scenario_mod.load(path)
        if sc.description:
            return sc.description.splitlines()[0]
    except scenario_mod.ScenarioError as exc:
        return f"(invalid: {exc})"
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def load_scenario(text: str, overrides: dict | None = None) -> scenario_mod.Scenario:
    path = resolve_scenario_path(text)
    sc = scenario_mod.load(path)
    if overrides:
        sc = scenario_mod.with_overrides(sc, overrides, source=f"{path} (command line)")
    return sc


def out_dir(args, default: str, *, replace: bool = True) -> Path:
    """``--out`` checked (or ``default`` under runs/ when it is not given).

    ``replace``: the command replaces the folder whole (run, compare, umbmark,
    reproduce), so a folder holding anything but this package's output is refused.

    Raises:
      BadInput: an empty or unusable path, an existing non-directory, or a place this
        process cannot write (nothing is created here).
    """
    text = getattr(args, "out", None)
    if text is None:
        out = Path("runs") / default
    else:
        if not text.strip():
            raise BadInput("--out '': give a directory")
        out = Path(text)
    check_out_dir(out)
    if replace:
        from tracker.sinks import files as outputs

        try:
            outputs.check_replaceable(out)
        except outputs.NotAnOutputFolder as exc:
            raise BadInput(f"--out {exc}") from None
    return out


def check_out_dir(out: Path) -> None:
    """Refuse an ``--out`` that cannot become a directory this process writes into."""
    text = str(out)
    if "\0" in text:
        raise BadInput(f"--out {text!r}: holds a NUL character")
    try:
        if out.exists() and not out.is_dir():
            raise BadInput(f"--out {out}: exists and is not a directory")
        probe = out.absolute()
        while not probe.exists():
            probe = probe.parent
    except OSError as exc:
        raise BadInput(f"--out {out}: unusable path: {exc.strerror or exc}") from None
    if any(len(part.encode()) > 255 for part in out.parts):
        raise BadInput(f"--out {out}: a folder name is longer than 255 bytes")
    if not probe.is_dir():
        raise BadInput(f"--out {out}: {probe} is not a directory")
    try:  # a real probe (os.access cannot see read-only mounts for root, nor ACLs)
        os.rmdir(tempfile.mkdtemp(prefix=".tracker-probe-", dir=probe))
    except OSError as exc:
        raise BadInput(f"--out {out}: {probe} is not writable ({exc.strerror or exc})") from None


# ---- commands -------------------------------------------------------------------


def check_world(sc: scenario_mod.Scenario, source: str, backend: str) -> None:
    """The rules a world adds (physics: the robot model carries the wheel geometry and
    the wheel PI is stable). Raises BadInput naming the key."""
    if backend != "physics":
        return
    import numpy as np

    from tracker.worlds import physics as world

    try:
        world.MujocoBackend(sc, np.random.default_rng(0))
    except (ValueError, scenario_mod.ScenarioError) as exc:
        raise BadInput(f"{source}: the physics world cannot be built: {exc}") from None


def cmd_validate(args) -> int:
    worlds = ("ideal", "physics") if args.backend == "both" else (args.backend,)
    for text in args.scenarios:
        sc = load_scenario(text)
        for w in worlds:
            check_world(sc, text, w)
        print(f"{text}: ok ({sc.name}, {sc.n_control_steps} control steps of "
              f"{sc.sim.control_dt_s} s; {' and '.join(worlds)} world)")
    return EXIT_OK


def cmd_keys(args) -> int:
    from tracker.core import reference

    sys.stdout.write(reference.markdown() if args.markdown else reference.text())
    return EXIT_OK


def cmd_list(args) -> int:
    paths = bundled_scenarios()
    width = max((len(p.stem) for p in paths), default=0)
    for p in paths:
        print(f"{p.stem:<{width}}  {summary_line(p)}")
    return EXIT_OK


def _overrides(args) -> dict:
    out = {}
    if getattr(args, "seed", None) is not None:
        out["seed"] = args.seed
    if getattr(args, "duration", None) is not None:
        out["duration_s"] = args.duration
    return out


def cmd_run(args) -> int:
    sc = load_scenario(args.scenario, _overrides(args))
    out = out_dir(args, f"{safe_folder_name(sc.name)}-{args.backend}")
    video_cfg = _video_config(args, sc)  # checked before the run: bad flags write nothing
    if video_cfg is not None and args.quiet:
        video_cfg = dataclasses.replace(video_cfg, progress=False)
    from tracker.core import interrupts, runner
    from tracker.sinks import files as outputs

    # Ctrl-C or SIGTERM during the loop ends it at the next control step; the files are
    # then written (failed: true, the signal in failure) and the exit code says which.
    with interrupts.stop_on_signals() as stop:
        result = runner.run(sc, args.backend, stop=stop)
        sinks_ok = True
        with outputs.OutputFolder(out) as folder:
            outputs.write_run_files(result, folder.path)
            if stop.signum is None:
                try:
                    with stop.raising():  # a signal during a video stops the video
                        sinks_ok = _write_sinks(result, folder.path, video_cfg, args.rrd, out)
                except KeyboardInterrupt:
                    sinks_ok = False
                    print("error: interrupted while writing --video/--rrd; they are not "
                          "written", file=sys.stderr)
            folder.commit(result.metrics)
    m = result.metrics
    cap = f"captured at {m['capture_time_s']:.2f} s" if m["captured"] else "not captured"
    rtf = "" if m["realtime_factor"] is None else f"; {m['realtime_factor']:.0f}x real time"
    print(f"{sc.name} [{result.backend}]: {cap}; min range {m['min_range_m']:.2f} m; "
          f"robot RMSE {m['robot_pos_rmse_m']:.3f} m{rtf}")
    print(f"wrote {out}/ (trajectory.csv, metrics.json, scenario.toml, report.html, plots/)")
    if stop.exit_code is not None:
        if result.failure and result.failure.endswith(stop.reason):
            print(f"error: {stop.reason}: the run stopped at {result.failure.split(':')[0]}; "
                  f"{out}/ keeps every step simulated (metrics.json says failed: true)",
                  file=sys.stderr)
        else:
            print(f"error: {stop.reason} after the run had finished; {out}/ is complete",
                  file=sys.stderr)
        return stop.exit_code
    if not sinks_ok:
        return EXIT_FAILED
    if video_cfg is not None or args.rrd:
        from tracker.sinks import report

        report.write_run_report(result, out, reuse_plots=True)  # now with the video and rrd
    if result.failure:
        print(f"error: run failed: {result.failure} (files keep every step up to it)",
              file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _video_config(args, sc):
    """The --video settings as a tracker.sinks.render.VideoConfig (None without --video).

    Raises:
      BadInput: --video-size/--fps/--camera bad, or any of them without --video.
      _NoVideo: no offscreen GL context can be made here.
    """
    given = [f for f, v in (("--video-size", args.video_size), ("--fps", args.fps),
                            ("--camera", args.camera), ("--shadows", args.shadows or None))
             if v is not None]
    if not args.video:
        if given:
            raise BadInput(f"{', '.join(given)}: only with --video")
        return None
    from tracker.sinks import gl

    gl.choose_gl()  # before anything imports mujoco
    try:
        from tracker.sinks import render
    except ImportError as exc:
        raise _NoVideo(str(exc)) from None

    try:
        width, height = render.parse_size(args.video_size or "640x480")
        cfg = render.VideoConfig(width=width, height=height,
                                 fps=render.DEFAULT_FPS if args.fps is None else args.fps,
                                 camera=args.camera or "tracking", shadows=args.shadows)
        render.check_camera(cfg, sc)
    except ValueError as exc:
        raise BadInput(str(exc)) from None
    ok, why = render.gl_available()
    if not ok:
        raise _NoVideo(why)
    return cfg


class _NoVideo(Exception):
    """--video asked for where no offscreen GL context can be made (exit 1)."""


def _write_sinks(result, out: Path, video_cfg, rrd: bool, shown: Path) -> bool:
    """D/video.mp4 and D/run.rrd after the run's files; False (with a message) on failure.

    ``out`` is where they are written (the run's staging folder), ``shown`` the folder
    named in the messages (where they will be)."""
    try:
        if video_cfg is not None:
            from tracker.sinks import render

            stats = render.write_video(result, out / "video.mp4", video_cfg)
            print(f"wrote {shown / 'video.mp4'} ({stats.n_frames} frames, {stats.width}x"
                  f"{stats.height}, {stats.size_bytes / 1e6:.1f} MB, "
                  f"{stats.fps_rendered:.0f} frames/s)")
        if rrd:
            from tracker.sinks import rerun_sink

            path = rerun_sink.write_run_recording(result, out / "run.rrd")
            print(f"wrote {shown / 'run.rrd'} ({path.stat().st_size / 1e6:.1f} MB; open with: "
                  f"rerun {shown / 'run.rrd'})")
    except Exception as exc:  # the run's own files are already written and stay
        print(f"error: writing --video/--rrd failed: {type(exc).__name__}: {exc}", file=sys.stderr)
        return False
    return True


def _check_optional(flag: str, module: str, what: str) -> None:
    import importlib.util

    if importlib.util.find_spec(module) is None:
        raise BadInput(f"{flag}: {what} ({module}) is not available in this installation")


def cmd_compare(args) -> int:
    """Ideal and physics worlds, one seed (tracker.studies.compare): runs, comparison.json, report."""
    sc = load_scenario(args.scenario, _overrides(args))
    out = out_dir(args, f"{safe_folder_name(sc.name)}-compare")
    check_world(sc, args.scenario, "physics")  # geometry the physics model cannot carry
    video_cfg = _video_config(args, sc)
    if args.rrd:
        _check_optional("--rrd", "tracker.sinks.rerun_sink", "the rerun recording")
    from tracker.sinks import files as outputs
    from tracker.studies import compare

    comp = compare.compare(sc, progress=None if args.quiet else
                           (lambda name: print(f"running {name} ...", file=sys.stderr)))
    extra_error = None
    with outputs.OutputFolder(out, marker="comparison.json") as folder:
        try:
            compare.write_comparison(comp, folder.path, video=video_cfg, rrd=args.rrd,
                                     quiet=args.quiet)
        except Exception as exc:  # video/rrd sinks: the comparison files are already written
            if not (args.video or args.rrd) or not (folder.path / "report.html").exists():
                raise
            extra_error = f"{type(exc).__name__}: {exc}"
        folder.commit()
    mi, mp = comp.runs["ideal"].metrics, comp.runs["physics"].metrics

    def cap(m):
        return f"{m['capture_time_s']:.2f} s" if m["captured"] else "no capture"

    def num(v):
        return "n/a" if v is None else f"{v:.2f}"

    sa = comp.data["slip_aware_odometry"]
    print(f"{sc.name}: capture ideal {cap(mi)}, physics {cap(mp)}; robot NEES mean "
          f"(nominal / slip-aware odometry) ideal {num(sa['ideal']['off']['nees_robot_mean'])}"
          f" / {num(sa['ideal']['on']['nees_robot_mean'])}, physics "
          f"{num(sa['physics']['off']['nees_robot_mean'])} / "
          f"{num(sa['physics']['on']['nees_robot_mean'])}")
    print(f"wrote {out}/ (ideal/, physics/, variants/, comparison.json, report.html)")
    if extra_error is None:
        video, rec = out / "video.mp4", out / "run.rrd"
        if args.video and video.exists():
            print(f"wrote {video} (ideal | physics, {video.stat().st_size / 1e6:.1f} MB)")
        if args.rrd and rec.exists():
            print(f"wrote {rec} ({rec.stat().st_size / 1e6:.1f} MB; open with: rerun {rec})")
    status = EXIT_OK
    for name, why in comp.failed.items():
        print(f"error: the {name} run failed: {why} (its files keep every step up to it)",
              file=sys.stderr)
        status = EXIT_FAILED
    for name, why in comp.data["failures"].items():
        if name not in comp.failed:
            print(f"warning: variant run {name} failed: {why}", file=sys.stderr)
    if extra_error is not None:
        print(f"error: writing --video/--rrd failed: {extra_error}", file=sys.stderr)
        status = EXIT_FAILED
    return status


def cmd_umbmark(args) -> int:
    """UMBmark (tracker.studies.umbmark): square both ways, estimate Ed and Eb, correct, drive again."""
    if not 1 <= args.runs <= MAX_UMBMARK_RUNS:
        raise BadInput(f"--runs {args.runs}: must be an integer from 1 to {MAX_UMBMARK_RUNS}")
    if not (math.isfinite(args.side) and 0.0 < args.side <= MAX_UMBMARK_SIDE_M):
        raise BadInput(f"--side {args.side}: must be > 0 and <= {MAX_UMBMARK_SIDE_M:g} (metres)")
    sc = load_scenario(args.scenario, _overrides(args))
    out = out_dir(args, f"{safe_folder_name(sc.name)}-umbmark")
    from tracker.studies import umbmark

    steps = 4 * args.runs * umbmark.square_max_steps(sc, args.side)  # 2 phases x 2 directions
    physics_steps = steps * (sc.physics_steps_per_control if args.world == "physics" else 0)
    if steps > scenario_mod.MAX_CONTROL_STEPS or physics_steps > scenario_mod.MAX_PHYSICS_STEPS:
        raise BadInput(
            f"--side {args.side} --runs {args.runs}: up to {steps} control steps "
            f"({physics_steps} physics steps) exceed the run budget "
            f"({scenario_mod.MAX_CONTROL_STEPS} control, {scenario_mod.MAX_PHYSICS_STEPS} "
            "physics steps): a smaller square or fewer runs")
    check_world(sc, args.scenario, args.world)
    res = umbmark.run_umbmark(sc, world=args.world, runs_per_direction=args.runs,
                              side_m=args.side, progress=None if args.quiet else
                              (lambda text: print(text, file=sys.stderr)))
    from tracker.sinks import files as outputs

    with outputs.OutputFolder(out, marker="umbmark.json") as folder:
        data = umbmark.write_result(res, folder.path)
        folder.commit()
    est = data["estimate"]
    if est is not None:
        print(f"{sc.name} [{args.world}]: Ed = {est['Ed']:.6f} (built in "
              f"{data['injected']['Ed']:.6f}), Eb = {est['Eb']:.6f} (built in "
              f"{data['injected']['Eb']:.6f})")
        print(f"E_max,syst {100 * data['before']['e_max_syst_m']:.2f} cm before, "
              f"{100 * data['after']['e_max_syst_m']:.2f} cm after the correction")
    print(f"wrote {out}/ (umbmark.json, report.html, plots/umbmark.png, scenario.toml)")
    if res.failures:
        for f in res.failures:
            print(f"error: {f}", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def cmd_reproduce(args) -> int:
    out = out_dir(args, "reproduce")
    from tracker.sinks import files as outputs
    from tracker.studies.reproduce import reproduce

    with outputs.OutputFolder(out, marker="reproduce.json") as folder:
        reproduce(folder.path)
        folder.commit()
    print(f"wrote {out}/report.html and the seed's figures 6-14")
    return EXIT_OK


def cmd_sweep(args) -> int:
    """Monte Carlo campaign (tracker.campaigns.sweep): one row per trial, summary, report."""
    import os

    from tracker.campaigns import sweep

    if not 1 <= args.trials <= sweep.MAX_TRIALS:
        raise BadInput(f"--trials {args.trials}: must be an integer from 1 to {sweep.MAX_TRIALS}")
    if args.workers is not None and not 1 <= args.workers <= sweep.MAX_WORKERS:
        raise BadInput(f"--workers {args.workers}: must be an integer from 1 to "
                       f"{sweep.MAX_WORKERS}")
    if args.scheduler is not None and args.workers is not None:
        raise BadInput("--workers and --scheduler: give one (the cluster has its own workers)")
    base = load_scenario(args.scenario)
    try:
        if args.scheduler is not None:
            sweep.check_scheduler(args.scheduler)
        axes = sweep.parse_vary(args.vary or [], base)
        campaign = sweep.Campaign(base=base, axes=axes, trials=args.trials,
                                  backends=sweep.backends_of(args.backend))
        campaign.check_size()
        out = out_dir(args, f"sweep-{safe_folder_name(base.name)}", replace=False)
        if args.backend != "ideal":
            for values in sweep.grid(axes):  # the physics world's own rules, per cell
                cell = scenario_mod.with_overrides(base, values, source="--vary")
                check_world(cell, f"{args.scenario} ({sweep.cell_text(values) or 'base'})",
                            "physics")
        campaign.plan()  # validates every cell before anything is written
        sweep.check_out_dir(out, campaign)
        outcome = sweep.run_campaign(campaign, out, workers=args.workers or os.cpu_count(),
                                     scheduler=args.scheduler, progress=not args.quiet)
    except sweep.SweepInputError as exc:
        raise BadInput(str(exc)) from None
    ran = (f"ran {outcome.n_run} trials in {outcome.wall_time_s:.1f} s "
           f"({outcome.trials_per_s:.2f} trials/s)" if outcome.n_run else "nothing to run")
    print(f"{base.name}: {outcome.n_done} of {outcome.n_planned} trials done "
          f"({outcome.n_done_before} before); {ran}")
    if outcome.summary is not None:
        print(f"wrote {out}/ (results.parquet, summary.json, report.html, plots/)")
    if outcome.interrupted:
        print(f"interrupted: {outcome.n_done} finished trials are kept in {out}/results.parquet; "
              "run the same command again to resume", file=sys.stderr)
        return 130
    if outcome.n_failed:
        print(f"error: {outcome.n_failed} of {outcome.n_done} trials failed (see the failure "
              f"column of {out}/results.parquet)", file=sys.stderr)
        return EXIT_FAILED
    return EXIT_OK


def _camera_name(text: str) -> str:
    if not text.strip() or not text.isprintable() or len(text) > 100:
        raise argparse.ArgumentTypeError(f"{text!r}: a camera name (tracking, oblique, or a "
                                         "camera of the model)")
    return text


def _add_video_args(s: argparse.ArgumentParser, video_help: str) -> None:
    s.add_argument("--video", action="store_true", help=video_help)
    s.add_argument("--video-size", metavar="WxH", help="video size (default 640x480)")
    s.add_argument("--fps", type=float, help="video frames per second (default 30)")
    s.add_argument("--camera", type=_camera_name, help="tracking (default: top-down, follows both), oblique, "
                   "or a camera of the model (top_down, robot_follow, target_follow)")
    s.add_argument("--shadows", action="store_true",
                   help="shadows and reflections in the video (about 5x slower)")


def _add_scenario_args(s: argparse.ArgumentParser, default_out: str) -> None:
    """The scenario, --out, --seed and --duration of a command that runs one scenario."""
    s.add_argument("scenario", help="scenario file, or a bundled scenario's name")
    s.add_argument("--out", help=f"output directory (default {default_out})")
    s.add_argument("--seed", type=int, help="override the scenario's seed")
    s.add_argument("--duration", type=float, help="override duration_s")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="tracker", description=__doc__.splitlines()[0])
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    s = sub.add_parser("run", help="one headless run in one world")
    _add_scenario_args(s, "runs/NAME-BACKEND")
    s.add_argument("--backend", choices=("ideal", "physics"), default="ideal")
    _add_video_args(s, "also write DIR/video.mp4 (offscreen MuJoCo rendering, H.264)")
    s.add_argument("--rrd", action="store_true",
                   help="also write DIR/run.rrd, a rerun recording (open: rerun DIR/run.rrd)")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_run)

    s = sub.add_parser("compare", help="ideal and physics worlds side by side, with an "
                       "error attribution")
    _add_scenario_args(s, "runs/NAME-compare")
    _add_video_args(s, "also write DIR/video.mp4 (ideal | physics side by side, each half WxH)")
    s.add_argument("--rrd", action="store_true",
                   help="also write DIR/run.rrd, both worlds in one rerun recording")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=cmd_compare)

    s = sub.add_parser("umbmark", help="Borenstein's UMBmark: calibrate Ed and Eb from a "
                       "square driven both ways")
    s.add_argument("scenario", nargs="?", default="umbmark",
                   help="scenario file or bundled name (default: umbmark)")
    s.add_argument("--out", help="output directory (default runs/NAME-umbmark)")
    s.add_argument("--world", choices=("physics", "ideal"), default="physics",
                   help="physics (MuJoCo, default) or the ideal world with the same errors")
    s.add_argument("--runs", type=int, default=5, help="runs per direction (default 5)")
    s.add_argument("--side", type=float, default=4.0, help="side of the square, m (default 4)")
    s.add_argument("--seed", type=int, help="override the scenario's seed")
    s.add_argument("--quiet", action="store_true", help="no progress lines")
    s.set_defaults(func=cmd_umbmark)

    s = sub.add_parser("reproduce", help="regenerate the seed thesis's figures 6-14")
    s.add_argument("--out", default="runs/reproduce")
    s.set_defaults(func=cmd_reproduce)

    s = sub.add_parser("sweep", help="Monte Carlo campaign over scenario keys (local or Dask)")
    s.add_argument("scenario", help="scenario file, or a bundled scenario's name")
    s.add_argument("--vary", action="append", metavar="KEY=V1,V2,...",
                   help="a scenario key and its values; items may be ranges start:stop:count "
                        "(repeat for more keys; the grid is every combination)")
    s.add_argument("--trials", type=int, default=20, help="seeded trials per cell (default 20)")
    s.add_argument("--backend", choices=("ideal", "physics", "both"), default="ideal")
    s.add_argument("--out", help="output directory (default runs/sweep-NAME); the same "
                                 "command again resumes")
    s.add_argument("--workers", type=int, help="local processes (default: the machine's cores)")
    s.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run on a Dask distributed cluster (pip install 'tracker[cluster]')")
    s.add_argument("--quiet", action="store_true", help="no progress bar")
    s.set_defaults(func=cmd_sweep)

    s = sub.add_parser("validate", help="check scenario files (every rule, both worlds)")
    s.add_argument("scenarios", nargs="+", help="scenario files or bundled names")
    s.add_argument("--backend", choices=("ideal", "physics", "both"), default="both",
                   help="the worlds whose rules apply (default both)")
    s.set_defaults(func=cmd_validate)

    s = sub.add_parser("keys", help="every scenario key: unit, default, allowed values, "
                       "meaning (docs/scenarios.md)")
    s.add_argument("--markdown", action="store_true",
                   help="as docs/scenarios.md (a table per scenario table)")
    s.set_defaults(func=cmd_keys)

    s = sub.add_parser("list", help="the bundled scenarios, a line each")
    s.set_defaults(func=cmd_list)
    return p


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised where the process is (cleanup runs as for Ctrl-C)."""


def _raise_terminated(signum, frame) -> None:
    raise _Terminated


def _ignore_further_interrupts() -> None:
    """Once the tool is stopping, another Ctrl-C must not interrupt the goodbye (a traceback)."""
    import signal
    import threading

    if threading.current_thread() is threading.main_thread():
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    import signal
    import threading

    old_term = None
    if threading.current_thread() is threading.main_thread():
        old_term = signal.signal(signal.SIGTERM, _raise_terminated)
    old_int = signal.getsignal(signal.SIGINT)
    try:
        return args.func(args)
    except (BadInput, scenario_mod.ScenarioError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except _NoVideo as exc:
        print(f"error: --video: {exc}; nothing written", file=sys.stderr)
        return EXIT_FAILED
    except _Terminated:
        _ignore_further_interrupts()
        print("terminated (SIGTERM); no output folder half written", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        _ignore_further_interrupts()
        print("interrupted; no output folder half written", file=sys.stderr)
        return 130
    except OSError as exc:  # a full disk, a folder made read-only under us
        where = f"{exc.filename}: " if exc.filename else ""
        print(f"error: cannot write: {where}{exc.strerror or exc}", file=sys.stderr)
        return EXIT_FAILED
    finally:
        if old_term is not None:
            signal.signal(signal.SIGTERM, old_term)
        if threading.current_thread() is threading.main_thread() and old_int is not None:
            signal.signal(signal.SIGINT, old_int)  # in-process callers get theirs back


def entry() -> None:
    """The console script and ``python -m tracker``: :func:`main`, then exit with its status.

    After a run stopped by a signal (130, 143), a further Ctrl-C is ignored while the
    interpreter exits (it would land in an exit hook and print a traceback).
    """
    status = main()
    if status in (130, 143):
        _ignore_further_interrupts()
    sys.exit(status)


if __name__ == "__main__":
    sys.exit(main())
