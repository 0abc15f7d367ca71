"""save / load of an LWPR model: the config (JSON) and the state's arrays in
one .npz file, checked on load against each other."""

from __future__ import annotations

import json
import zipfile

import jax.numpy as jnp
import numpy as np

from jlearn.learners.lwpr import engine
from jlearn.learners.lwpr.config import LWPRConfig
from jlearn.learners.lwpr.engine import LWPRState
from jlearn.learners.lwpr.rule import RFState

CONFIG_KEY = "__config__"
# Execution knobs that files written before `Execution` existed carry in
# their config; they are not model parameters and are dropped on load.
_EXECUTION_KEYS = ("learn_chunk", "chunk_buckets", "proj_buckets", "batch_pool")


def _names():
    return [f"rfs.{k}" for k in RFState._fields] + list(LWPRState._fields[1:-1])


def save(path, cfg: LWPRConfig, state: LWPRState) -> None:
    """Write cfg and state to an .npz file (exact round trip, dtypes kept)."""
    from jlearn.learners.lwpr import _check_cfg, _check_state

    _check_cfg("save", cfg)
    _check_state("save", cfg, state)
    arrays = {f"rfs.{k}": np.asarray(v) for k, v in state.rfs._asdict().items()}
    for k in LWPRState._fields[1:-1]:
        arrays[k] = np.asarray(getattr(state, k))
    arrays[CONFIG_KEY] = np.asarray(cfg.to_json())
    with open(path, "wb") as f:
        np.savez(f, **arrays)


class _NotModel(ValueError):
    pass


def _read(path) -> dict:
    """Every array of the file, or _NotModel(reason)."""
    try:
        z = np.load(path, allow_pickle=False)
    except (FileNotFoundError, IsADirectoryError, PermissionError):
        raise
    except (ValueError, OSError, EOFError, zipfile.BadZipFile) as e:
        raise _NotModel(f"{type(e).__name__}: {e}" if str(e) else type(e).__name__) from e
    if not isinstance(z, np.lib.npyio.NpzFile):
        raise _NotModel("a single .npy array, not an .npz archive")
    try:
        with z:
            return {k: z[k] for k in z.files}
    except (ValueError, OSError, EOFError, KeyError, zipfile.BadZipFile) as e:
        raise _NotModel(f"unreadable archive: {type(e).__name__}: {e}") from e
    except Exception as e:  # zlib.error and the like from a truncated member
        raise _NotModel(f"unreadable archive: {type(e).__name__}: {e}") from e


def load(path):
    """Read (cfg, state) written by `save`; dtypes are kept as saved.

    A file that is not such a model (empty, truncated, another archive)
    raises ValueError("not an LWPR model: PATH (reason)"); one whose arrays
    disagree with its stored config raises a ValueError naming the array and
    the config fields that fix its shape."""
    try:
        z = _read(path)
        if CONFIG_KEY not in z:
            raise _NotModel(f"no {CONFIG_KEY} entry")
        try:
            d = json.loads(str(z[CONFIG_KEY]))
            if not isinstance(d, dict):
                raise ValueError("not a JSON object")
            for k in _EXECUTION_KEYS:
                d.pop(k, None)
            cfg = LWPRConfig.from_json(json.dumps(d))
        except (ValueError, TypeError) as e:
            raise _NotModel(f"stored config: {e}") from e
        names = _names()
        missing = [k for k in names if k not in z]
        if missing:
            raise _NotModel(f"missing array {missing[0]!r}")
        extra = sorted(set(z) - set(names) - {CONFIG_KEY})
        if extra:
            raise _NotModel(f"unexpected array {extra[0]!r}")
    except _NotModel as e:
        raise ValueError(f"not an LWPR model: {path} ({e})") from None
    want = engine.state_shapes(cfg)
    for k in names:
        if tuple(z[k].shape) != want[k]:
            raise ValueError(
                f"{path}: array {k} has shape {tuple(z[k].shape)} but the stored config "
                f"(n_out={cfg.n_out}, max_rfs={cfg.max_rfs}, n_in={cfg.n_in}, "
                f"max_proj={cfg.n_proj}, diag_only={cfg.diag_only}) gives it {want[k]}")
    kinds = {"rfs.active": "b", "rfs.trustworthy": "b", "rfs.n_reg": "i", "n_overflow": "i",
             "n_proj_overflow": "i", "n_pruned": "i", "n_skipped": "i", "n_updates": "i"}
    for k in names:
        kind = kinds.get(k, "f")
        if z[k].dtype.kind != kind:
            raise ValueError(f"{path}: array {k} has dtype {z[k].dtype}, expected "
                             f"{dict(b='bool', i='an int', f='a float')[kind]} dtype")
    for k in names:  # a model never holds these: update skips what would make them
        a = z[k]
        if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
            raise ValueError(f"{path}: array {k} has non-finite values")
        if a.dtype.kind == "i" and a.size and a.min() < 0:
            raise ValueError(f"{path}: array {k} has negative values (min {a.min()})")
    if np.any(z["rfs.n_reg"] > cfg.n_proj):
        raise ValueError(f"{path}: array rfs.n_reg exceeds max_proj={cfg.n_proj}")
    rfs = RFState(**{k: jnp.asarray(z[f"rfs.{k}"]) for k in RFState._fields})
    rest = {k: jnp.asarray(z[k]) for k in LWPRState._fields[1:-1]}
    return cfg, LWPRState(rfs=rfs, **rest, config=cfg)
