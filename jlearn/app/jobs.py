"""Running one job: its locked folder, resume (a finished job whose file passes its checks
is skipped), its runs with progress, and its files (config.yaml, the results file and its
summary, each written atomically).

A reaching job batches all runs x noise levels of one method in one `run_batch` call (in
lockstep or a loop per run: jlearn.runner.lanes); a driving job runs the scenario with its seeds
vmapped and writes its tables and figures.
"""

import contextlib
import dataclasses
import os
import sys
import time
from typing import Any, Dict, Optional

import numpy as np
from omegaconf import DictConfig, OmegaConf

from jlearn import results
from jlearn.app.backend import setup_jax, start_backend
from jlearn.app.identity import job_tag, signature
from jlearn.app.paths import CONFIG_FILE, LOCK_FILE, RESULTS_FILE, job_dir
from jlearn.app.schemas import (JaxConf, _check, _node_of, experiment_config, experiment_kind,
                                to_drive_config, to_plain, to_reach_config, validate)


def lanes_mode(lanes: str, learns: bool) -> str:
    """The lanes mode a job ran with ("auto" resolved for this backend; jlearn.runner.lanes)."""
    from jlearn.runner import lanes as lanes_lib

    return lanes_lib.resolve(lanes, learns)


def run_keys(seed: int, first_run: int, runs: int):
    """Run i's key is fold_in(PRNGKey(seed), i): a run does not depend on how many ran."""
    import jax

    ids = np.arange(first_run, first_run + runs)
    return jax.vmap(lambda i: jax.random.fold_in(jax.random.PRNGKey(seed), i))(ids), ids



def show_progress(enabled: bool) -> bool:
    """Whether to draw progress bars: `progress` is on and stderr, where tqdm draws, is a
    terminal (a redirected log gets no escape codes)."""
    return bool(enabled) and sys.stderr.isatty()


def _progress_bar(desc: str, enabled: bool):
    from tqdm.auto import tqdm

    bar = tqdm(desc=desc, unit="target", leave=False, disable=not enabled, dynamic_ncols=True)

    def progress(done, total):
        bar.total = int(total)
        bar.n = int(done)
        bar.refresh()

    return bar, progress


def log(msg: str) -> None:
    print(f"[jlearn] {msg}", flush=True)


def finished(path: str, sig: Dict[str, Any], expect: Dict[str, Any], label: str) -> bool:
    """Whether `path` holds this job's results and they pass every check; says why not."""
    if not os.path.exists(path):
        return False
    try:
        results.validate(path, sig, expect)
        job_files_current(path, sig)
    except results.ResultsError as e:
        log(f"{label}: redoing the job: {e}")
        return False
    return True


def job_files_current(path: str, sig: Dict[str, Any]) -> None:
    """ResultsError where the job's other files do not go with its results file `path`:
    its config.yaml missing or not holding the signature's config nodes."""
    problems = results.check_config_file(os.path.dirname(path), sig)
    if problems:
        raise results.ResultsError("; ".join(problems))


class LockTimeout(TimeoutError):
    """A job folder's lock was still held by another process when lock_timeout ran out."""


def _lock_file(path: str) -> Optional[int]:
    """A descriptor holding the exclusive flock of the file at `path` (created if absent), or
    None while another process holds it. A holder removes the file before it unlocks
    (job_lock), so a descriptor locked after that is of a file no longer at `path`: it is
    dropped and the file there now is tried."""
    import fcntl

    while True:
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            os.close(fd)
            return None
        except BaseException:
            os.close(fd)
            raise
        try:
            here = os.path.samestat(os.fstat(fd), os.stat(path))
        except FileNotFoundError:
            here = False
        if here:
            return fd
        os.close(fd)


@contextlib.contextmanager
def job_lock(out_dir: str, timeout: float = -1.0, poll: float = 0.05):
    """Hold the job folder's lock file (LOCK_FILE) while the block runs and remove it after; a
    second process waits (timeout s, -1: for ever) and says so.

    Raises LockTimeout when the wait runs out."""
    os.makedirs(out_dir, exist_ok=True)
    path = os.path.join(out_dir, LOCK_FILE)
    fd = _lock_file(path)
    if fd is None:
        log(f"{out_dir} is being written by another process; waiting for it")
        deadline = None if timeout < 0 else time.monotonic() + timeout
        while fd is None:
            if deadline is not None and time.monotonic() >= deadline:
                raise LockTimeout(f"{out_dir}: another process still holds it after {timeout} s")
            time.sleep(poll)
            fd = _lock_file(path)
    try:
        yield
    finally:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(path)  # before unlocking (_lock_file)
        os.close(fd)  # unlocks


