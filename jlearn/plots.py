"""The chapter's reaching figures (matplotlib, PNG), from per-cell arrays.

- `moves_per_point`: Figs. 3-5, mean movements per evaluation-point ID (visiting order) over
  the runs, one curve per method, for one noise level; the legend carries the Tp totals.
- `box_last`: Fig. 2, quartiles of the movements on the last targets, per method and noise.
- `lwpr_size`: receptive fields after each target (mean over runs), per method and noise.
"""

import warnings
from typing import Dict, List, Sequence, Tuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jlearn import stats  # noqa: E402


def _save(fig, path: str) -> str:
    with warnings.catch_warnings():  # long sweep labels may defeat the layout engine
        warnings.simplefilter("ignore", UserWarning)
        fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def moves_per_point(curves: Sequence[Tuple[str, np.ndarray, np.ndarray]], title: str,
                    path: str, max_moves: int = None) -> str:
    """curves: (name, moves (R, T), cluster (T,)) per method. One line per method."""
    fig, ax = plt.subplots(figsize=(9, 4), layout="constrained")
    for name, moves, cluster in curves:
        tp = stats.cluster_totals(moves, cluster)
        mean = stats.per_target_mean(moves)
        label = f"{name}: Tp " + "/".join(f"{v:.0f}" for v in tp)
        ax.plot(np.arange(1, mean.size + 1), mean, lw=1.0, label=label)
    ax.set_xlabel("Evaluation point ID")
    ax.set_ylabel("Movements (mean over runs)")
    cap = f", max_moves {max_moves}" if max_moves is not None else ""
    ax.set_title(title + cap)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    return _save(fig, path)


def box_last(groups: Dict[str, List[Tuple[str, np.ndarray]]], path: str,
             last_n: int = 100, max_moves: int = None) -> str:
    """groups: noise label -> [(method name, moves (R, T))]. Boxes of the last targets' counts."""
    fig, axes = plt.subplots(1, len(groups), figsize=(4.5 * len(groups), 4.2), squeeze=False,
                             layout="constrained")
    for ax, (noise, cells) in zip(axes[0], groups.items()):
        data, names = [], []
        for name, moves in cells:
            sl = stats.last_n_slice(moves.shape[1], last_n)
            data.append(np.asarray(moves, float)[:, sl].reshape(-1))
            names.append(name.replace(",", ",\n"))
        ax.boxplot(data, whis=1.5, showfliers=False)
        ax.set_xticks(np.arange(1, len(names) + 1), names, rotation=30, ha="right", fontsize=8)
        ax.set_title(f"noise {noise}")
        ax.set_ylabel("Movements per target")
        ax.grid(alpha=0.3, axis="y")
    cap = f" (max_moves {max_moves})" if max_moves is not None else ""
    fig.suptitle(f"Last {last_n} evaluation points{cap}")
    return _save(fig, path)


def lwpr_size(groups: Dict[str, List[Tuple[str, np.ndarray]]], path: str) -> str:
    """groups: noise label -> [(method name, n_rfs (R, T))]. Mean RF count after each target."""
    fig, axes = plt.subplots(1, len(groups), figsize=(4.5 * len(groups), 3.6), squeeze=False,
                             layout="constrained")
    for ax, (noise, cells) in zip(axes[0], groups.items()):
        for name, n_rfs in cells:
            mean = np.asarray(n_rfs, float).mean(axis=0)
            ax.plot(np.arange(1, mean.size + 1), mean, label=name)
        ax.set_title(f"noise {noise}")
        ax.set_xlabel("Evaluation point ID")
        ax.set_ylabel("Receptive fields (all outputs)")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
    return _save(fig, path)
