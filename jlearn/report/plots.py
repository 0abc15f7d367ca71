"""The chapter's reaching figures (matplotlib, PNG), from per-cell arrays.

- `moves_per_point`: Figs. 3-5, mean movements per evaluation-point ID (visiting order) over
  the runs with a 95% CI band over runs, one curve per method, for one noise level; the
  legend (beside the axes) carries the Tp totals.
- `run_means`: per-run mean movements on the last targets, per method and noise level: a box
  of the runs (whiskers 1.5 IQR, every outlier drawn), the mean as a diamond, each run a dot.
- `lwpr_size`: receptive fields after each target (mean over runs), per method and noise.

Every figure gives a method the same colour (`color_of`).
"""

import warnings
from typing import Dict, List, Sequence, Tuple

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

from jlearn.report import stats  # noqa: E402

METHOD_COLORS = {
    "lm": "tab:gray", "naive": "tab:blue", "integrated": "tab:red",
    "integrated_once": "tab:orange", "integrated_model": "tab:green",
    "integrated_broyden": "tab:purple", "integrated_true": "tab:brown",
}
_SPARE = ("tab:pink", "tab:olive", "tab:cyan", "navy", "maroon", "darkgoldenrod", "teal", "k")


def color_of(name: str) -> str:
    """The colour of a method label (the part before any ' [' tag); fixed for the known
    methods, a stable spare colour for others."""
    base = name.split(" [")[0].split(" (")[0]
    if base in METHOD_COLORS:
        return METHOD_COLORS[base]
    return _SPARE[sum(map(ord, base)) % len(_SPARE)]


# How every figure is saved (savefig): a PNG of DPI dots per inch in at most PALETTE colours.
# A figure's lines, fills, text and their anti-aliasing need few colours, and a palette PNG
# of them is 3-4 times smaller than the full-colour one (results/ commits the figures).
DPI = 100
PALETTE = 64


def savefig(fig, path: str, dpi: int = DPI, tight: bool = True) -> str:
    """Write `fig` to `path` as a PNG quantized to PALETTE colours and close it; tight: crop
    to what is drawn. Returns path. The palette is an octree's, which gives every distinct
    hue of the figure its own entry (a median cut merges a thin line's colour into a large
    gray area); no dither, so that flat areas stay flat."""
    import io

    from PIL import Image

    buf = io.BytesIO()
    with warnings.catch_warnings():  # long sweep labels may defeat the layout engine
        warnings.simplefilter("ignore", UserWarning)
        fig.savefig(buf, format="png", dpi=dpi, bbox_inches="tight" if tight else None)
    plt.close(fig)
    buf.seek(0)
    img = Image.open(buf).convert("RGB").quantize(
        colors=PALETTE, method=Image.Quantize.FASTOCTREE, dither=Image.Dither.NONE)
    img.save(path, format="PNG", optimize=True)
    return path


def _legend_outside(ax) -> None:
    ax.legend(fontsize=8, loc="upper left", bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)


def _styles(names: Sequence[str]) -> List[dict]:
    """Colour per method; methods that share a colour (tagged jobs) get other line styles."""
    seen: Dict[str, int] = {}
    out = []
    for n in names:
        c = color_of(n)
        k = seen.get(c, 0)
        seen[c] = k + 1
        out.append({"color": c, "ls": ("-", "--", ":", "-.")[k % 4]})
    return out


