"""Per-phase metrics of a driving run (drive-design.md, "Metrics and figures").

Plain NumPy over the frame records a phase returns: mode per frame
(operator.MANUAL / AUTONOMOUS / CORRECTION), whether the demonstration was
over (released), cross-track error, progress along the track in laps,
corners completed, and the teacher's, predicted and executed steering.
"""

from __future__ import annotations

import csv
import io
import math

import numpy as np

from jlearn.drive.operator import AUTONOMOUS, CORRECTION, MANUAL

PENALTY_S = 6.0  # PilotNet: each intervention costs 6 s of autonomy

COLUMNS = (
    ("phase", "phase"),
    ("seed", "seed"),
    ("demo_s", "demo s"),
    ("demo_corners", "demo corners"),
    ("demo_laps", "demo laps"),
    ("auto_s", "after release s"),
    ("laps", "laps after release"),
    ("interventions", "interventions"),
    ("interventions_per_lap", "interv./lap"),
    ("autonomy_pct", "autonomy %"),
    ("clean_laps", "laps w/o interv."),
    ("corr_pct", "% frames corrected"),
    ("ct_mean_lw", "mean |ct| (lw)"),
    ("ct_rms_lw", "RMS ct (lw)"),
    ("ct_max_lw", "max |ct| (lw)"),
    ("steer_rms", "steer err RMS"),
    ("n_rfs", "RFs at end"),
)


def count_interventions(mode, prev_mode=None) -> int:
    """Takeovers: frames in CORRECTION whose previous frame was AUTONOMOUS."""
    mode = np.asarray(mode)
    prev = np.concatenate([[MANUAL if prev_mode is None else prev_mode], mode[:-1]])
    return int(np.sum((mode == CORRECTION) & (prev == AUTONOMOUS)))


def autonomy_pct(interventions, elapsed_s, penalty_s=PENALTY_S) -> float:
    """NVIDIA PilotNet's autonomy: 100 (1 - interventions * 6 s / elapsed s)."""
    if elapsed_s <= 0:
        return float("nan")
    return 100.0 * (1.0 - interventions * penalty_s / elapsed_s)


def release_index(released) -> int:
    """First frame after the demonstration (len if never released)."""
    released = np.asarray(released, bool)
    idx = np.flatnonzero(released)
    return int(idx[0]) if idx.size else int(released.size)


def clean_laps(progress, mode, start=0) -> int:
    """Complete laps driven from frame `start` on with every frame autonomous.

    Lap k spans progress [p0 + k, p0 + k + 1) with p0 = progress[start];
    it counts when the car reached its end within the record.
    """
    progress = np.asarray(progress, float)[start:]
    mode = np.asarray(mode)[start:]
    if progress.size == 0:
        return 0
    rel = progress - progress[0]
    n_done = int(np.floor(rel.max() + 1e-9))
    count = 0
    for k in range(n_done):
        sel = (rel >= k) & (rel < k + 1)
        if sel.any() and np.all(mode[sel] == AUTONOMOUS):
            count += 1
    return count


def cross_track_stats(cross_track, lane_width, select=None):
    """Mean, RMS and max |cross-track| in lane widths over selected frames."""
    ct = np.abs(np.asarray(cross_track, float)) / lane_width
    if select is not None:
        ct = ct[np.asarray(select, bool)]
    if ct.size == 0:
        return float("nan"), float("nan"), float("nan")
    return float(ct.mean()), float(np.sqrt(np.mean(ct ** 2))), float(ct.max())


def steering_rms(u_pred, u_teacher, valid) -> float:
    """RMS of predicted - teacher steering on frames where LWPR predicts."""
    valid = np.asarray(valid, bool)
    if not valid.any():
        return float("nan")
    d = np.asarray(u_pred, float)[valid] - np.asarray(u_teacher, float)[valid]
    return float(np.sqrt(np.mean(d ** 2)))


def phase_metrics(rec: dict, *, dt: float, lane_width: float, name: str = "", seed: int = 0) -> dict:
    """One phase's row of the metric table from its frame records (one seed).

    rec keys: mode, released, cross_track, progress (laps), corners,
    u_teacher, u_pred, pred_valid, n_rfs.
    """
    mode = np.asarray(rec["mode"])
    T = mode.size
    r = release_index(rec["released"])
    progress = np.asarray(rec["progress"], float)
    corners = np.asarray(rec["corners"])
    auto_s = (T - r) * dt
    n_int = count_interventions(mode[r:], prev_mode=AUTONOMOUS if r > 0 else None)
    laps = float(progress[-1] - progress[r]) if r < T else 0.0
    after = np.arange(T) >= r
    ct_mean, ct_rms, ct_max = cross_track_stats(
        rec["cross_track"], lane_width, select=after & (mode == AUTONOMOUS))
    return {
        "phase": name,
        "seed": seed,
        "demo_s": r * dt,
        "demo_corners": int(corners[min(r, T - 1)]) if r > 0 else 0,
        "demo_laps": float(progress[min(r, T - 1)] - progress[0]) if r > 0 else 0.0,
        "auto_s": auto_s,
        "laps": laps,
        "interventions": n_int,
        "interventions_per_lap": n_int / laps if laps > 0 else float("nan"),
        "autonomy_pct": autonomy_pct(n_int, auto_s),
        "clean_laps": clean_laps(progress, mode, start=r) if r < T else 0,
        "corr_pct": 100.0 * float(np.mean(mode[r:] == CORRECTION)) if r < T else float("nan"),
        "ct_mean_lw": ct_mean,
        "ct_rms_lw": ct_rms,
        "ct_max_lw": ct_max,
        "steer_rms": steering_rms(rec["u_pred"], rec["u_teacher"], rec["pred_valid"]),
        "n_rfs": int(np.asarray(rec["n_rfs"])[-1]),
    }


def _fmt(v) -> str:
    if isinstance(v, str):
        return v
    if isinstance(v, (int, np.integer)):
        return str(int(v))
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return "-"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def to_markdown(rows) -> str:
    """Rows of phase_metrics as a Markdown table."""
    head = "| " + " | ".join(t for _, t in COLUMNS) + " |"
    sep = "|" + "|".join("---" for _ in COLUMNS) + "|"
    lines = [head, sep]
    for row in rows:
        lines.append("| " + " | ".join(_fmt(row.get(k)) for k, _ in COLUMNS) + " |")
    return "\n".join(lines) + "\n"


def to_csv(rows) -> str:
    """Rows of phase_metrics as CSV (full precision)."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=[k for k, _ in COLUMNS], extrasaction="ignore")
    w.writeheader()
    for row in rows:
        w.writerow(row)
    return buf.getvalue()
