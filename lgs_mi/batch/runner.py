"""The batch driver: one Ray task per subject and step, the manifest, the progress lines and the summary.

Every step still to run is submitted at once; a subject's steps are chained by handing each task the result of the
one before (Ray starts a task when its arguments are ready and a worker has its ``num_cpus`` / ``num_gpus``), so
stage 2 of one subject runs while stage 1 of another does. A worker that dies (killed, out of memory, node lost) is
retried by Ray up to ``retries`` times, and the retried task resumes from the step's last checkpoint. Ray is local
(``ray.init()`` on this machine) unless ``address`` or ``RAY_ADDRESS`` names a cluster.
"""
from __future__ import annotations

import os
import statistics
import time
from dataclasses import dataclass
from pathlib import Path

from .manifest import Manifest, settings_hash


@dataclass
class BatchOptions:
    cpus_per_task: float = 1.0
    gpus_per_task: float = 0.0
    retries: int = 2              # Ray retries of a task whose worker died
    address: str = ""             # ray://HOST:PORT or HOST:PORT of a running cluster; '' = RAY_ADDRESS or local
    workers: int = 0              # CPUs of the local Ray (0: every core)
    variant: str | None = None    # Mitsuba variant of the workers (llvm_ad_rgb / cuda_ad_rgb)
    progress_every: float = 30.0  # seconds between progress lines while nothing finishes

    def validate(self) -> "BatchOptions":
        if not self.cpus_per_task > 0:
            raise ValueError(f"--cpus-per-task must be > 0, got {self.cpus_per_task}")
        if self.gpus_per_task < 0:
            raise ValueError(f"--gpus-per-task must be ≥ 0, got {self.gpus_per_task}")
        if self.retries < 0:
            raise ValueError(f"--retries must be ≥ 0, got {self.retries}")
        if self.workers < 0:
            raise ValueError(f"--workers must be ≥ 0, got {self.workers}")
        return self


def _start_ray(opts: BatchOptions):
    os.environ.setdefault("RAY_USAGE_STATS_ENABLED", "0")     # nothing leaves the machine
    # Ray starts its workers at nice 15, where beside any other job they starve (docs/batch.md): tasks run at the
    # priority the single commands run at
    os.environ.setdefault("RAY_worker_niceness", "0")
    try:
        import ray
    except ImportError:
        raise ValueError("lgs-mi batch needs Ray: pip install 'lgs-mi[batch]' (ray==2.60.0)") from None
    if ray.is_initialized():
        return ray, False
    address = opts.address or os.environ.get("RAY_ADDRESS", "")
    if address:
        ray.init(address=address, log_to_driver=False)
    else:    # 'local': a new Ray of our own, even where a cluster was started on this machine with 'ray start'
        ray.init(address="local", num_cpus=opts.workers or os.cpu_count(), include_dashboard=False,
                 log_to_driver=False)
    return ray, True


def _out_folder(out: Path) -> None:
    from ..outputs import kind_of, mark
    if out.exists() and not out.is_dir():
        raise ValueError(f"{out}: exists and is not a folder; -o names the batch folder")
    if out.is_dir() and any(out.iterdir()) and kind_of(out) != "batch":
        raise ValueError(f"{out}: exists and is not an lgs-mi batch folder; choose another -o")
    mark(out, "batch")


class _Lock:
    """``DIR/.lock`` (host and pid of the driver) while a batch runs: a second driver on the same folder is refused;
    a lock left by a driver that died on this host is taken over."""

    def __init__(self, out: Path):
        import socket
        self.path, self.me = out / ".lock", {"host": socket.gethostname(), "pid": os.getpid()}

    def __enter__(self):
        import json
        for _ in range(2):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                try:
                    other = json.loads(self.path.read_text())
                except ValueError:
                    other = {}
                if other.get("host") == self.me["host"] and not _alive(other.get("pid", -1)):
                    self.path.unlink(missing_ok=True)
                    continue
                raise ValueError(f"{self.path}: another lgs-mi batch runs in this folder ({other}); wait for it, or "
                                 f"remove the file if that driver is gone") from None
            with os.fdopen(fd, "w") as f:
                json.dump(self.me, f)
            return self
        raise ValueError(f"{self.path}: could not take the lock")

    def __exit__(self, *exc):
        self.path.unlink(missing_ok=True)


