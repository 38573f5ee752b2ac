"""Kill -9 trials of curation and training, and disk-full trials of curation: is anything lost or damaged?

    python benchmarks/kill_trials.py                          # 20 + 20 kill trials, disk-full trials, 40 videos
    python benchmarks/kill_trials.py --curation 2 --training 2 --disk-full 0   # a smoke run
    python benchmarks/kill_trials.py --out /tmp/k.json --max-videos 40 --epochs 4 --seed 1

Curation (``recipes/curate.py data.max_videos=N``, a fresh cache root per trial): the process is killed
with SIGKILL at a random moment of its build (uniform over the reference build's duration, measured from
the moment its temporary build folder appears, so that the kills land while curation writes; a build
that finishes before its kill is counted, shortens the window for later draws, and another trial runs,
until ``--curation`` kills landed). Then:
no cache entry may be visible unless complete and verified (``verify_cache_entry(..., "full")``: sizes
and CRC-32 of every byte); the recipe is run again and must succeed, leave no temporary folder, and
produce data files byte-identical (CRC-32) to an uninterrupted reference build.

Training (``recipes/train.py``, an explicit run directory per trial, the warm reference cache): killed
at a random moment: after a random number k of epochs (0 to epochs - 1; the kth save of ``last.pt``
seen), a delay uniform over one reference epoch (for k = 0: from half the reference time to the first
checkpoint, counted from the moment the run locks its directory, to one epoch after it). Progress
events rather than wall time place the kills, so a change of load does not push them past the end. Then
every checkpoint left must load (checksums verified), and the run is resumed (``resume=<run dir>`` in
the same directory: a stale lock is taken over; a run killed before its first checkpoint is started
again). The resumed run must succeed and end bit-identical to an uninterrupted reference run: the
weights of ``last.pt`` and ``best.pt`` (their SHA-256), the best epoch, ``best.pt`` holding that epoch
(``check_best``), no lock and no temporary file left. Everything runs on one intra-op thread
(``threads=1``, ``OMP_NUM_THREADS=1``) so that the reference is exact.

Disk full (``--disk-full``): curation into a small tmpfs (when this process may mount one, i.e. root),
the same with the up-front free-space check fooled (as if another process filled the disk after it:
the writes themselves fail), and under ``RLIMIT_FSIZE`` (any user) of several sizes; every run must
either succeed or exit with status 2 and one line on stderr, leave no half-written entry, and never die
of SIGBUS.

Training kills: ``--training`` kills at random moments that landed (runs that finish before their kill
are counted and repeated), then ``--targeted`` kills each in the middle of saving ``last.pt`` and of
copying it to ``best.pt`` (the moment the nth temporary file of that write appears).

How a trial's process is started (``--start``): ``fork`` (the default) forks a child of this script,
which imported the library once, and the child runs the recipe's ``run()`` on a hydra-composed config
inside the recipes' one-line wrapper: the same code as ``python recipes/<recipe>.py`` minus the 5-30 s
interpreter and ``import torch`` start-up per process on a loaded 2-core machine, and minus hydra's
run-directory callback (which tests/test_run_dir.py covers; ``run()`` claims the directory itself).
``subprocess`` starts ``python recipes/<recipe>.py`` for every process instead.

Results go to ``benchmarks/results/kill_trials.json`` (written atomically); docs/reliability.md quotes them.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import random
import resource
import shutil
import signal
import subprocess
import sys
import tempfile
import time
import zlib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results" / "kill_trials.json"
sys.path.insert(0, str(REPO))
ENV = {**os.environ, "OMP_NUM_THREADS": "1", "OMP_WAIT_POLICY": "PASSIVE", "HYDRA_FULL_ERROR": "1"}


def curate_cmd(cache: Path, run_dir: Path, max_videos: int) -> list[str]:
    return [sys.executable, str(REPO / "recipes" / "curate.py"), f"data.max_videos={max_videos}", "progress=false",
            f"data.cache_root={cache}", f"hydra.run.dir={run_dir}"]


def train_cmd(cache: Path, run_dir: Path, max_videos: int, epochs: int, *extra: str) -> list[str]:
    return [sys.executable, str(REPO / "recipes" / "train.py"), f"data.max_videos={max_videos}", f"epochs={epochs}",
            "batch_size=64", "logger=none", "threads=1", "progress=false", "seed=0", "optim.selection=[-loss]",
            f"data.cache_root={cache}",
            f"hydra.run.dir={run_dir}", *extra]


class Proc:
    """A trial's process: a forked child running a recipe's ``run()``, or a ``python recipes/...`` subprocess."""

    mode = "fork"
    recipes: dict = {}

    def __init__(self, cmd: list[str]):
        self.cmd, self.code, self.stderr = cmd, None, ""
        if self.mode == "subprocess":
            self.popen = subprocess.Popen(cmd, cwd=REPO, env=ENV, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
            return
        name = Path(cmd[1]).stem
        overrides = cmd[2:]
        run_dir = Path(next(o.split("=", 1)[1] for o in overrides if o.startswith("hydra.run.dir=")))
        self.err_path = Path(tempfile.mkstemp(prefix="kill_trial_err.")[1])
        self.pid = os.fork()
        if self.pid == 0:  # the child: never returns
            code = 1
            try:
                fd = os.open(self.err_path, os.O_WRONLY | os.O_TRUNC)
                os.dup2(fd, 2)
                os.dup2(os.open(os.devnull, os.O_WRONLY), 1)
                run_dir.mkdir(parents=True, exist_ok=True)
                os.chdir(run_dir)
                from hydra import compose, initialize_config_dir

                with initialize_config_dir(config_dir=str(REPO / "configs"), version_base="1.3"):
                    cfg = compose(config_name=name, overrides=[o for o in overrides if not o.startswith("hydra.")])
                from _cli import run_or_exit

                run_or_exit(self.recipes[name].run, cfg, __import__("logging").getLogger(name))
                code = 0
            except SystemExit as exit_:
                code = exit_.code if isinstance(exit_.code, int) else 1
            except BaseException:  # noqa: BLE001
                import traceback

                traceback.print_exc()
            finally:
                sys.stderr.flush()
                os._exit(code)

    def poll(self):
        if self.code is None:
            if self.mode == "subprocess":
                self.code = self.popen.poll()
            else:
                pid, status = os.waitpid(self.pid, os.WNOHANG)
                if pid:
                    self.code = os.waitstatus_to_exitcode(status)
        return self.code

    def kill(self):
        os.kill(self.popen.pid if self.mode == "subprocess" else self.pid, signal.SIGKILL)

    def wait(self) -> int:
        if self.mode == "subprocess":
            self.stderr = self.popen.communicate()[1]
            self.code = self.popen.returncode
        else:
            while self.poll() is None:
                time.sleep(0.005)
            self.stderr = self.err_path.read_text(errors="replace")
            self.err_path.unlink()
        return self.code


def load_recipes() -> None:
    import importlib.util

    sys.path.insert(0, str(REPO / "recipes"))
    for name in ("curate", "train"):
        spec = importlib.util.spec_from_file_location(f"{name}_recipe", REPO / "recipes" / f"{name}.py")
        module = importlib.util.module_from_spec(spec)
        spec.loader.exec_module(module)
        Proc.recipes[name] = module
    import torch

    torch.set_num_threads(1)  # no intra-op thread pool in the parent that forks


def run_to_end(cmd: list[str]) -> subprocess.CompletedProcess:
    proc = Proc(cmd)
    proc.wait()
    return subprocess.CompletedProcess(cmd, proc.code, "", proc.stderr)


def data_crcs(entry: Path) -> dict[str, str]:
    """CRC-32 of every data file of a cache entry (the memory-mapped tensors and the window lists)."""
    out = {}
    for path in sorted(entry.rglob("*")):
        if path.is_file() and (path.suffix == ".memmap" or path.name.endswith(".windows.npy")):
            out[path.relative_to(entry).as_posix()] = f"{zlib.crc32(path.read_bytes()):08x}"
    return out


def cache_state(cache: Path) -> dict:
    from ddn_rl.data.cache import CacheIntegrityError, is_complete
    from ddn_rl.data.dataset import verify_cache_entry

    folder = cache / "crosstask"
    entries = sorted(p for p in folder.iterdir() if p.is_dir()) if folder.is_dir() else []
    state = {"complete": [], "temporary": [], "partial_visible": [], "damaged": []}
    for entry in entries:
        if entry.name.startswith("."):
            state["temporary"].append(entry.name)
        elif not is_complete(entry):
            state["partial_visible"].append(entry.name)
        else:
            try:
                verify_cache_entry(entry, "full")
                state["complete"].append(entry.name)
            except CacheIntegrityError as err:
                state["damaged"].append(f"{entry.name}: {err}")
    return state


def kill_at(cmd: list[str], ready, delay: float, timeout: float = 600) -> dict:
    """Start ``cmd``, wait until ``ready()`` (polled every 5 ms; 1 ms once ``ready`` may come soon), sleep
    ``delay``, SIGKILL; what happened."""
    proc = Proc(cmd)
    t0 = time.monotonic()
    while not ready() and proc.poll() is None and time.monotonic() - t0 < timeout:
        time.sleep(0.001)
    t_ready = time.monotonic()
    while proc.poll() is None and time.monotonic() - t_ready < delay:
        time.sleep(0.002)
    killed = proc.poll() is None
    if killed:
        proc.kill()
    proc.wait()
    return {"killed": killed, "returncode": proc.code, "seconds_after_ready": round(time.monotonic() - t_ready, 3),
            "stderr_tail": "" if killed or proc.code == 0 else proc.stderr[-500:]}


def timed_run(cmd: list[str], ready, done, first=None) -> tuple[subprocess.CompletedProcess, float, float]:
    """Run ``cmd`` to the end; also the seconds from ``ready()`` becoming true to ``first()`` (default: at once)
    and to ``done()`` becoming true (the window a kill should fall in: the work, not the start-up and exit)."""
    proc = Proc(cmd)
    t_ready = t_first = t_done = None
    while proc.poll() is None:
        now = time.monotonic()
        if t_ready is None and ready():
            t_ready = now
        if t_ready is not None and t_first is None and (first is None or first()):
            t_first = now
        if t_ready is not None and t_done is None and done():
            t_done = now
        time.sleep(0.005)
    proc.wait()
    end = t_done or time.monotonic()
    start = t_ready or end
    return subprocess.CompletedProcess(cmd, proc.code, "", proc.stderr), (t_first or start) - start, end - start


def building(cache: Path):
    return lambda: any((cache / "crosstask").glob(".*.tmp-*")) if (cache / "crosstask").is_dir() else False


# ---- curation ----------------------------------------------------------------------------------------------
def curation_trials(work: Path, n: int, max_videos: int, rng: random.Random) -> tuple[dict, Path]:
    ref_cache = work / "ref_cache"
    proc, _, window = timed_run(curate_cmd(ref_cache, work / "ref_curate", max_videos), building(ref_cache),
                                lambda: any((ref_cache / "crosstask").glob("*/COMPLETE")))
    assert proc.returncode == 0, proc.stderr[-2000:]
    state = cache_state(ref_cache)
    (entry,) = state["complete"]
    reference = data_crcs(ref_cache / "crosstask" / entry)
    reference_window = window
    trials = []
    i = 0
    while sum(t["killed"] for t in trials) < n and i < 2 * n:  # n kills that landed (a run may finish first)
        cache = work / f"cur{i}"
        delay = rng.uniform(0.0, window)
        kill = kill_at(curate_cmd(cache, work / f"cur{i}_run", max_videos), building(cache), delay)
        after_kill = cache_state(cache)
        rerun = run_to_end(curate_cmd(cache, work / f"cur{i}_rerun", max_videos))
        after_rerun = cache_state(cache)
        identical = (rerun.returncode == 0 and len(after_rerun["complete"]) == 1
                     and data_crcs(cache / "crosstask" / after_rerun["complete"][0]) == reference)
        trials.append({"delay_s": round(delay, 3), **kill, "after_kill": after_kill, "rerun_returncode": rerun.returncode,
                       "after_rerun": after_rerun, "identical_to_reference": identical})
        if not kill["killed"]:  # the build was faster than the reference's: draw later kills from a shorter window
            window = min(window, 0.95 * delay)
        print(f"curation trial {i + 1}: kill at {delay:.2f} s of the build (killed={kill['killed']}), "
              f"after: {len(after_kill['complete'])} complete / {len(after_kill['temporary'])} temporary; "
              f"rerun rc {rerun.returncode}, identical {identical}", flush=True)
        shutil.rmtree(cache, ignore_errors=True)
        i += 1
    summary = {
        "trials": len(trials),
        "kills": sum(t["killed"] for t in trials),
        "reference_build_window_s": round(reference_window, 3),
        "final_kill_window_s": round(window, 3),
        "killed_while_building": sum(t["killed"] and not t["after_kill"]["complete"] for t in trials),
        "killed_after_the_entry_was_complete": sum(t["killed"] and bool(t["after_kill"]["complete"]) for t in trials),
        "finished_before_the_kill": sum(not t["killed"] for t in trials),
        "temporary_build_folders_left_by_the_kill": sum(len(t["after_kill"]["temporary"]) for t in trials),
        "partial_entries_visible": sum(len(t["after_kill"]["partial_visible"]) + len(t["after_rerun"]["partial_visible"]) for t in trials),
        "damaged_entries": sum(len(t["after_kill"]["damaged"]) + len(t["after_rerun"]["damaged"]) for t in trials),
        "reruns_ok": sum(t["rerun_returncode"] == 0 for t in trials),
        "temporary_folders_after_rerun": sum(len(t["after_rerun"]["temporary"]) for t in trials),
        "identical_to_reference": sum(t["identical_to_reference"] for t in trials),
        "per_trial": trials,
    }
    return summary, ref_cache


# ---- training ----------------------------------------------------------------------------------------------
class Trigger:
    """True once ``n`` distinct files matching ``pattern`` have been seen in ``folder`` (polled)."""

    def __init__(self, folder: Path, pattern: str, n: int):
        self.folder, self.pattern, self.n, self.seen = folder, pattern, n, set()

    def __call__(self) -> bool:
        self.seen.update(p.name for p in self.folder.glob(self.pattern)) if self.folder.is_dir() else None
        return len(self.seen) >= self.n


def run_state(run_dir: Path) -> dict:
    from ddn_rl.training.checkpoint import CheckpointError, check_best, held_epoch, load_checkpoint, recorded_best

    ckpts = run_dir / "checkpoints"
    state = {"lock_left": (run_dir / "run.lock").exists(), "temporary_files": sorted(
        p.name for p in [*run_dir.glob(".*.tmp"), *ckpts.glob(".*.tmp")]), "checkpoints": {}, "damaged": [],
        "best_behind_record": False}
    for path in sorted(ckpts.glob("*.pt")) if ckpts.is_dir() else []:
        try:
            payload = load_checkpoint(path)
            state["checkpoints"][path.name] = {"epoch": held_epoch(payload), "weights": payload["checksums"]["weights"]}
        except CheckpointError as err:
            state["damaged"].append(f"{path.name}: {err}")
    if (ckpts / "best.pt").is_file() and not state["damaged"]:
        try:
            check_best(ckpts / "best.pt")
        except CheckpointError:
            state["best_behind_record"] = True  # killed between writing last.pt and copying it to best.pt
    elif (ckpts / "last.pt").is_file() and not state["damaged"]:
        state["best_behind_record"] = recorded_best(load_checkpoint(ckpts / "last.pt")) is not None  # best.pt missing
    return state


def training_trials(work: Path, cache: Path, n: int, max_videos: int, epochs: int, rng: random.Random,
                    targeted: int = 0) -> dict:
    ref = work / "ref_train"
    proc, first, window = timed_run(train_cmd(cache, ref, max_videos, epochs), lambda: (ref / "run.lock").exists(),
                                    lambda: (ref / "results.json").exists(), lambda: (ref / "checkpoints").is_dir())
    assert proc.returncode == 0, proc.stderr[-2000:]
    reference = run_state(ref)
    ref_best_epoch = json.loads((ref / "results.json").read_text())["best_epoch"]
    trials = []
    plan = [("random", None)] * (2 * n) + [("saving last.pt", ".last.pt.*.tmp"), ("copying best.pt", ".best.pt.*.tmp")] * targeted
    i = 0
    for kind, pattern in plan:
        if kind == "random" and sum(t["killed"] for t in trials if t["kind"] == "random") >= n:
            continue  # n random kills landed (a run may finish before its kill)
        run_dir = work / f"train{i}"
        i += 1
        if pattern is None:  # after a random number k of epochs' checkpoints, a random moment of the next epoch
            k = rng.randint(0, epochs - 1)
            per_epoch = (window - first) / epochs
            if k == 0:
                delay = rng.uniform(0.5 * first, first + per_epoch)
                ready = (lambda d: lambda: (d / "run.lock").exists())(run_dir)
            else:
                delay = rng.uniform(0.0, per_epoch)
                ready = Trigger(run_dir / "checkpoints", ".last.pt.*.tmp", k)
        else:  # the moment the nth temporary file of that write is seen: kill in the middle of the write
            delay = 0.0
            ready = Trigger(run_dir / "checkpoints", pattern, rng.randint(2 if "best" in pattern else 1, epochs))
        kill = kill_at(train_cmd(cache, run_dir, max_videos, epochs), ready, delay)
        after_kill = run_state(run_dir)
        resume = [f"resume={run_dir}"] if "last.pt" in after_kill["checkpoints"] else []
        rerun = run_to_end(train_cmd(cache, run_dir, max_videos, epochs, *resume))
        after = run_state(run_dir)
        results = json.loads((run_dir / "results.json").read_text()) if (run_dir / "results.json").is_file() else {}
        same = (rerun.returncode == 0 and not after["damaged"] and not after["best_behind_record"]
                and after["checkpoints"] == reference["checkpoints"] and results.get("best_epoch") == ref_best_epoch
                and not after["lock_left"] and not after["temporary_files"])
        trials.append({"kind": kind, "delay_s": round(delay, 3), **kill, "after_kill": after_kill, "resumed": bool(resume),
                       "rerun_returncode": rerun.returncode, "rerun_stderr_tail": rerun.stderr[-500:] if rerun.returncode else "",
                       "after_rerun": after, "best_epoch": results.get("best_epoch"), "identical_to_reference": same})
        last = after_kill["checkpoints"].get("last.pt", {}).get("epoch")
        print(f"training trial {i} ({kind}): kill at {delay:.2f} s (killed={kill['killed']}), last.pt epoch {last}, "
              f"best behind record {after_kill['best_behind_record']}, temporary files {len(after_kill['temporary_files'])}; "
              f"{'resume' if resume else 'restart'} rc {rerun.returncode}, identical {same}", flush=True)
        shutil.rmtree(run_dir, ignore_errors=True)
    return {
        "trials": len(trials),
        "random_kills": sum(t["killed"] for t in trials if t["kind"] == "random"),
        "targeted_kills": {k: sum(t["killed"] for t in trials if t["kind"] == k) for k in ("saving last.pt", "copying best.pt")},
        "epochs": epochs,
        "reference_run_window_s": round(window, 3),
        "reference_first_checkpoint_s": round(first, 3),
        "reference_best_epoch": ref_best_epoch,
        "killed": sum(t["killed"] for t in trials),
        "killed_before_the_first_checkpoint": sum(t["killed"] and not t["after_kill"]["checkpoints"] for t in trials),
        "last_epoch_at_kill": sorted(t["after_kill"]["checkpoints"].get("last.pt", {}).get("epoch") or 0 for t in trials),
        "stale_locks_taken_over": sum(t["after_kill"]["lock_left"] and t["rerun_returncode"] == 0 for t in trials),
        "temporary_files_left_by_the_kill": sum(len(t["after_kill"]["temporary_files"]) for t in trials),
        "best_behind_its_record_after_the_kill": sum(t["after_kill"]["best_behind_record"] for t in trials),
        "damaged_checkpoints": sum(len(t["after_kill"]["damaged"]) + len(t["after_rerun"]["damaged"]) for t in trials),
        "resumed": sum(t["resumed"] for t in trials),
        "reruns_ok": sum(t["rerun_returncode"] == 0 for t in trials),
        "identical_to_reference": sum(t["identical_to_reference"] for t in trials),
        "per_trial": trials,
    }


# ---- disk full ---------------------------------------------------------------------------------------------
FILLED_AFTER_CHECK = """
import collections, runpy, shutil, sys
shutil.disk_usage = lambda path: collections.namedtuple("usage", "total used free")(1 << 40, 0, 1 << 40)
sys.argv = sys.argv[1:]  # [recipes/curate.py, overrides ...], as hydra expects
sys.path.insert(0, sys.argv[0].rsplit("/", 1)[0])
runpy.run_path(sys.argv[0], run_name="__main__")
"""


def _can_mount() -> bool:
    return hasattr(os, "geteuid") and os.geteuid() == 0 and shutil.which("mount") is not None


def disk_full_trials(work: Path, max_videos: int, sizes_mib: dict[str, list[float]]) -> dict:
    rows = []

    def check(kind: str, size: float, cache: Path, preexec=None, filled_after_check=False):
        cmd = curate_cmd(cache, work / "df_run", max_videos)
        if filled_after_check:  # the up-front check sees plenty of room (as if another process filled the disk later)
            cmd = [sys.executable, "-c", FILLED_AFTER_CHECK, *cmd[1:]]
        proc = subprocess.run(cmd, cwd=REPO, env=ENV, capture_output=True, text=True, timeout=600, preexec_fn=preexec)
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        state = cache_state(cache) if cache.exists() else {"complete": [], "temporary": [], "partial_visible": [], "damaged": []}
        rows.append({"kind": kind, "size_mib": size, "returncode": proc.returncode, "sigbus": proc.returncode == -signal.SIGBUS,
                     "stderr_lines": len(lines), "error": lines[-1][:300] if proc.returncode else "",
                     "complete": len(state["complete"]), "temporary_left": len(state["temporary"]),
                     "partial_visible": len(state["partial_visible"]), "damaged": len(state["damaged"])})
        print(f"disk full ({kind} {size} MiB): rc {proc.returncode}, {rows[-1]['error'][:120]}", flush=True)

    if _can_mount():
        for filled in (False, True):
            for size in sizes_mib["tmpfs"]:
                mount = work / f"tmpfs{size}{'f' if filled else ''}"
                mount.mkdir()
                if subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={int(size * 1024)}k", "tmpfs", str(mount)]).returncode:
                    break
                try:
                    check("tmpfs, filled after the check" if filled else "tmpfs", size, mount / "cache", filled_after_check=filled)
                finally:
                    subprocess.run(["umount", str(mount)])
    for size in sizes_mib["rlimit"]:
        limit = int(size * (1 << 20))

        def preexec(limit=limit):
            signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

        cache = work / f"rlimit{size}"
        check("RLIMIT_FSIZE", size, cache, preexec)
        shutil.rmtree(cache, ignore_errors=True)
    return {
        "runs": len(rows),
        "succeeded": sum(r["returncode"] == 0 for r in rows),
        "refused_in_one_line": sum(r["returncode"] == 2 and r["stderr_lines"] == 1 for r in rows),
        "sigbus": sum(r["sigbus"] for r in rows),
        "other_failures": sum(r["returncode"] not in (0, 2) or (r["returncode"] == 2 and r["stderr_lines"] != 1) for r in rows),
        "half_written_entries": sum(r["partial_visible"] + r["damaged"] + r["temporary_left"] for r in rows),
        "per_run": rows,
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--curation", type=int, default=20, help="kill trials of curation")
    parser.add_argument("--training", type=int, default=20, help="kill trials of training")
    parser.add_argument("--targeted", type=int, default=5,
                        help="training kills in the middle of saving last.pt and of copying best.pt (each)")
    parser.add_argument("--disk-full", type=int, default=1, help="1: run the disk-full trials, 0: skip them")
    parser.add_argument("--max-videos", type=int, default=40)
    parser.add_argument("--epochs", type=int, default=4)
    parser.add_argument("--seed", type=int, default=0, help="seeds the kill times")
    parser.add_argument("--start", choices=("fork", "subprocess"), default="fork", help="how each trial's process starts")
    parser.add_argument("--out", type=Path, default=RESULTS)
    args = parser.parse_args()
    Proc.mode = args.start
    if args.start == "fork":
        load_recipes()

    from ddn_rl.utils.io import atomic_write_json

    rng = random.Random(args.seed)
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="kill_trials.") as tmp:
        work = Path(tmp)
        curation, cache = curation_trials(work, args.curation, args.max_videos, rng)
        training = training_trials(work, cache, args.training, args.max_videos, args.epochs, rng, args.targeted)
        sizes = {"tmpfs": [1, 3, 5, 7, 7.5, 8, 12], "rlimit": [0.25, 0.5, 1, 2, 3]}
        disk = disk_full_trials(work, args.max_videos, sizes) if args.disk_full else None
    result = {
        "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]),
        "start": args.start,
        "max_videos": args.max_videos,
        "seed": args.seed,
        "curation": curation,
        "training": training,
        "disk_full": disk,
        "seconds": round(time.perf_counter() - t0, 1),
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(), "python": platform.python_version()},
    }
    atomic_write_json(args.out, result)
    c, t = curation, training
    print(f"\ncuration: {c['trials']} trials, {c['kills']} kills ({c['killed_while_building']} mid-build), {c['partial_entries_visible']} partial "
          f"/ {c['damaged_entries']} damaged entries, {c['reruns_ok']} reruns ok, {c['identical_to_reference']} identical")
    print(f"training: {t['trials']} trials, {t['killed']} kills, {t['damaged_checkpoints']} damaged checkpoints, {t['best_behind_its_record_after_the_kill']} "
          f"best.pt behind its record (repaired), {t['reruns_ok']} resumes ok, {t['identical_to_reference']} identical")
    if disk:
        print(f"disk full: {disk['runs']} runs, {disk['succeeded']} ok, {disk['refused_in_one_line']} refused in one line, "
              f"{disk['sigbus']} SIGBUS, {disk['half_written_entries']} half-written")
    print(f"results: {args.out} ({result['seconds']} s)")


if __name__ == "__main__":
    main()
