"""One results format for every experiment: atomic save, load, validation.

A results file is a NumPy ``.npz`` with the arrays of one job and its metadata as JSON
under ``__meta__`` (the job's signature, config, labels). Files are written to a
temporary name and renamed into place, so a reader never sees half a file. `load`
turns any unreadable file into a `ResultsError` that names the file; `check_reach` and
`check_drive` list what is wrong with a file's arrays (shapes against the job's config,
value sanity), so that neither resume nor a report trusts a file that merely opens.
"""

from __future__ import annotations

import json
import os
import zipfile
from typing import Any, Dict, List, Mapping, Optional, Tuple

import numpy as np

RESULTS_FILE = "results.npz"
DRIVE_FILE = "drive_raw.npz"
CONFIG_FILE = "config.yaml"  # the job's composed config, beside its results
META = "__meta__"
REACH_FIELDS = ("moves", "error", "true_error", "reached", "n_updates", "n_rfs", "targets",
                "cluster", "n_overflow")
DRIVE_FIELDS = ("x", "y", "yaw", "cross_track", "progress", "corners", "mode", "released",
                "ready", "u_teacher", "u_pred", "conf", "pred_valid", "u_exec", "trained",
                "w_max", "n_rfs")
DRIVE_MODES = (0, 1, 2)  # operator.MANUAL, AUTONOMOUS, CORRECTION


class ResultsError(ValueError):
    """A results file that cannot be read or fails its checks (the message names it)."""


def _tmp(path: str) -> str:
    return f"{path}.tmp{os.getpid()}"


def save(path: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> str:
    """Write arrays + JSON metadata atomically (temporary file, fsync, os.replace)."""
    if META in arrays:
        raise ValueError(f"results.save: {META!r} is reserved for the metadata")
    tmp = _tmp(path)
    try:
        with open(tmp, "wb") as f:
            np.savez_compressed(f, **{META: np.array(json.dumps(meta, default=str))},
                                **{k: np.asarray(v) for k, v in arrays.items()})
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    finally:
        if os.path.exists(tmp):
            os.remove(tmp)
    return path


def save_text(path: str, text: str) -> str:
    """Write a text file atomically."""
    tmp = _tmp(path)
    with open(tmp, "w") as f:
        f.write(text)
    os.replace(tmp, path)
    return path


def load(path: str) -> Tuple[Dict[str, np.ndarray], Dict[str, Any]]:
    """(arrays, meta) of a results file; ResultsError naming the file if it is not one."""
    if not os.path.isfile(path):
        raise ResultsError(f"{path}: no such results file")
    try:
        with np.load(path, allow_pickle=False) as z:
            if META not in z.files:
                raise ResultsError(f"{path}: not a jlearn results file (no {META} entry)")
            meta = json.loads(str(z[META]))
            arrays = {k: z[k] for k in z.files if k != META}
    except ResultsError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError, KeyError) as e:
        raise ResultsError(f"{path}: unreadable results file ({type(e).__name__}: {e})") \
            from None
    if not isinstance(meta, dict):
        raise ResultsError(f"{path}: metadata is not a JSON object")
    return arrays, meta


def reach_expect(meta: Mapping[str, Any]) -> Dict[str, Any]:
    """The shapes and bounds a reaching file must have, from its own metadata."""
    return {"S": len(meta["sigmas"]), "R": len(meta["run_ids"]), "T": int(meta["n_targets"]),
            "max_moves": int(meta["max_moves"]), "tol": float(meta["tol"]),
            "sigmas": list(meta["sigmas"])}


