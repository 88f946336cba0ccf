"""Video pipeline throughput against bare ``mujoco.Renderer.render`` on the same scene.

Usage:
  /work/venv/bin/python bench/bench_render.py [--frames N] [--repeats R]
      [--backend ideal|physics] [--size WxH] [--shadows]

One run of a scenario (default the bundled ``pn_straight_target``) is made once;
then, alternating R times so both see the same machine load:

- bare: ``update_scene`` + ``render`` of the same N frames (model posed at each
  frame's row, the same tracking camera, size and render flags) without overlays,
  caption or encoding: the most mujoco can give;
- pipeline: :func:`tracker.sinks.render.write_video` of the first N frames: setting the
  state, the tracking camera, overlays in the scene, rendering, the caption, and
  H.264 encoding by ffmpeg (render.H264Writer), up to the closed MP4 file.

Each repeat is a pair, bare then pipeline or pipeline then bare in turn. Prints
frames/s of each (median of R), the pipeline's frame loop alone and end to end (with
its setup: compiling the model, making the GL context), and the ratio pipeline/bare
as the median of the R pairs' ratios with their range; the target is at least 0.8.
Shadows and reflections are off unless ``--shadows``. On a shared machine
wall-clock rates move with the load, so it also prints CPU milliseconds per frame
(this process and its threads, plus the ffmpeg child for the pipeline): their ratio
is what the pipeline costs on a machine with no idle core.
"""

from __future__ import annotations

import argparse
import os
import resource
import statistics
import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from tracker.sinks import gl  # noqa: E402

gl.choose_gl()  # before mujoco is imported

from tracker.cli import SCENARIO_DIR  # noqa: E402
from tracker.core import runner, scenario  # noqa: E402
from tracker.sinks import render  # noqa: E402

TARGET_RATIO = 0.8


def _cpu_s() -> float:
    """CPU seconds of this process (all threads) and its finished children (ffmpeg)."""
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return time.process_time() + ch.ru_utime + ch.ru_stime


def bare_fps(result: runner.RunResult, cfg: render.VideoConfig, n_frames: int
             ) -> tuple[float, float]:
    """update_scene + render only, of the frames the pipeline draws (without overlays).

    Frame k poses the model at frame k's row (``mj_kinematics``, 0.04 ms) and points
    the tracking camera as the pipeline does, so both draw the same views.

    Returns (frames per wall second, CPU ms per frame).
    """
    vr = render.VideoRenderer([result], cfg)
    try:
        panel = vr.panels[0]
        rd = vr.renderer(panel)
        cam = render.mujoco.MjvCamera()
        panel.set_state(0)
        rd.update_scene(panel.data, camera=panel.mjv_camera(0, cam))
        vr._set_flags(rd.scene)
        rd.render()  # warm up
        t0, c0 = time.perf_counter(), _cpu_s()
        for k in range(n_frames):
            panel.set_state(k)
            rd.update_scene(panel.data, camera=panel.mjv_camera(k, cam))
            vr._set_flags(rd.scene)
            rd.render()
        return n_frames / (time.perf_counter() - t0), 1e3 * (_cpu_s() - c0) / n_frames
    finally:
        vr.close()


