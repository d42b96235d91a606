"""Run logs before and after the move to the Foxglove SDK: size, writing cost, a kill.

1. One simulated run (``relaynav run``'s task) logged by the current writer, with every
   writer call timed: the share of the run's wall time spent logging.
2. The same steps (poses, features, velocities, the frames decoded from that log)
   replayed into the current writer and into the earlier JSON-schema writer (taken from
   the git history at ``--legacy-commit``): file size and writing cost per step of each.
3. Each writer in a child process killed with SIGKILL after half the steps: how many of
   the written steps ``relaynav review`` recovers.

Usage: python tools/bench_logs.py [--robot xarm6|free] [--features image|ideal]
       [--size WxH] [--max-time S] [--json OUT.json]
Run from a git checkout (step 2 reads the earlier writer with ``git show``).
"""

from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path


ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

LEGACY_FILES = ("relaynav/logs/writer.py", "relaynav/logs/schemas.py", "relaynav/logs/_transforms.py")


def legacy_writer_class(commit: str, where: Path):
    """The RunLogWriter of ``commit``, loaded as the package ``legacy_logs`` in ``where``."""
    pkg = where / "legacy_logs"
    pkg.mkdir(parents=True, exist_ok=True)
    (pkg / "__init__.py").write_text("")
    for f in LEGACY_FILES:
        text = subprocess.run(["git", "show", f"{commit}:{f}"], cwd=ROOT, check=True, capture_output=True,
                              text=True).stdout
        text = text.replace("from relaynav.logs import schemas as S", "from legacy_logs import schemas as S")
        text = text.replace("from relaynav.logs._transforms import", "from legacy_logs._transforms import")
        (pkg / Path(f).name).write_text(text)
    sys.path.insert(0, str(where))
    from legacy_logs.writer import RunLogWriter as Legacy

    return Legacy


class Recorder:
    """Wraps RunLogWriter's methods: times every call, keeps every log_step's inputs."""

    def __init__(self):
        self.seconds = 0.0
        self.calls = []
        self.init_kw = None
        self.plan = None

    def install(self):
        from relaynav.logs import writer as W

        cls = W.RunLogWriter
        rec = self
        self._originals = {}
        for name in ("__init__", "log_plan", "log_step", "finish"):
            orig = self._originals[name] = getattr(cls, name)

            def wrapped(self_, *a, _orig=orig, _name=name, **kw):
                if _name == "__init__":
                    rec.init_kw = dict(kw)
                elif _name == "log_step":
                    rec.calls.append((a, kw))
                elif _name == "log_plan":
                    rec.plan = (a, kw)
                t0 = time.perf_counter()
                try:
                    return _orig(self_, *a, **kw)
                finally:
                    rec.seconds += time.perf_counter() - t0

            setattr(cls, name, wrapped)

    def uninstall(self):
        from relaynav.logs import writer as W

        for name, orig in self._originals.items():
            setattr(W.RunLogWriter, name, orig)
        self._originals = {}

    def __getstate__(self):
        return {"seconds": self.seconds, "calls": self.calls, "init_kw": self.init_kw, "plan": self.plan,
                "step_period_s": getattr(self, "step_period_s", 0.0)}


def replay(cls, path, rec, steps=None, progress=None):
    """Write the recorded run with ``cls``; returns (seconds in log_step, total seconds)."""
    kw = {k: v for k, v in rec.init_kw.items() if k not in ("live_port", "live_host", "start_unix_ns")}
    t0 = time.perf_counter()
    w = cls(path, **kw)
    if rec.plan is not None:
        w.log_plan(*rec.plan[0], **rec.plan[1])
    step_s = 0.0
    for k, (a, skw) in enumerate(rec.calls[:steps]):
        t1 = time.perf_counter()
        w.log_step(*a, **skw)
        step_s += time.perf_counter() - t1
        if progress:
            progress(k + 1)
    if steps is None:
        w.finish("converged")
    return step_s, time.perf_counter() - t0