def check_reach(arrays: Mapping[str, np.ndarray], expect: Mapping[str, Any]) -> List[str]:
    """What is wrong with a reaching job's arrays (empty: nothing).

    expect: S noise levels, R runs, T targets, max_moves, tol. Per-target fields are
    (S, R, T), targets (S, R, T, 2), n_overflow (S, R); counts are >= 0, movements at most
    max_moves, errors finite and >= 0, and `reached` is exactly `error <= tol` (compared in
    the dtype the run used).
    """
    S, R, T = int(expect["S"]), int(expect["R"]), int(expect["T"])
    missing = [f for f in REACH_FIELDS if f not in arrays]
    if missing:
        return [f"missing arrays {missing}"]
    want = {f: (S, R, T) for f in ("moves", "error", "true_error", "reached", "n_updates",
                                   "n_rfs", "cluster")}
    want["targets"] = (S, R, T, 2)
    want["n_overflow"] = (S, R)
    bad = [f"{f} has shape {tuple(arrays[f].shape)}, the config gives {s}"
           for f, s in want.items() if tuple(arrays[f].shape) != s]
    if bad:
        return bad
    moves = arrays["moves"]
    for f in ("moves", "n_updates", "n_rfs", "n_overflow"):
        a = arrays[f]
        if a.size and a.min() < 0:
            bad.append(f"{f} has negative values (min {a.min()})")
    if moves.size and moves.max() > int(expect["max_moves"]):
        bad.append(f"moves exceed max_moves={expect['max_moves']} (max {moves.max()})")
    for f in ("error", "true_error"):
        a = arrays[f]
        if not np.all(np.isfinite(a)) or (a.size and a.min() < 0):
            bad.append(f"{f} has non-finite or negative values")
    err = arrays["error"]
    if not bad and err.dtype.kind == "f":
        ok = err <= np.asarray(expect["tol"], dtype=err.dtype)
        n = int(np.sum(ok != arrays["reached"].astype(bool)))
        if n:
            bad.append(f"reached disagrees with error <= tol={expect['tol']} on {n} targets")
    c = arrays["cluster"]
    if c.size and c.min() < 0:
        bad.append("cluster has negative values")
    bad += check_kinds(arrays, ints=("moves", "n_updates", "n_rfs", "cluster", "n_overflow"),
                       bools=("reached",), floats=("targets",))
    if not bad:
        bad += check_protocol(arrays, int(expect["max_moves"]))
        if "sigmas" in expect:
            bad += check_noise_gap(arrays["error"], arrays["true_error"], expect["sigmas"], 2)
    return bad


# --------------------------------------------------------------------------- field consistency
#
# Checks shared by the reaching and pose files (docs/reach-protocol.md): what each field's
# type is, and what the protocol makes true of the fields together, so that a file whose
# numbers were changed is not taken for a finished job.


def check_kinds(arrays: Mapping[str, np.ndarray], ints: Tuple[str, ...] = (),
                bools: Tuple[str, ...] = (), floats: Tuple[str, ...] = ()) -> List[str]:
    """Fields of the wrong dtype kind (integer, bool, float), and floats that are not
    finite."""
    bad = []
    for f in ints:
        if arrays[f].dtype.kind not in "iu":
            bad.append(f"{f} has dtype {arrays[f].dtype}, not an integer")
    for f in bools:
        if arrays[f].dtype != bool:
            bad.append(f"{f} has dtype {arrays[f].dtype}, not bool")
    for f in floats:
        if arrays[f].dtype.kind != "f":
            bad.append(f"{f} has dtype {arrays[f].dtype}, not float")
        elif not np.all(np.isfinite(arrays[f])):
            bad.append(f"{f} has non-finite values")
    return bad