def interleaved_cpu(result: runner.RunResult, cfg: render.VideoConfig, n_frames: int,
                    path: Path) -> tuple[float, float]:
    """CPU ms per frame of bare rendering and of the pipeline, alternating frame by frame.

    Both renderers are made first (setup excluded); each frame is rendered bare, then
    by the pipeline (state, overlays, caption) and handed to the H.264 writer. The
    encoder's CPU (the ffmpeg child) is added when it has finished.
    """
    import mujoco

    bare_vr = render.VideoRenderer([result], cfg)
    vr = render.VideoRenderer([result], cfg)
    panel = bare_vr.panels[0]
    rd = bare_vr.renderer(panel)
    cam = mujoco.MjvCamera()
    writer = render.H264Writer(path, cfg.width, cfg.height, cfg)
    bare_s = pipe_s = 0.0
    ch0 = resource.getrusage(resource.RUSAGE_CHILDREN)
    try:
        for k in range(n_frames):
            panel.set_state(k)  # bare draws the same state, without overlays or caption
            c = time.process_time()
            rd.update_scene(panel.data, camera=panel.mjv_camera(k, cam))
            bare_vr._set_flags(rd.scene)
            rd.render()
            bare_s += time.process_time() - c
            c = time.process_time()
            writer.write(vr.frame(k))
            pipe_s += time.process_time() - c
    finally:
        c = time.process_time()
        writer.close()
        pipe_s += time.process_time() - c
        bare_vr.close()
        vr.close()
    ch1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    pipe_s += (ch1.ru_utime + ch1.ru_stime) - (ch0.ru_utime + ch0.ru_stime)
    return 1e3 * bare_s / n_frames, 1e3 * pipe_s / n_frames


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default=str(SCENARIO_DIR / "pn_straight_target.toml"))
    ap.add_argument("--backend", choices=("ideal", "physics"), default="ideal")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--repeats", type=int, default=5)
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--shadows", action="store_true")
    ap.add_argument("--preset", default=render.VideoConfig().preset, help="x264 preset")
    args = ap.parse_args(argv)
    ok, why = render.gl_available()
    if not ok:
        print(f"no GL context: {why}")
        return 1
    width, height = render.parse_size(args.size)
    cfg = render.VideoConfig(width=width, height=height, shadows=args.shadows, progress=False,
                             preset=args.preset)
    sc = scenario.load(args.scenario)
    result = runner.run(sc, args.backend)
    n = min(args.frames, render.frame_count(result, cfg.fps))
    print(f"{sc.name} [{result.backend}], {width}x{height}, LP_NUM_THREADS="
          f"{os.environ.get('LP_NUM_THREADS', 'Mesa default')}, shadows "
          f"{'on' if args.shadows else 'off'}, x264 {cfg.preset}, {n} frames x {args.repeats} "
          "repeats")
    bare, loop, end_to_end, sizes, bare_cpu, pipe_cpu = [], [], [], [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        for rep in range(args.repeats):
            # a pair per repeat, the order swapped every other repeat, so a change of
            # machine load between the two halves of a pair does not favour either
            for part in (("bare", "pipeline") if rep % 2 == 0 else ("pipeline", "bare")):
                if part == "bare":
                    fps, cpu = bare_fps(result, cfg, n)
                    bare.append(fps)
                    bare_cpu.append(cpu)
                else:
                    c0 = _cpu_s()
                    stats = render.write_video(result, Path(tmp) / "bench.mp4", cfg, n_frames=n)
                    pipe_cpu.append(1e3 * (_cpu_s() - c0) / n)
                    loop.append(stats.fps_frames)
                    end_to_end.append(stats.fps_rendered)
                    sizes.append(stats.size_bytes)
            print(f"  repeat {rep + 1}: bare {bare[-1]:6.1f} fps   pipeline {loop[-1]:6.1f} fps "
                  f"(end to end {end_to_end[-1]:6.1f})   ratio {loop[-1] / bare[-1]:.2f}   "
                  f"CPU ms/frame {bare_cpu[-1]:.1f} vs {pipe_cpu[-1]:.1f}")
        ibare, ipipe = interleaved_cpu(result, cfg, n, Path(tmp) / "interleaved.mp4")
    ratios = [p_ / b_ for p_, b_ in zip(loop, bare, strict=True)]
    b, p, e = (statistics.median(v) for v in (bare, loop, end_to_end))
    bc, pc = statistics.median(bare_cpu), statistics.median(pipe_cpu)
    print(f"bare Renderer.render      {b:7.1f} frames/s (median)")
    print(f"video pipeline            {p:7.1f} frames/s (median; render+overlays+caption+H.264)")
    print(f"  end to end incl. setup  {e:7.1f} frames/s")
    r = statistics.median(ratios)
    print(f"ratio pipeline / bare     {r:7.3f}   median of {len(ratios)} pairs (range "
          f"{min(ratios):.3f}-{max(ratios):.3f}; target >= {TARGET_RATIO}: "
          f"{'met' if r >= TARGET_RATIO else 'NOT met'})")
    print(f"CPU per frame (blocks)    {bc:7.1f} ms bare, {pc:.1f} ms pipeline (setup included) "
          f"-> ratio {bc / pc:.2f}")
    print(f"CPU per frame (interleaved, frame by frame, setup excluded) {ibare:.1f} ms bare, "
          f"{ipipe:.1f} ms pipeline incl. encoder -> ratio {ibare / ipipe:.2f} on a machine "
          "with no idle core")
    print(f"MP4 size                  {statistics.median(sizes) / 1e3:7.0f} kB for {n} frames "
          f"({statistics.median(sizes) / n * cfg.fps / 1e3:.0f} kB per second of video)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