def kill_child(which: str, rec_file: Path, out: Path, legacy_dir: Path, commit: str) -> None:
    """Child process: replay the run at its own pace, printing each step, until killed."""
    import pickle

    rec = pickle.loads(rec_file.read_bytes())
    if which == "legacy":
        cls = legacy_writer_class(commit, legacy_dir)
    else:
        from relaynav.logs import RunLogWriter as cls

    def step_done(k):
        print(k, flush=True)
        time.sleep(rec.step_period_s)

    replay(cls, out, rec, progress=step_done)
    time.sleep(600)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--robot", default="xarm6", choices=["xarm6", "free"])
    ap.add_argument("--features", default="image", choices=["image", "ideal"])
    ap.add_argument("--size", default="640x480")
    ap.add_argument("--max-time", type=float, default=20.0)
    ap.add_argument("--renderer", default="auto")
    ap.add_argument("--legacy-commit", default="6cdba0a", help="a commit with the JSON-schema writer")
    ap.add_argument("--json", help="write the numbers here")
    ap.add_argument("--kill-child", nargs=4, help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.kill_child:
        which, rec_file, out, legacy_dir = args.kill_child
        kill_child(which, Path(rec_file), Path(out), Path(legacy_dir), args.legacy_commit)
        return 0

    import pickle

    from relaynav.logs import RunLogWriter, review_log
    from relaynav.tasks import TaskConfig, run_task

    W, H = (int(v) for v in args.size.split("x"))
    tmp = Path(tempfile.mkdtemp(prefix="bench-logs-"))
    rec = Recorder()
    rec.install()
    cfg = TaskConfig(robot=args.robot, features=args.features, renderer=args.renderer, width_px=W, height_px=H,
                     max_time_s=args.max_time)
    t0 = time.perf_counter()
    result = run_task(cfg, log_path=tmp / "run.mcap")
    run_s = time.perf_counter() - t0
    m = len(rec.calls)
    print(f"run: {result.metrics.status}, {m} steps at {W}x{H} ({args.robot}, {args.features} features), "
          f"{run_s:.2f} s wall; logging (every writer call) {rec.seconds:.2f} s = "
          f"{100 * rec.seconds / run_s:.1f} % of the run")

    rec.uninstall()
    rec.step_period_s = run_s / max(m, 1)       # the kill test writes at the run's own pace
    Legacy = legacy_writer_class(args.legacy_commit, tmp)
    out = {"steps": m, "size": args.size, "robot": args.robot, "features": args.features,
           "run_wall_s": run_s, "logging_s": rec.seconds, "logging_share": rec.seconds / run_s}
    best = {}
    writers = (("sdk", RunLogWriter), ("legacy_json", Legacy))
    for _ in range(5):              # interleaved, best of 5: other processes share the CPU
        for name, cls in writers:
            p = tmp / f"{name}.mcap"
            p.unlink(missing_ok=True)
            step_s, total_s = replay(cls, p, rec)
            if name not in best or step_s < best[name][0]:
                best[name] = (step_s, total_s)
    for name, _cls in writers:
        size = (tmp / f"{name}.mcap").stat().st_size
        step_s, total_s = best[name]
        out[name] = {"bytes": size, "bytes_per_step": size / m, "ms_per_step": 1e3 * step_s / m,
                     "total_s": total_s}
        print(f"{name:12s} {size / 1e6:8.2f} MB  {size / m / 1e3:7.1f} kB/step  "
              f"{1e3 * step_s / m:6.2f} ms/step (log_step, best of 5 interleaved)")

    rec_file = tmp / "rec.pickle"
    rec_file.write_bytes(pickle.dumps(rec))
    half = m // 2
    for name in ("sdk", "legacy"):
        path = tmp / f"killed-{name}.mcap"
        child = subprocess.Popen([sys.executable, __file__, "--legacy-commit", args.legacy_commit, "--kill-child",
                                  name, str(rec_file), str(path), str(tmp / f"legacy-{name}")],
                                 stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
        while int(child.stdout.readline().strip() or -1) < half:   # killed mid-run, after step `half`
            if child.poll() is not None:
                raise SystemExit(f"the {name} child ended before step {half}")
        os.kill(child.pid, signal.SIGKILL)
        child.wait()
        log = review_log(path).log
        out[f"kill_{name}"] = {"written": half, "recovered": log.steps, "bytes": path.stat().st_size}
        print(f"kill -9 after {half} steps ({name}): {log.steps} steps recovered, "
              f"{path.stat().st_size / 1e6:.2f} MB on disk")
    if args.json:
        Path(args.json).write_text(json.dumps(out, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