def _alive(pid: int) -> bool:
    if pid <= 0:            # os.kill(0 or -1, 0) would ask about a whole process group or every process
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _set_aside(folder: Path) -> Path:
    """Move a subject's stale output (made from another input or settings) to ``<folder>.old-<k>``: lgs-mi's own
    output, kept, never deleted."""
    k = 1
    while folder.with_name(f"{folder.name}.old-{k}").exists():
        k += 1
    dest = folder.with_name(f"{folder.name}.old-{k}")
    folder.rename(dest)
    return dest


def _fmt(seconds: float) -> str:
    s = int(round(seconds))
    return f"{s // 3600}h{s // 60 % 60:02d}m" if s >= 3600 else f"{s // 60}m{s % 60:02d}s"


class _Progress:
    """Counts of steps done / running / failed / skipped / waiting and a time estimate: the median seconds of the
    steps done so far (per step name) for each step left, spread over the slots the cluster has for this batch's
    tasks. A skipped step (an earlier step of its subject failed) is not a failure of its own."""

    def __init__(self, total: int, slots: int):
        self.total, self.slots = total, max(1, slots)
        self.t0 = time.perf_counter()
        self.durations: dict = {}
        self.finished = self.failed = self.skipped = 0

    def done(self, step: str, r: dict) -> None:
        """A finished task's result (``_record``'s ``r``: with ``error``, ``skipped`` or ``seconds``)."""
        self.finished += 1
        if "error" in r:
            self.failed += 1
        elif "skipped" in r:
            self.skipped += 1
        else:
            self.durations.setdefault(step, []).append(r.get("seconds") or 0.0)

    def line(self, left_steps: list, running: int) -> str:
        every = [d for ds in self.durations.values() for d in ds]
        eta = ""
        if every:
            med = {s: statistics.median(ds) for s, ds in self.durations.items()}
            fallback = statistics.median(every)
            eta = f", ~{_fmt(sum(med.get(s, fallback) for s in left_steps) / self.slots)} left"
        waiting = self.total - self.finished - running
        done = self.finished - self.failed - self.skipped
        skipped = f", {self.skipped} skipped" if self.skipped else ""
        return (f"[batch] {done}/{self.total} steps done, {running} running, {self.failed} failed{skipped}, "
                f"{waiting} waiting; {_fmt(time.perf_counter() - self.t0)} elapsed{eta}")


def run_batch(kind: str, subjects: list, out_dir, opts: BatchOptions, progress=print) -> dict:
    """Run every step still to do of ``subjects`` (``batch.subjects``) into ``out_dir``; returns the summary of
    these subjects."""
    opts.validate()
    out = Path(out_dir).resolve()
    _out_folder(out)
    with _Lock(out):
        return _run(kind, subjects, out, opts, progress)


