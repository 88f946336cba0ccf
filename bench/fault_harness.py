"""Fault harness: bad inputs, faults and interruptions against the CLI, counted by class.

Each case runs ``python -m tracker ...`` as a user would (a fresh process, its own
working folder) and is judged on what the user sees: the exit code, whether stderr
holds a traceback, whether it hung (a timeout), whether files appeared outside the
output folder, and whether an output folder looks complete when it is not. Printed:
per class, the cases tried and how many ended as they must, then every case that did
not. Run from the repository root (a full-disk class needs root to mount a small
tmpfs; it is skipped otherwise):

    python bench/fault_harness.py [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass, field
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tracker.core import scenario  # noqa: E402

SHORT = 'name = "h"\nduration_s = 0.4\n[target]\nx_m = 2.0\ny_m = 1.0\n'
LONG = 'name = "long"\nduration_s = 3000.0\n[sim]\nstop_on_capture = false\n'
TIMEOUT_S = 120


@dataclass
class Outcome:
    code: int | None
    err: str
    hung: bool
    outside: list[str]
    wall_s: float


@dataclass
class Tally:
    tried: int = 0
    ok: int = 0
    bad: list[str] = field(default_factory=list)
    gives: set[str] = field(default_factory=set)


TALLY: dict[str, Tally] = {}


def tracker(args: list[str], cwd: Path, *, timeout: float = TIMEOUT_S,
            signal_after: tuple[float, int] | None = None, env=None) -> Outcome:
    """Run the CLI; optionally send a signal after some seconds."""
    before = {p for p in cwd.rglob("*")}
    t0 = time.monotonic()
    proc = subprocess.Popen([sys.executable, "-m", "tracker", *args], cwd=cwd,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                            env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})})
    hung = False
    if signal_after is not None:
        time.sleep(signal_after[0])
        proc.send_signal(signal_after[1])
    try:
        _, err = proc.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        _, err = proc.communicate()
        hung = True
    after = {p for p in cwd.rglob("*")}
    allowed = ("out", "runs", "o", "o2")
    outside = sorted(str(p.relative_to(cwd)) for p in after - before
                     if p.relative_to(cwd).parts[0] not in allowed)
    return Outcome(proc.returncode, err.decode("utf-8", "replace"), hung, outside,
                   time.monotonic() - t0)


def record(cls: str, name: str, ok: bool, gives: str, why: str = "") -> None:
    t = TALLY.setdefault(cls, Tally())
    t.tried += 1
    t.ok += ok
    t.gives.add(gives)
    if not ok:
        t.bad.append(f"{name}: {why}")


def judge(cls: str, name: str, o: Outcome, want: tuple[int, ...], *, written_ok=True,
          must_say: str | None = None) -> None:
    problems = []
    if o.hung:
        problems.append("hung")
    if "Traceback" in o.err:
        problems.append("traceback: " + o.err.strip().splitlines()[-1][:150])
    if o.code not in want:
        problems.append(f"exit {o.code}, wanted {want}: {o.err.strip()[-200:]}")
    if o.outside:
        problems.append(f"files outside: {o.outside[:3]}")
    if must_say and must_say not in o.err:
        problems.append(f"message lacks {must_say!r}: {o.err.strip()[-200:]}")
    gives = "hang" if o.hung else f"exit {o.code}"
    record(cls, name, not problems, gives, "; ".join(problems))


def workdir() -> Path:
    d = Path(tempfile.mkdtemp(prefix="fault-"))
    (d / "s.toml").write_text(SHORT)
    return d


def in_process_validate(cls: str, name: str, data_text: str, want: int, must_say: str) -> None:
    """A validation case through cli.main in this process (fast; same code path)."""
    import contextlib
    import io

    from tracker import cli

    d = workdir()
    (d / "c.toml").write_text(data_text, encoding="utf-8")
    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = cli.main(["validate", str(d / "c.toml"), "--backend", "ideal"])
    except BaseException as exc:  # noqa: BLE001 - that is what the harness counts
        code, _ = None, err.write(f"Traceback: {type(exc).__name__}: {exc}")
    o = Outcome(code, err.getvalue(), False, [], 0.0)
    judge(cls, name, o, (want,), must_say=must_say)
    shutil.rmtree(d, ignore_errors=True)


def _toml(v) -> str:
    if isinstance(v, float) and math.isnan(v):
        return "nan"
    if isinstance(v, float) and math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return repr(v)


# ---- classes ------------------------------------------------------------------------


def numbers() -> None:
    cls = "non-finite and huge numbers"
    for spec in scenario.key_specs():
        if spec.kind not in ("float", "int"):
            continue
        table, _, key = spec.path.rpartition(".")
        for v in (math.inf, -math.inf, math.nan, 1e308, -1e308, 10**30):
            if spec.kind == "int" and isinstance(v, float):
                continue
            if "[]" in table:
                head = f"[[{table.replace('[]', '')}]]\n"
            else:
                head = f"[{table}]\n" if table else ""
            text = head + f"{key} = {_toml(v)}\n"
            want = 0 if (v == math.inf and spec.inf) else 2
            in_process_validate(cls, f"{spec.path} = {v}", text, want,
                                "c.toml" if want == 2 else None)
    for name, text in [
        ("duration_s = 1e9", "duration_s = 1e9\n"),
        ("duration_s = 1e5", "duration_s = 1e5\n"),
        ("duration_s = 2e4 (1e6 steps)", "duration_s = 2e4\n"),
        ("physics.timestep_s = 1e-300", "[physics]\ntimestep_s = 1e-300\n"),
        ("noslip_iterations = 2**63-1", "[physics]\nnoslip_iterations = 9223372036854775807\n"),
        ("seed = 2**64", "seed = 18446744073709551616\n"),
        ("capture_radius_m = inf", "[sim]\ncapture_radius_m = inf\n"),
        ("weave_period_s = inf", "[target]\nweave_period_s = inf\n"),
        ("motor_torque_limit_Nm = inf", "[physics]\nmotor_torque_limit_Nm = inf\n"),
    ]:
        in_process_validate(cls, name, text, 2, "c.toml")


def options(quick: bool) -> None:
    cls = "options (--vary, --trials, --workers, umbmark, video, --out)"
    cases = [
        ["sweep", "s.toml", "--vary", "guidance.N=1:5:100000000"],
        ["sweep", "s.toml", "--trials", "1000000000"],
        ["sweep", "s.toml", "--trials", "0"],
        ["sweep", "s.toml", "--workers", "0"],
        ["sweep", "s.toml", "--workers", "100000"],
        ["sweep", "s.toml", "--vary", "guidance.N=inf"],
        ["sweep", "s.toml", "--vary", "guidance.N=nan"],
        ["sweep", "s.toml", "--vary", "guidance.N=1e308"],
        ["sweep", "s.toml", "--scheduler", ""],
        ["sweep", "s.toml", "--scheduler", "http://x"],
        ["umbmark", "s.toml", "--side", "1e6"],
        ["umbmark", "s.toml", "--side", "inf"],
        ["umbmark", "s.toml", "--side", "nan"],
        ["umbmark", "s.toml", "--runs", "1000000"],
        ["run", "s.toml", "--duration", "inf"],
        ["run", "s.toml", "--duration", "1e9"],
        ["run", "s.toml", "--seed", "-5"],
        ["run", "s.toml", "--video", "--video-size", "3840x2160"],
        ["run", "s.toml", "--video", "--fps", "0"],
        ["run", "s.toml", "--video", "--camera", ""],
        ["run", "s.toml", "--out", ""],
        ["run", "s.toml", "--out", "/proc/tracker"],
        ["compare", "s.toml", "--video", "--video-size", "3840x2160"],
        ["sweep", "s.toml", "--video-size", "3840x2160"],
    ]
    for args in cases[: 8 if quick else None]:
        d = workdir()
        o = tracker(args, d)
        judge(cls, " ".join(args), o, (2,))
        written = [p for p in d.rglob("*") if p.name != "s.toml"]
        if written:
            record(cls, " ".join(args) + " (nothing written)", False, "wrote files",
                   f"wrote {written[:3]}")
        shutil.rmtree(d, ignore_errors=True)


def files_class() -> None:
    cls = "files (UTF-8, special files, huge or nested TOML)"
    d = workdir()
    (d / "latin1.toml").write_bytes(b'name = "x"\n# caf\xe9\n')
    (d / "binary.toml").write_bytes(bytes(range(256)) * 4)
    (d / "nested.toml").write_text("a = " + "[" * 100_000 + "]" * 100_000 + "\n")
    (d / "huge.toml").write_bytes(b"# " + b"x" * (2 << 20) + b"\n")
    (d / "folder.toml").mkdir()
    os.mkfifo(d / "fifo.toml")
    (d / "bom.toml").write_bytes(b"\xef\xbb\xbf" + SHORT.encode())
    for name, want in [("latin1.toml", 2), ("binary.toml", 2), ("nested.toml", 2),
                       ("huge.toml", 2), ("folder.toml", 2), ("fifo.toml", 2),
                       ("/dev/zero", 2), ("/dev/null", 2), ("bom.toml", 0)]:
        o = tracker(["validate", name, "--backend", "ideal"], d, timeout=30)
        judge(cls, name, o, (want,))
    shutil.rmtree(d, ignore_errors=True)


def outputs_class(quick: bool) -> None:
    cls = "where outputs go"
    for name in ("../../escaped", "/tmp/abs-escape", "x" * 90 + "/../..", "..", "a b/c"):
        d = workdir()
        work = d / "w"
        work.mkdir()
        (work / "n.toml").write_text(f'name = "{name}"\nduration_s = 0.2\n')
        o = tracker(["run", "n.toml", "--quiet"], work)
        judge(cls, f"name {name!r} without --out", o, (0,))
        leaked = [p for p in d.iterdir() if p.name != "w" and p.name != "s.toml"]
        if leaked or Path("/tmp/abs-escape-ideal").exists():
            record(cls, f"name {name!r} stays in runs/", False, "escaped", str(leaked))
        shutil.rmtree(d, ignore_errors=True)
    for name in ('"a\\u0000b"', '"' + "y" * 300 + '"'):
        d = workdir()
        (d / "n.toml").write_text(f"name = {name}\nduration_s = 0.2\n")
        judge(cls, f"name {name[:12]}...", tracker(["run", "n.toml"], d), (2,))
        shutil.rmtree(d, ignore_errors=True)
    for text in ("../pyproject", "../../pyproject.toml", "scenarios/../pyproject"):
        d = workdir()
        judge(cls, f"bundled lookup {text}", tracker(["validate", text], d), (2,))
        shutil.rmtree(d, ignore_errors=True)
    # planted symlinks under temporary names in an earlier run's folder
    d = workdir()
    out = d / "out"
    out.mkdir()
    (out / "metrics.json").write_text("{}")
    victim = d / "victim.txt"
    victim.write_text("keep")
    for n in ("metrics.json.tmp", "trajectory.csv.tmp", "report.html.tmp", ".metrics.json.tmp"):
        (out / n).symlink_to(victim)
    o = tracker(["run", "s.toml", "--out", "out", "--quiet"], d)
    judge(cls, "planted symlinks", o, (0,))
    if victim.read_text() != "keep":
        record(cls, "planted symlink followed", False, "overwrote", "victim changed")
    shutil.rmtree(d, ignore_errors=True)
    # a folder of other files is never replaced
    d = workdir()
    (d / "out").mkdir()
    (d / "out" / "thesis.tex").write_text("precious")
    judge(cls, "--out holding other files", tracker(["run", "s.toml", "--out", "out"], d), (2,))
    shutil.rmtree(d, ignore_errors=True)


def full_disk(quick: bool) -> None:
    cls = "full disk (600 KiB tmpfs)"
    mnt = Path(tempfile.mkdtemp(prefix="fault-full-"))
    if os.geteuid() != 0 or subprocess.run(["mount", "-t", "tmpfs", "-o", "size=600k", "tmpfs",
                                            str(mnt)], capture_output=True).returncode != 0:
        print(f"({cls}: skipped, cannot mount a tmpfs here)")
        return
    try:
        (mnt / "s.toml").write_text(LONG.replace("3000.0", "120.0"))
        for extra in ([], ["--rrd"], ["--video", "--video-size", "320x240"])[: 2 if quick else 3]:
            for n in range(1 if quick else 3):
                o = tracker(["run", "s.toml", "--out", "o", "--quiet", *extra], mnt, timeout=300)
                name = f"run {' '.join(extra) or '(files only)'} #{n + 1}"
                judge(cls, name, o, (1,), must_say="error:")
                left = [p.name for p in mnt.rglob("*") if p.name.endswith((".tmp", ".partial"))]
                complete_lie = False
                if (mnt / "o" / "metrics.json").exists():
                    m = json.loads((mnt / "o" / "metrics.json").read_text() or "{}")
                    complete_lie = m.get("complete") and not all(
                        p.stat().st_size > 0 for p in (mnt / "o").rglob("*") if p.is_file())
                if left or complete_lie:
                    record(cls, name + " leaves no temp/lie", False, "left files",
                           f"left {left}, complete-but-broken {complete_lie}")
                shutil.rmtree(mnt / "o", ignore_errors=True)
    finally:
        subprocess.run(["umount", str(mnt)], capture_output=True)
        shutil.rmtree(mnt, ignore_errors=True)


def interruptions(quick: bool) -> None:
    cls = "interrupted runs"
    for sig, want in ((signal.SIGINT, 130), (signal.SIGTERM, 143)):
        for delay in ((4.0,) if quick else (3.0, 5.0, 8.0)):
            d = workdir()
            (d / "long.toml").write_text(LONG)
            o = tracker(["run", "long.toml", "--out", "out", "--quiet"], d,
                        signal_after=(delay, sig))
            name = f"{signal.Signals(sig).name} after {delay} s"
            judge(cls, name, o, (want, 130 if want == 143 else want))
            m = d / "out" / "metrics.json"
            if o.code == want:
                data = json.loads(m.read_text()) if m.exists() else {}
                early = not (d / "out").exists() and "no output folder half written" in o.err
                if early:  # the signal came before the loop began: nothing simulated to keep
                    TALLY[cls].gives.add("before the loop: nothing written")
                elif not (data.get("complete") and data.get("failed")):
                    record(cls, name + " (what was simulated)", False, "lost",
                           f"metrics: {sorted(data)[:5]}")
                else:
                    TALLY[cls].gives.add("folder complete, failed: true")
            shutil.rmtree(d, ignore_errors=True)
    for delay in ((3.0,) if quick else (1.0, 3.0, 6.0)):
        d = workdir()
        (d / "long.toml").write_text(LONG)
        judge(cls, "first run", tracker(["run", "s.toml", "--out", "out", "--quiet"], d), (0,))
        before = {p.name: p.read_bytes() for p in (d / "out").rglob("*") if p.is_file()}
        o = tracker(["run", "long.toml", "--out", "out", "--quiet"], d,
                    signal_after=(delay, signal.SIGKILL))
        after = {p.name: p.read_bytes() for p in (d / "out").rglob("*") if p.is_file()}
        record(cls, f"kill -9 after {delay} s re-running into --out", after == before,
               "old folder intact" if after == before else "mixed", "folder changed")
        shutil.rmtree(d, ignore_errors=True)
    # MuJoCo's log never lands in the working folder
    d = workdir()
    o = tracker(["run", "s.toml", "--backend", "physics", "--out", "out", "--quiet"], d)
    judge(cls, "physics run: no MUJOCO_LOG.TXT", o, (0, 1))


def sweeps(quick: bool) -> None:
    cls = "sweeps"
    args = ["sweep", "s.toml", "--vary", "guidance.N=1,3", "--trials", "3", "--workers", "1",
            "--out", "out", "--quiet"]
    for damage in ("garbage", "empty", "truncated", "journal-row", "journal-garbage"):
        d = workdir()
        judge(cls, "first sweep", tracker(args, d), (0,))
        res, journal = d / "out" / "results.parquet", d / "out" / "results.journal.jsonl"
        data = res.read_bytes()
        if damage == "garbage":
            res.write_bytes(b"garbage")
        elif damage == "empty":
            res.write_bytes(b"")
        elif damage == "truncated":
            res.write_bytes(data[: len(data) // 2])
        else:
            row = {"trial_id": "guidance.N=1.0|ideal|0", "cell": "guidance.N=1.0",
                   "guidance.N": 1.0, "backend": "ideal", "trial": 0, "seed": 1,
                   "captured": "yes" if damage == "journal-row" else None}
            journal.write_text((json.dumps(row) if damage == "journal-row" else "%%%") + "\n")
        o = tracker(args[:5] + ["5"] + args[6:], d)
        judge(cls, f"resume after {damage}", o, (0,), must_say="warning" if damage not in
              ("journal-garbage",) else None)
        shutil.rmtree(d, ignore_errors=True)
    d = workdir()
    judge(cls, "first sweep", tracker(args, d), (0,))
    other = ["sweep", "s.toml", "--vary", "guidance.N=1,5", "--trials", "3", "--workers", "1",
             "--out", "out", "--quiet"]
    judge(cls, "another grid into the same --out", tracker(other, d), (2,), must_say="3.0")
    shutil.rmtree(d, ignore_errors=True)
    d = workdir()
    (d / "slow.toml").write_text(LONG.replace("3000.0", "300.0"))
    slow = ["sweep", "slow.toml", "--vary", "guidance.N=1,2,3,4", "--trials", "2", "--workers",
            "2", "--out", "out", "--quiet"]
    first = subprocess.Popen([sys.executable, "-m", "tracker", *slow], cwd=d,
                             stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                             env={**os.environ, "PYTHONPATH": str(ROOT)})
    time.sleep(5.0)
    judge(cls, "a second sweep into an --out in use", tracker(slow, d), (2,),
          must_say="another sweep")
    first.kill()
    first.wait()
    shutil.rmtree(d, ignore_errors=True)
    for n in range(2 if quick else 6):
        d = workdir()
        (d / "slow.toml").write_text(LONG.replace("3000.0", "300.0"))
        proc = subprocess.Popen([sys.executable, "-m", "tracker", *slow], cwd=d,
                                stdout=subprocess.DEVNULL, stderr=subprocess.PIPE,
                                env={**os.environ, "PYTHONPATH": str(ROOT)})
        time.sleep(4.0 + n)
        proc.send_signal(signal.SIGINT)
        time.sleep(0.2 + 0.3 * n)
        proc.send_signal(signal.SIGINT)
        try:
            _, err = proc.communicate(timeout=30)
            ok = proc.returncode in (130, -2) and b"Traceback" not in err
            record(cls, f"Ctrl-C twice #{n + 1}", ok, f"exit {proc.returncode}",
                   err.decode()[-200:])
        except subprocess.TimeoutExpired:
            proc.kill()
            record(cls, f"Ctrl-C twice #{n + 1}", False, "hang", "no exit within 30 s")
        shutil.rmtree(d, ignore_errors=True)


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="fewer repeats (about a minute)")
    args = ap.parse_args()
    t0 = time.monotonic()
    numbers()
    files_class()
    options(args.quick)
    outputs_class(args.quick)
    interruptions(args.quick)
    sweeps(args.quick)
    full_disk(args.quick)
    width = max(len(k) for k in TALLY)
    print(f"\n{'class':<{width}}  tried  as they must  what they give")
    for k, t in TALLY.items():
        print(f"{k:<{width}}  {t.tried:>5}  {t.ok:>12}  {', '.join(sorted(t.gives))}")
    total = sum(t.tried for t in TALLY.values())
    good = sum(t.ok for t in TALLY.values())
    print(f"{'all':<{width}}  {total:>5}  {good:>12}   ({time.monotonic() - t0:.0f} s)")
    for k, t in TALLY.items():
        for line in t.bad:
            print(f"  NOT OK [{k}] {line}")
    return 0 if good == total else 1


if __name__ == "__main__":
    sys.exit(main())