def reach_expect(cfg: DictConfig, rcfg) -> Dict[str, Any]:
    """Shapes and bounds of a reaching job's arrays, from its config."""
    return {"S": len(cfg.noise.levels), "R": int(cfg.experiment.runs),
            "T": int(rcfg.n_targets), "max_moves": int(rcfg.max_moves),
            "tol": float(rcfg.tol), "sigmas": list(cfg.noise.levels)}


def _asdict(obj) -> Any:
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {f.name: _asdict(getattr(obj, f.name)) for f in dataclasses.fields(obj)}
    if isinstance(obj, (tuple, list)):
        return [_asdict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: _asdict(v) for k, v in obj.items()}
    return obj


def _save_job(cfg: DictConfig, out_dir: str, path: str, arrays, meta, problems, label: str,
              rows=None):
    """A job's files: fail on the arrays' check problems, else config.yaml, the results
    file and its summary (results.save_summary; rows: a driving job's metric rows) in
    out_dir, each atomic."""
    if problems:
        raise RuntimeError(f"{label}: the run's arrays fail their checks: {'; '.join(problems)}")
    os.makedirs(out_dir, exist_ok=True)
    results.save_text(os.path.join(out_dir, CONFIG_FILE), OmegaConf.to_yaml(cfg, resolve=True))
    results.save(path, arrays, meta)
    results.save_summary(out_dir, arrays, meta, rows)


def _keep_summary(out_dir: str, arrays, meta, rows_of=None) -> None:
    """A finished job's summary, written again where it is missing or not of its full file
    (rows_of: a driving job's metric rows, computed only then)."""
    if not results.summary_current(out_dir, meta):
        results.save_summary(out_dir, arrays, meta, rows_of() if rows_of else None)


def _run_batched(run_batch, cfg: DictConfig, ecfg, label: str):
    """A reaching job's runs: (keys, run ids, sigmas, arrays, seconds) of
    run_batch(ecfg, keys, sigmas) with the job's keys, noise levels, progress bar and lanes."""
    e = cfg.experiment
    keys, ids = run_keys(e.seed, e.first_run, e.runs)
    sigmas = np.asarray(cfg.noise.levels, dtype=float)
    shown = show_progress(cfg.progress)
    bar, progress = _progress_bar(f"{label} targets", shown)
    t0 = time.time()
    res = run_batch(ecfg, keys, sigmas, progress=progress if shown else None,
                    lanes=cfg.lanes, fused=cfg.kernel == "fused")
    arrays = {k: np.asarray(v) for k, v in res._asdict().items()}
    elapsed = time.time() - t0
    bar.close()
    return keys, ids, sigmas, arrays, elapsed


def run_reach(cfg: DictConfig, out_dir: str) -> Dict[str, Any]:
    """One reaching job: all runs x noise levels of one method in one `run_batch` call."""
    from jlearn import reach

    rcfg = to_reach_config(cfg)
    sig = signature(cfg)
    path = os.path.join(out_dir, RESULTS_FILE)
    expect = reach_expect(cfg, rcfg)
    label = cfg.method.name
    if cfg.resume and finished(path, sig, expect, label):
        _keep_summary(out_dir, *results.load(path))
        log(f"{label}: finished results in {path}, skipped")
        return {"skipped": True, "path": path}
    import jax

    e = cfg.experiment
    keys, ids, sigmas, arrays, elapsed = _run_batched(reach.run_batch, cfg, rcfg, label)
    meta = {
        "experiment": "reach", "sweep_name": cfg.sweep_name, "label": label, "tag": job_tag(),
        "method": rcfg.method, "jacobian": rcfg.jacobian, "precision": rcfg.precision,
        "wrap": rcfg.wrap, "sigmas": sigmas.tolist(), "noise_labels": list(cfg.noise.labels),
        "run_ids": ids.tolist(), "seed": int(e.seed), "max_moves": int(rcfg.max_moves),
        "tol": float(rcfg.tol), "n_targets": expect["T"], "max_rfs": int(rcfg.lwpr.max_rfs),
        "signature": sig, "config": _asdict(rcfg), "elapsed_s": elapsed,
        "lanes": lanes_mode(cfg.lanes, rcfg.learns), "kernel": cfg.kernel,
        "jax_version": jax.__version__, "backend": jax.default_backend(),
        "device": str(jax.devices()[0].device_kind), "date": time.strftime("%Y-%m-%d %H:%M:%S"),
        "xla_preallocate": os.environ.get("XLA_PYTHON_CLIENT_PREALLOCATE"),
        "xla_flags": os.environ.get("XLA_FLAGS"),
        "compilation_cache": jax.config.jax_compilation_cache_dir,
    }
    arrays["keys"] = np.asarray(jax.random.key_data(keys) if jax.dtypes.issubdtype(
        keys.dtype, jax.dtypes.prng_key) else keys)
    _save_job(cfg, out_dir, path, arrays, meta, results.check_reach(arrays, expect), label)
    moves = arrays["moves"]
    log(f"{label}: {moves.shape[1]} runs x {len(sigmas)} noise levels ({rcfg.precision}), "
        f"mean movements per target {moves.mean():.2f}, {elapsed:.1f} s -> {path}")
    return {"skipped": False, "path": path, "elapsed_s": elapsed}