def check_protocol(arrays: Mapping[str, np.ndarray], max_moves: int,
                   same_over_noise: Tuple[str, ...] = ("targets",)) -> List[str]:
    """What the reaching protocol makes true of a run's per-target fields (S, R, T, ...):
    every target takes at least one movement, one not reached takes max_moves; n_updates
    (the learner's updates so far) is 0 throughout or the initial set plus every movement
    so far; the cluster of visit t is the same in every run; the fields drawn from the run
    key alone (same_over_noise: targets, a noise-free oracle) are the same at every noise
    level (common random numbers)."""
    bad = []
    moves, reached = arrays["moves"], arrays["reached"].astype(bool)
    if moves.size and moves.min() < 1:
        bad.append(f"moves has targets without a movement (min {moves.min()})")
    short = ~reached & (moves != max_moves)
    if np.any(short):
        bad.append(f"{int(short.sum())} targets not reached ended before max_moves={max_moves}")
    upd = arrays["n_updates"].astype(np.int64)
    base = upd - np.cumsum(moves.astype(np.int64), axis=-1)
    if np.any(upd != 0) and (np.any(base != base[..., :1]) or np.any(base < 0)):
        bad.append("n_updates is not the initial set plus the movements so far")
    c = arrays["cluster"]
    if c.size and np.any(c != c[:1, :1]):
        bad.append("cluster differs between runs (the visiting order is fixed)")
    for f in same_over_noise:
        a = arrays[f]
        first = np.broadcast_to(a[:1], a.shape)
        same = (np.allclose(a, first, rtol=1e-5, atol=1e-9) if a.dtype.kind == "f"
                else np.array_equal(a, first))  # floats: up to the lanes' rounding
        if a.shape[0] > 1 and not same:
            bad.append(f"{f} differs between noise levels (drawn from the run key alone)")
    return bad


def check_noise_gap(error: np.ndarray, true_error: np.ndarray, sigmas, dim: int) -> List[str]:
    """|error - true_error| is at most the noise vector's length (triangle inequality);
    one beyond 10 sigma sqrt(dim) (a chance below 1e-20) did not come from the noise."""
    s = np.asarray(sigmas, float).reshape((-1,) + (1,) * (error.ndim - 1))
    gap = np.abs(error.astype(float) - true_error.astype(float))
    k = int(np.sum(gap > 10 * s * np.sqrt(dim) + 1e-6))
    return [f"error and true_error differ by more than the noise on {k} targets"] if k else []


def check_config_file(out_dir: str, nodes: Mapping[str, Any]) -> List[str]:
    """The job's config.yaml: present, readable, and holding `nodes` (the config nodes
    that decide the job's numbers) as they are now."""
    import yaml

    path = os.path.join(out_dir, CONFIG_FILE)
    if not os.path.isfile(path):
        return [f"{path} is missing"]
    try:
        with open(path) as fh:
            got = yaml.safe_load(fh)
    except (OSError, yaml.YAMLError) as e:
        return [f"{path} is unreadable ({type(e).__name__})"]
    if not isinstance(got, dict):
        return [f"{path} is not a config"]
    differ = sorted(k for k, v in nodes.items() if k != "code" and got.get(k) != v)
    return [f"{path} differs from the job's config in {differ}"] if differ else []


def check_drive(arrays: Mapping[str, np.ndarray], expect: Mapping[str, Any]) -> List[str]:
    """What is wrong with a driving run's frame records (empty: nothing).

    expect: seeds, and frames {phase: T}. Every phase has every field as (seeds, T); modes
    are operator modes, positions finite, RF counts and corners >= 0.
    """
    bad = []
    seeds = int(expect["seeds"])
    for ph, n in expect["frames"].items():
        for f in DRIVE_FIELDS:
            k = f"{ph}/{f}"
            if k not in arrays:
                bad.append(f"missing array {k}")
                continue
            a = arrays[k]
            if tuple(a.shape) != (seeds, int(n)):
                bad.append(f"{k} has shape {tuple(a.shape)}, the config gives {(seeds, int(n))}")
        if bad:
            continue
        if not np.all(np.isin(arrays[f"{ph}/mode"], DRIVE_MODES)):
            bad.append(f"{ph}/mode has values outside {DRIVE_MODES}")
        for f in ("x", "y", "cross_track", "progress"):
            if not np.all(np.isfinite(arrays[f"{ph}/{f}"])):
                bad.append(f"{ph}/{f} has non-finite values")
        for f in ("n_rfs", "corners"):
            a = arrays[f"{ph}/{f}"]
            if a.size and a.min() < 0:
                bad.append(f"{ph}/{f} has negative values")
        bad += check_drive_frames({f: arrays[f"{ph}/{f}"] for f in DRIVE_FIELDS}, f"{ph}/")
    return bad


