"""Plots for the experiments: error curves, work-precision diagrams, scaling series.

Object-oriented matplotlib on an Agg canvas only, so nothing here touches pyplot's
global state or needs a display.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.ticker import PercentFormatter

from .arrays import to_numpy

_MARKERS = "os^Dv<>pXh*"


def _figure(figsize):
    figure = Figure(figsize=figsize, dpi=150, layout="constrained")
    FigureCanvasAgg(figure)
    return figure, figure.add_subplot()


def _save(figure, ax, path, title, legend):
    if title:
        ax.set_title(title)
    if legend:
        ax.legend(frameon=False)
    ax.grid(True, which="major", alpha=0.3)
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    figure.savefig(path)
    return path


def _pair(x, y, label):
    x, y = to_numpy(x, f"{label!r} x").reshape(-1), to_numpy(y, f"{label!r} y").reshape(-1)
    if x.shape != y.shape or len(x) == 0:
        raise ValueError(f"series {label!r}: x and y must be non-empty and of equal length, got {len(x)} and {len(y)}")
    return x, y


def plot_error_curves(curves, path, xlabel="error threshold $e_{th}$", *,
                      ylabel="vertices with error below $e_{th}$", title=None, logx=True, figsize=(5.0, 3.6)):
    """Cumulative error curves E(e_th): share of samples with error below a threshold.

    Parameters
    ----------
    curves : dict[str, ((m,) array_like, (m,) array_like)]
        Label -> (thresholds, percentages), percentages in [0, 100].
    path : str or Path
        Output image (PNG by suffix; anything matplotlib writes).
    xlabel, ylabel, title : str, optional
    logx : bool, default True
        Logarithmic threshold axis.
    figsize : (float, float), default (5.0, 3.6)
        Inches, at 150 dpi.

    Returns
    -------
    Path
    """
    if not curves:
        raise ValueError("curves is empty: give at least one label -> (thresholds, percentages)")
    figure, ax = _figure(figsize)
    for label, (thresholds, percentages) in curves.items():
        x, y = _pair(thresholds, percentages, label)
        order = np.argsort(x)
        ax.plot(x[order], y[order], label=str(label))
    if logx:
        ax.set_xscale("log")
    ax.set_ylim(0, 100)
    ax.yaxis.set_major_formatter(PercentFormatter(100))
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    return _save(figure, ax, path, title, legend=True)


def plot_work_precision(rows, path, *, xlabel="time (s)", ylabel="error", title=None, figsize=(5.0, 3.6)):
    """Work-precision diagram: time against error, log-log, one series per method.

    Parameters
    ----------
    rows : iterable of mapping or tuple
        Each ``{"method": str, "time": float, "error": float}`` or
        ``(method, time, error)``; a method's points are joined in order of time.
    path : str or Path
        Output image.
    xlabel, ylabel, title : str, optional
    figsize : (float, float), default (5.0, 3.6)

    Returns
    -------
    Path
    """
    series = {}
    for row in rows:
        method, time, error = (row["method"], row["time"], row["error"]) if hasattr(row, "keys") else row
        series.setdefault(str(method), []).append((float(time), float(error)))
    if not series:
        raise ValueError("rows is empty: give (method, time, error) rows")
    figure, ax = _figure(figsize)
    for k, (method, points) in enumerate(series.items()):
        time, error = np.array(sorted(points)).T
        ax.plot(time, error, marker=_MARKERS[k % len(_MARKERS)], label=method)
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    return _save(figure, ax, path, title, legend=True)


def plot_series(x, ys, path, *, xlabel="|V|", ylabel="time (s)", title=None, logx=True, logy=True,
                figsize=(5.0, 3.6)):
    """Several y series over a shared x, e.g. time against mesh size.

    Parameters
    ----------
    x : (m,) array_like
    ys : dict[str, (m,) array_like] or (m,) array_like
        Label -> values (NaN leaves a gap), or a single unlabelled series.
    path : str or Path
        Output image.
    xlabel, ylabel, title : str, optional
    logx, logy : bool, default True
    figsize : (float, float), default (5.0, 3.6)

    Returns
    -------
    Path
    """
    labelled = isinstance(ys, dict)
    series = ys if labelled else {"": ys}
    if not series:
        raise ValueError("ys is empty")
    figure, ax = _figure(figsize)
    for k, (label, values) in enumerate(series.items()):
        xs, values = _pair(x, values, label)
        ax.plot(xs, values, marker=_MARKERS[k % len(_MARKERS)], label=str(label))
    if logx:
        ax.set_xscale("log")
    if logy:
        ax.set_yscale("log")
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    return _save(figure, ax, path, title, legend=labelled)