def _run(kind, subjects, out: Path, opts: BatchOptions, progress) -> dict:
    import shutil

    from .summary import write_summary
    from .tasks import done_on_disk, run_task
    manifest = Manifest(out / "manifest.json", kind)
    shutil.rmtree(out / ".tasks", ignore_errors=True)      # markers of a driver that died: no task of ours runs
    todo = {}
    for s in subjects:
        digest = manifest.content_hash(s.name, s.inputs)
        todo[s.name], stale = manifest.register(s.name, s.source, digest, settings_hash(s.settings), s.steps,
                                                lambda st, d=out / s.name: done_on_disk(kind, st, d))
        if stale and (out / s.name).exists():
            moved = _set_aside(out / s.name)
            manifest.subjects[s.name]["note"] += f"; the earlier output is kept in {moved.name}"
            progress(f"[batch] {s.name}: input or settings changed; its earlier output moved to {moved}")
    manifest.save()
    names = [s.name for s in subjects]
    n_steps = sum(len(v) for v in todo.values())
    skipped = sum(len(s.steps) for s in subjects) - n_steps
    progress(f"[batch] {kind}: {len(subjects)} subjects, {n_steps} steps to run"
             + (f" ({skipped} finished before, skipped)" if skipped else "") + f"; manifest {out / 'manifest.json'}")
    if not n_steps:
        return write_summary(out, manifest, kind, names)
    t_ray = time.perf_counter()
    ray, started = _start_ray(opts)
    res = ray.cluster_resources()
    progress(f"[batch] Ray up in {time.perf_counter() - t_ray:.1f} s: {res.get('CPU', 0):.0f} CPUs, "
             f"{res.get('GPU', 0):.0f} GPUs")
    # a task must fit on one node: one that asks more than the largest node holds waits for ever. The Ray this
    # call started will not grow, so that stops the batch before anything is submitted; a cluster given by
    # --address may scale up (an autoscaler), so there it is a warning
    nodes = [n.get("Resources", {}) for n in ray.nodes() if n.get("Alive")]
    short = [f"--{k.lower()}s-per-task {need:g} but the largest node has {most:g} {k}s"
             for k, need in (("CPU", opts.cpus_per_task), ("GPU", opts.gpus_per_task))
             if need > (most := max((r.get(k, 0) for r in nodes), default=0))]
    if short and started:
        ray.shutdown()
        raise ValueError("batch: " + "; ".join(short) + " (no task could ever start)")
    if short:
        progress("[batch] warning: " + "; ".join(short) + ": tasks wait until such a node joins")
    env = {"variant": opts.variant, "threads": max(1, int(opts.cpus_per_task))}
    remote = ray.remote(run_task)
    resources = dict(num_cpus=opts.cpus_per_task, num_gpus=opts.gpus_per_task, max_retries=opts.retries,
                     retry_exceptions=False)
    pending = {}          # ObjectRef -> (subject, step)
    by_name = {s.name: s for s in subjects}
    for name, steps in todo.items():
        prev = ()
        for i, step in enumerate(steps):
            ref = remote.options(name=f"{name}:{step}", **resources).remote(kind, step, name, by_name[name].job,
                                                                             str(out), i == 0, env, *prev)
            pending[ref] = (name, step)
            prev = (ref,)
    slots = int(res.get("CPU", 1) // opts.cpus_per_task)
    if opts.gpus_per_task:
        slots = min(slots, int(res.get("GPU", 0) // opts.gpus_per_task))
    meter = _Progress(n_steps, slots)
    last_line = time.perf_counter()
    running_seen = set()
    failed = {}           # subject -> its first failed step in this call
    try:
        while pending:
            ready, _ = ray.wait(list(pending), num_returns=len(pending), timeout=1.0)
            for ref in ready:
                name, step = pending.pop(ref)
                try:
                    r = ray.get(ref)
                except Exception as e:  # noqa: BLE001 — Ray's own failures: the worker died more than retries times
                    # (the subject's later steps then raise the same error without running)
                    r = {"step": step, "skipped": f"an earlier step failed ({failed[name]})"} if name in failed else \
                        {"step": step, "error": f"{type(e).__name__}: {str(e).splitlines()[0]}",
                         "attempt": opts.retries + 1}
                _record(manifest, name, step, r, progress)
                if "error" in r:
                    failed.setdefault(name, step)
                meter.done(step, r)
            running = {(n, s) for n, s in pending.values() if (out / ".tasks" / f"{n}.{s}.json").is_file()}
            for n, s in running - running_seen:
                manifest.update(n, s, state="running")
            if ready or running != running_seen:
                manifest.save()
            running_seen = running
            if ready or time.perf_counter() - last_line > opts.progress_every:
                progress(meter.line([s for _, s in pending.values()], len(running)))
                last_line = time.perf_counter()
    finally:
        for n, s in pending.values():          # interrupted driver: what was running is pending again
            if manifest.step(n, s)["state"] == "running":
                manifest.update(n, s, state="pending")
        manifest.save()
        if started:
            ray.shutdown()
    return write_summary(out, manifest, kind, names)


def _record(manifest: Manifest, name: str, step: str, r: dict, progress) -> None:
    """A finished task's result into its step's record; ``attempts`` counts every attempt of every call."""
    attempts = manifest.step(name, step).get("attempts", 0) + int(r.get("attempt", 0))
    if "skipped" in r:
        manifest.update(name, step, state="skipped", error=r["skipped"])
    elif "error" in r:
        manifest.update(name, step, state="failed", attempts=attempts, error=r["error"], seconds=r.get("seconds"))
        progress(f"[batch] {name}: {step} FAILED: {r['error']}")
    else:
        died = r["attempt"] - 1
        manifest.update(name, step, state="done", attempts=attempts, error=None, seconds=r["seconds"],
                        metrics=r["metrics"], **({"resumed_after_worker_death": died} if died else {}))
        progress(f"[batch] {name}: {step} done in {r['seconds']:.1f} s"
                 + (f" (attempt {r['attempt']}: resumed after its worker died)" if died else ""))