def check_drive_frames(rec: Mapping[str, np.ndarray], prefix: str = "") -> List[str]:
    """What the driving scenario makes true of one phase's frames (jlearn.protocols.drive
    step): dtype kinds, finite poses and commands, the executed command the learner's
    prediction on autonomous frames and the teacher's on the others, training only on
    frames the teacher drove, the prediction clipped to [-1, 1], pred_valid exactly a
    confidence below 1e19."""
    bad = [prefix + p for p in check_kinds(
        rec, ints=("corners", "mode", "n_rfs"), bools=("released", "ready", "pred_valid",
                                                          "trained"),
        floats=("x", "y", "yaw", "cross_track", "progress", "u_teacher", "u_pred", "u_exec"))]
    if bad:
        return bad
    auto = rec["mode"] == DRIVE_MODES[1]
    want = np.where(auto, rec["u_pred"], rec["u_teacher"])
    if not np.array_equal(rec["u_exec"], want):
        bad.append(f"{prefix}u_exec is not the prediction on autonomous frames and the "
                   "teacher's command on the others")
    if np.any(rec["trained"] & auto):
        bad.append(f"{prefix}trained on autonomous frames")
    if np.any(np.abs(rec["u_pred"]) > 1):
        bad.append(f"{prefix}u_pred outside [-1, 1]")
    conf = rec["conf"]
    if not np.array_equal(rec["pred_valid"], conf < np.asarray(1e19, conf.dtype)):
        bad.append(f"{prefix}pred_valid is not conf < 1e19")
    return bad


def validate(path: str, signature: Optional[Mapping[str, Any]] = None,
             expect: Optional[Mapping[str, Any]] = None):
    """(arrays, meta) of a file that passes every check, else ResultsError naming the file.

    signature: the job's signature (config + code) the file must carry; expect: shapes and
    bounds (default: from the file's own metadata). The experiment is the file's
    `experiment` metadata (reach or drive).
    """
    arrays, meta = load(path)
    if signature is not None and meta.get("signature") != json.loads(
            json.dumps(signature, default=str)):
        raise ResultsError(f"{path}: made by another config or code version (signature differs)")
    kind = meta.get("experiment")
    try:
        if kind == "reach":
            problems = check_reach(arrays, expect or reach_expect(meta))
        elif kind == "drive":
            problems = check_drive(arrays, expect or {"seeds": meta["seeds"],
                                                      "frames": meta["frames"]})
        else:
            problems = [f"unknown experiment {kind!r} in its metadata"]
    except (KeyError, TypeError, ValueError) as e:
        problems = [f"metadata incomplete ({type(e).__name__}: {e})"]
    if problems:
        raise ResultsError(f"{path}: " + "; ".join(problems))
    return arrays, meta


# --------------------------------------------------------------------------- summaries
#
# A job's summary.npz, beside its full file, keeps what its report reads (the tables,
# tests and figures of jlearn-report) at the precision they use, with the full file's
# metadata; the repository commits summaries, the full arrays stay in outputs/.

SUMMARY_FILE = "summary.npz"
SUMMARY_VERSION = 1
# per-target arrays each experiment's summary keeps, (S, R, T); counts are stored in the
# smallest unsigned type that holds them, errors as float32 (the report prints them with
# at most 4 significant digits)
SUMMARY_FIELDS = {
    "reach": ("moves", "reached", "n_rfs", "cluster"),
    "reach_pose": ("moves", "probes", "reached", "n_rfs", "cluster", "oracle_iters",
                   "oracle_reached", "true_pos_error", "true_ang_error", "oracle_pos_error",
                   "oracle_ang_error"),
}
SUMMARY_FLOATS = ("true_pos_error", "true_ang_error", "oracle_pos_error", "oracle_ang_error",
                  "q6_final")
# the driving run's frame fields its figures draw, kept for its first seed
DRIVE_SUMMARY_FIELDS = ("x", "y", "mode", "progress", "u_exec", "u_teacher", "u_pred",
                        "pred_valid")