def moves_per_point(curves: Sequence[Tuple[str, np.ndarray, np.ndarray]], title: str,
                    path: str, max_moves: int = None) -> str:
    """curves: (name, moves (R, T), cluster (T,)) per method. One line and band per method."""
    fig, ax = plt.subplots(figsize=(10, 4))
    for (name, moves, cluster), sty in zip(curves, _styles([c[0] for c in curves])):
        tp = stats.cluster_totals(moves, cluster)
        mean, lo, hi = stats.mean_band(moves)
        x = np.arange(1, mean.size + 1)
        label = f"{name}: Tp " + "/".join(f"{v:.0f}" for v in tp)
        ax.plot(x, mean, lw=1.0, label=label, **sty)
        ax.fill_between(x, lo, hi, color=sty["color"], alpha=0.15, lw=0)
    ax.set_xlabel("Evaluation point ID")
    ax.set_ylabel("Movements (mean over runs, 95% CI)")
    cap = f", max_moves {max_moves}" if max_moves is not None else ""
    ax.set_title(title + cap)
    ax.set_ylim(bottom=0)
    ax.grid(alpha=0.3)
    _legend_outside(ax)
    return savefig(fig, path)


def run_means(groups: Dict[str, List[Tuple[str, np.ndarray]]], path: str,
              last_n: int = stats.LAST_N, max_moves: int = None) -> str:
    """groups: noise label -> [(method name, moves (R, T))]. Per-run means of the last targets:
    box over runs with every outlier, the mean (diamond) and each run (dot)."""
    fig, axes = plt.subplots(1, len(groups), figsize=(4.8 * len(groups), 4.4), squeeze=False)
    rng = np.random.default_rng(0)
    for ax, (noise, cells) in zip(axes[0], groups.items()):
        names = [n for n, _ in cells]
        data = [stats.run_means(m, last_n) for _, m in cells]
        pos = np.arange(1, len(data) + 1)
        bp = ax.boxplot(data, positions=pos, whis=1.5, showfliers=True, showmeans=True,
                        patch_artist=True, widths=0.6,
                        meanprops=dict(marker="D", markerfacecolor="k", markeredgecolor="k",
                                       markersize=5),
                        flierprops=dict(marker="o", markersize=4, markerfacecolor="none"))
        for patch, n in zip(bp["boxes"], names):
            patch.set_facecolor(color_of(n))
            patch.set_alpha(0.35)
        for p, d, n in zip(pos, data, names):
            ax.scatter(p + rng.uniform(-0.15, 0.15, d.size), d, s=6, color=color_of(n),
                       alpha=0.6, zorder=3)
        ax.set_xticks(pos, [n.replace(",", ",\n") for n in names], rotation=30, ha="right",
                      fontsize=8)
        ax.set_title(f"noise {noise}")
        ax.set_ylabel("Mean movements per target of a run")
        ax.set_ylim(bottom=0)
        ax.grid(alpha=0.3, axis="y")
    cap = f" (max_moves {max_moves})" if max_moves is not None else ""
    first = next(iter(groups.values()))[0][1]
    sl = stats.last_n_slice(np.asarray(first).shape[1], last_n)
    fig.suptitle(f"Per-run means over the last {sl.stop - sl.start} evaluation points{cap}; "
                 "diamond = mean, circles = outliers")
    fig.tight_layout()
    return savefig(fig, path)


def lwpr_size(groups: Dict[str, List[Tuple[str, np.ndarray]]], path: str) -> str:
    """groups: noise label -> [(method name, n_rfs (R, T))]. Mean RF count after each target."""
    fig, axes = plt.subplots(1, len(groups), figsize=(4.5 * len(groups), 3.6), squeeze=False)
    for ax, (noise, cells) in zip(axes[0], groups.items()):
        for (name, n_rfs), sty in zip(cells, _styles([c[0] for c in cells])):
            mean = np.asarray(n_rfs, float).mean(axis=0)
            ax.plot(np.arange(1, mean.size + 1), mean, label=name, **sty)
        ax.set_title(f"noise {noise}")
        ax.set_xlabel("Evaluation point ID")
        ax.set_ylabel("Receptive fields (all outputs)")
        ax.grid(alpha=0.3)
    handles, labels = axes[0, -1].get_legend_handles_labels()
    if handles:
        axes[0, -1].legend(handles, labels, fontsize=8, loc="upper left",
                           bbox_to_anchor=(1.01, 1.0), borderaxespad=0.0)
    fig.tight_layout()
    return savefig(fig, path)