def derive_pose_values(cfg: DictConfig, pcfg) -> None:
    """The values the pose experiment derives from its arm (PoseConfig.derived; noise.levels
    where null: PoseConfig.noise_levels), set in cfg and logged with the key that overrides
    each."""
    parts = [f"{_node_of('reach_pose', f)}={_short(v)} ({how})" for f, (v, how) in pcfg.derived().items()]
    if cfg.noise.levels is None:
        cfg.noise.levels = list(pcfg.noise_levels())
        parts.append(f"noise.levels={_short(pcfg.noise_levels())} (the study's levels x the "
                     f"workspace scale {pcfg.workspace_scale():.4g})")
        _check(len(cfg.noise.labels) == len(cfg.noise.levels), "noise.labels", cfg.noise.labels,
               f"a list of {len(cfg.noise.levels)} labels (one per derived level)")
    if parts:
        log(f"arm {pcfg.arm}: derived " + "; ".join(parts))


def _short(v):
    """A derived value for the log: floats to 4 significant digits."""
    if isinstance(v, (tuple, list)):
        return "[" + ", ".join(str(_short(e)) for e in v) + "]"
    return float(f"{v:.4g}") if isinstance(v, float) else v


def run_reach_pose(cfg: DictConfig, out_dir: str) -> Dict[str, Any]:
    """One pose job: all runs x noise levels of one method in one `reach_pose.run_batch` call;
    its arrays are checked by jlearn.report.pose."""
    from jlearn import reach_pose
    from jlearn.report import pose as pose_report

    pcfg = experiment_config(cfg)
    derive_pose_values(cfg, pcfg)
    sig = signature(cfg)
    path = os.path.join(out_dir, RESULTS_FILE)
    e = cfg.experiment
    expect = pose_report.expect_of(pcfg, len(cfg.noise.levels), int(e.runs))
    label = cfg.method.name
    if cfg.resume and os.path.exists(path):
        try:
            done = pose_report.validate(path, sig, expect)
            job_files_current(path, sig)
            _keep_summary(out_dir, *done)
            log(f"{label}: finished results in {path}, skipped")
            return {"skipped": True, "path": path}
        except results.ResultsError as err:
            log(f"{label}: redoing the job: {err}")
    import jax

    keys, ids, sigmas, arrays, elapsed = _run_batched(reach_pose.run_batch, cfg, pcfg, label)
    meta = {
        "experiment": "reach_pose", "sweep_name": cfg.sweep_name, "label": label,
        "tag": job_tag(), "method": pcfg.method, "jacobian": pcfg.jacobian,
        "precision": pcfg.precision, "sigmas": sigmas.tolist(),
        "noise_labels": list(cfg.noise.labels), "run_ids": ids.tolist(), "seed": int(e.seed),
        "n_targets": expect["T"], "n_joints": expect["n"], "max_moves": expect["max_moves"],
        "tol": expect["tol"], "tol_angle": expect["tol_angle"],
        "oracle_iterations": expect["oracle_iterations"], "signature": sig,
        "config": _asdict(pcfg), "elapsed_s": elapsed, "lanes": lanes_mode(cfg.lanes, pcfg.learns),
        "kernel": cfg.kernel,
        "xla_flags": os.environ.get("XLA_FLAGS"), "jax_version": jax.__version__,
        "backend": jax.default_backend(), "device": str(jax.devices()[0].device_kind),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    _save_job(cfg, out_dir, path, arrays, meta, pose_report.check(arrays, expect), label)
    log(f"{label}: {arrays['moves'].shape[1]} runs x {len(sigmas)} noise levels, mean movements "
        f"per target {arrays['moves'].mean():.2f}, {elapsed:.1f} s -> {path}")
    return {"skipped": False, "path": path, "elapsed_s": elapsed}


def run_drive(cfg: DictConfig, out_dir: str) -> Dict[str, Any]:
    """The driving scenario, seeds vmapped: frame records -> drive_raw.npz, then its tables
    and figures (jlearn.report.drive)."""
    from jlearn.protocols import drive as scenario
    from jlearn.report import drive as drive_report

    dcfg = to_drive_config(cfg)
    sig = signature(cfg)
    path = os.path.join(out_dir, results.DRIVE_FILE)
    e = cfg.experiment
    import jax

    with jax.enable_x64(cfg.jax.x64):
        expect = {"seeds": int(e.seeds), "frames": scenario.phase_frames(dcfg)}
    if cfg.resume and finished(path, sig, expect, "drive"):
        arrays, meta = results.load(path)
        _keep_summary(out_dir, arrays, meta, lambda: scenario.phase_tables(
            dcfg, drive_report.records_of(arrays), meta["lane_widths"], meta.get("seed_ids")))
        table = drive_report.write(dcfg, arrays, meta, out_dir)
        log(f"drive: finished results in {path}, skipped (tables and figures redrawn)")
        return {"skipped": True, "path": path, "table": table}

    t0 = time.time()
    with jax.enable_x64(cfg.jax.x64):
        res = scenario.run_experiment(dcfg, seeds=int(e.seeds),
                                      key=jax.random.PRNGKey(int(e.seed)), log=log,
                                      first_seed=int(e.first_seed), lanes=cfg.lanes,
                                      fused=cfg.kernel == "fused")
    elapsed = time.time() - t0
    arrays = {f"{ph}/{k}": np.asarray(v) for ph, rec in res["records"].items()
              for k, v in rec.items()}
    meta = {
        "experiment": "drive", "sweep_name": cfg.sweep_name, "signature": sig,
        "seeds": int(e.seeds), "seed": int(e.seed), "first_seed": int(e.first_seed),
        "frames": res["frames"], "config": _asdict(dcfg), "lwpr_config": _asdict(res["lwpr_cfg"]), "info": res["info"],
        "learner_config": _asdict(res["learner_cfg"]), "seed_ids": res["seed_ids"],
        "world_facts": res["world_facts"], "kernel": cfg.kernel,
        "lwpr_path": res.get("lwpr_path"),  # what LWPR ran through (xla where no kernel takes it)
        "timing": res["timing"], "lane_widths": res["lane_widths"], "elapsed_s": elapsed,
        "jax_version": jax.__version__, "backend": jax.default_backend(),
        "date": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    _save_job(cfg, out_dir, path, arrays, meta, results.check_drive(arrays, expect), "drive",
              res["rows"])
    table = drive_report.write(dcfg, arrays, meta, out_dir)
    log(f"drive: {e.seeds} seed(s), {elapsed:.1f} s -> {out_dir}")
    return {"skipped": False, "path": path, "elapsed_s": elapsed, "table": table}


def check_job_files(out_dir: str) -> None:
    """Stop a job before it runs where one of the files it writes is something else (a
    folder, a link): jlearn does not replace what it did not write."""
    for name in (RESULTS_FILE, results.DRIVE_FILE, results.SUMMARY_FILE, CONFIG_FILE):
        p = os.path.join(out_dir, name)
        if os.path.lexists(p) and (os.path.islink(p) or not os.path.isfile(p)):
            raise RuntimeError(f"{p} is not a file jlearn wrote (a folder or a link); move it "
                               "away and rerun")


def run_job(cfg: DictConfig) -> Dict[str, Any]:
    """Validate, then run the experiment in its locked job folder."""
    kind = experiment_kind(cfg)
    validate(cfg)
    setup_jax(JaxConf(**to_plain(cfg.jax)), kind=kind)  # before anything starts a backend
    start_backend(cfg.jax.platforms)
    out_dir = job_dir()
    try:
        with job_lock(out_dir, float(cfg.lock_timeout)):
            check_job_files(out_dir)
            if kind == "reach_pose":
                return run_reach_pose(cfg, out_dir)
            return run_reach(cfg, out_dir) if kind == "reach" else run_drive(cfg, out_dir)
    except LockTimeout:
        log(f"{out_dir}: another process still holds it after {cfg.lock_timeout} s; skipped")
        return {"skipped": True, "path": out_dir, "locked": True}