def full_file(meta: Mapping[str, Any]) -> str:
    """The name of the full results file of an experiment's job."""
    return DRIVE_FILE if meta.get("experiment") == "drive" else RESULTS_FILE


def _compact(a: np.ndarray, name: str) -> np.ndarray:
    a = np.asarray(a)
    if a.dtype == bool:
        return a
    if name in SUMMARY_FLOATS or a.dtype.kind == "f":
        return a.astype(np.float32)
    if a.size and a.min() >= 0:
        return a.astype(np.min_scalar_type(int(a.max())))
    return a


def summary_of(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any],
               rows: Optional[List[Mapping[str, Any]]] = None):
    """(arrays, meta) of the summary of a full results file.

    reach / reach_pose: the SUMMARY_FIELDS (S, R, T) and n_overflow (S, R); a pose job with
    near-singular targets also q6_final = |joint 6| at the end of each target. drive: the
    DRIVE_SUMMARY_FIELDS of the first seed, (1, T) per phase, and rows (required): the
    per-phase, per-seed metric rows of every seed (jlearn.protocols.drive.phase_tables).
    The metadata is the full file's, plus `summary` (version, the full file's name, fields).
    """
    kind = meta.get("experiment")
    if kind in SUMMARY_FIELDS:
        out = {f: _compact(arrays[f], f) for f in SUMMARY_FIELDS[kind] + ("n_overflow",)}
        if kind == "reach_pose" and (meta.get("config") or {}).get("singular"):
            out["q6_final"] = _compact(np.abs(np.asarray(arrays["q_final"])[..., 5]), "q6_final")
    elif kind == "drive":
        if rows is None:
            raise ValueError("summary_of: a drive summary needs the metric rows of its seeds")
        out = {f"{ph}/{f}": _compact(np.asarray(arrays[f"{ph}/{f}"])[:1], f)
               for ph in meta["frames"] for f in DRIVE_SUMMARY_FIELDS}
    else:
        raise ResultsError(f"no summary format for experiment {kind!r}")
    smeta = dict(meta)
    smeta["summary"] = {"version": SUMMARY_VERSION, "of": full_file(meta),
                        "fields": sorted(out)}
    if kind == "drive":
        smeta["rows"] = [{k: (v.item() if isinstance(v, np.generic) else v)
                          for k, v in r.items()} for r in rows]
    return out, smeta


def save_summary(out_dir: str, arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any],
                 rows: Optional[List[Mapping[str, Any]]] = None) -> str:
    """Write the summary of a job's full arrays as out_dir/summary.npz (atomic); checked
    before it is written (ResultsError naming the problems)."""
    sarr, smeta = summary_of(arrays, meta, rows)
    path = os.path.join(out_dir, SUMMARY_FILE)
    problems = check_summary(sarr, smeta)
    if problems:
        raise ResultsError(f"{path}: " + "; ".join(problems))
    return save(path, sarr, smeta)


def check_summary(arrays: Mapping[str, np.ndarray], meta: Mapping[str, Any]) -> List[str]:
    """What is wrong with a summary's arrays against its own metadata (empty: nothing):
    the fields of its experiment, shapes, integer / bool / float types, counts >= 0 and
    within max_moves, probes <= moves, errors finite and >= 0; a drive summary's rows one
    per phase and seed."""
    s = meta.get("summary")
    if not isinstance(s, dict) or s.get("version") != SUMMARY_VERSION:
        return [f"not a summary of version {SUMMARY_VERSION} (summary metadata {s!r})"]
    kind = meta.get("experiment")
    try:
        if kind in SUMMARY_FIELDS:
            return _check_reach_summary(arrays, meta, kind)
        if kind == "drive":
            return _check_drive_summary(arrays, meta)
    except (KeyError, TypeError, ValueError) as e:
        return [f"metadata incomplete ({type(e).__name__}: {e})"]
    return [f"unknown experiment {kind!r} in its metadata"]


def _check_reach_summary(arrays, meta, kind) -> List[str]:
    S, R, T = len(meta["sigmas"]), len(meta["run_ids"]), int(meta["n_targets"])
    want = {f: (S, R, T) for f in SUMMARY_FIELDS[kind]}
    want["n_overflow"] = (S, R)
    if kind == "reach_pose" and (meta.get("config") or {}).get("singular"):
        want["q6_final"] = (S, R, T)
    missing = sorted(set(want) - set(arrays))
    if missing:
        return [f"missing arrays {missing}"]
    bad = [f"{f} has shape {tuple(arrays[f].shape)}, the metadata gives {s}"
           for f, s in want.items() if tuple(arrays[f].shape) != s]
    if bad:
        return bad
    for f in want:
        a = arrays[f]
        if f in ("reached", "oracle_reached"):
            if a.dtype != bool:
                bad.append(f"{f} has dtype {a.dtype}, not bool")
        elif f in SUMMARY_FLOATS:
            if a.dtype.kind != "f":
                bad.append(f"{f} has dtype {a.dtype}, not float")
            elif not np.all(np.isfinite(a)) or (a.size and a.min() < 0):
                bad.append(f"{f} has non-finite or negative values")
        elif a.dtype.kind not in "iu":
            bad.append(f"{f} has dtype {a.dtype}, not an integer")
        elif a.size and a.min() < 0:
            bad.append(f"{f} has negative values (min {a.min()})")
    if bad:
        return bad
    moves = arrays["moves"]
    if moves.size and moves.max() > int(meta["max_moves"]):
        bad.append(f"moves exceed max_moves={meta['max_moves']} (max {moves.max()})")
    if "probes" in arrays and np.any(arrays["probes"] > moves):
        bad.append("probes exceed moves")
    return bad


def _check_drive_summary(arrays, meta) -> List[str]:
    bad = []
    for ph, n in meta["frames"].items():
        for f in DRIVE_SUMMARY_FIELDS:
            k = f"{ph}/{f}"
            if k not in arrays:
                bad.append(f"missing array {k}")
            elif tuple(arrays[k].shape) != (1, int(n)):
                bad.append(f"{k} has shape {tuple(arrays[k].shape)}, the metadata gives "
                           f"{(1, int(n))}")
        if bad:
            continue
        if not np.all(np.isin(arrays[f"{ph}/mode"], DRIVE_MODES)):
            bad.append(f"{ph}/mode has values outside {DRIVE_MODES}")
        for f in ("x", "y", "progress"):
            if not np.all(np.isfinite(arrays[f"{ph}/{f}"])):
                bad.append(f"{ph}/{f} has non-finite values")
    rows = meta.get("rows")
    want = sorted((ph, int(sd)) for ph in meta["frames"]
                  for sd in (meta.get("seed_ids") or range(int(meta["seeds"]))))
    if not isinstance(rows, list) or not all(isinstance(r, dict) for r in rows):
        bad.append("rows is not a list of metric rows")
    elif sorted((r.get("phase"), r.get("seed")) for r in rows) != want:
        bad.append(f"rows are not one per phase and seed ({len(rows)} rows, {len(want)} "
                   "phase x seed pairs)")
    return bad


def load_summary(path: str) -> Tuple[Dict[str, np.ndarray], Dict[str, Any]]:
    """(arrays, meta) of a summary file that passes `check_summary`, else ResultsError
    naming the file."""
    arrays, meta = load(path)
    problems = check_summary(arrays, meta)
    if problems:
        raise ResultsError(f"{path}: " + "; ".join(problems))
    return arrays, meta



def summary_current(out_dir: str, meta: Mapping[str, Any]) -> bool:
    """Whether out_dir's summary passes its checks and is of the full file with metadata
    `meta` (the same signature and date)."""
    try:
        _, smeta = load_summary(os.path.join(out_dir, SUMMARY_FILE))
    except ResultsError:
        return False
    return all(json.dumps(smeta.get(k), default=str) == json.dumps(meta.get(k), default=str)
               for k in ("signature", "date"))
