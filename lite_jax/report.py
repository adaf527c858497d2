"""The paper's reports of an evaluation: Tables I and II (Markdown, CSV, JSON), figure 3 (CR and CA
against frames, one curve per method) and episode videos, drawn with OpenCV, written atomically.

A row is a flat dict: ``method``, ``dataset``, ``episodes`` and, for each metric of the paper
(CR, CA in m^2, APL in m, SR), its mean over the episodes and ``<metric>_std``.
"""
import csv
import io
import json
import math

import cv2
import numpy as np

from envs import floor as fl
from envs.render import render_state
from envs.sensor import EXPLORED
from lite_jax.checkpoint import atomic_write

METRICS = ("CR", "CA", "APL", "SR")
HEADERS = {"CR": "CR↑", "CA": "CA (m²)↑", "APL": "APL (m)↑", "SR": "SR↑"}
DIGITS = {"CR": 3, "CA": 1, "APL": 3, "SR": 3}       # as printed in the paper's tables
# one colour per method (BGR; matplotlib's tab10)
COLOURS = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
           (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]


# ----------------------------------------------------------------------------- tables

def summarize(method, dataset, cr, ca, apl, success):
    """A row from per-episode metrics: mean and (population) std over all episodes."""
    row = {"method": method, "dataset": dataset, "episodes": int(np.size(cr))}
    for name, v in zip(METRICS, (cr, ca, apl, success)):
        v = np.asarray(v, np.float64)
        row[name], row[name + "_std"] = float(v.mean()), float(v.std())
    return row


def best(rows, dataset, metric):
    """The best (largest) mean of ``metric`` on ``dataset``, at the printed precision."""
    return max(round(r[metric], DIGITS[metric]) for r in rows if r["dataset"] == dataset)


def cell(row, rows, metric, std=True):
    """One table entry in the paper's form, ``**0.918**(±0.071)``; SR has no std (as the paper)."""
    d = DIGITS[metric]
    text = f"{row[metric]:.{d}f}"
    if round(row[metric], d) == best(rows, row["dataset"], metric):
        text = f"**{text}**"
    return text + (f"(±{row[metric + '_std']:.{d}f})" if std and metric != "SR" else "")


def markdown(rows, std=True):
    """Table I's layout: a row per method, the four metrics of each data set side by side."""
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {(r["method"], r["dataset"]): r for r in rows}
    head = ["Method"] + [f"{d} {HEADERS[m]}" for d in datasets for m in METRICS]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for meth in methods:
        cells = [cell(by[meth, d], rows, m, std) if (meth, d) in by else "–"
                 for d in datasets for m in METRICS]
        lines.append("| " + " | ".join([meth] + cells) + " |")
    return "\n".join(lines) + "\n"


CSV_FIELDS = ["method", "dataset", "episodes"] + [k for m in METRICS for k in (m, m + "_std")]


def csv_text(rows):
    """The rows as CSV, numbers at full precision."""
    out = io.StringIO()
    w = csv.DictWriter(out, CSV_FIELDS, lineterminator="\n")
    w.writeheader()
    w.writerows({k: r[k] for k in CSV_FIELDS} for r in rows)
    return out.getvalue()


def write_text(path, text):
    atomic_write(path, lambda f: f.write(text.encode()))


def write_json(path, obj):
    write_text(path, json.dumps(obj, indent=2) + "\n")


# ----------------------------------------------------------------------------- figure 3

def _ticks(hi, n=5):
    """Round tick values 0..>=hi, at most n + 1 of them."""
    hi = max(hi, 1e-9)
    step = 10 ** math.floor(math.log10(hi / n))
    step *= next(m for m in (1, 2, 2.5, 5, 10) if hi / (m * step) <= n)
    return np.arange(0, math.ceil(hi / step - 1e-9) * step + step / 2, step)


def _label(x):
    return f"{x:g}" if abs(x) < 1e5 else f"{x:.0e}"


def _panel(img, x0, y0, w, h, frames, series, title, colours):
    """Axes with ticks in the box (x0, y0, w, h) of ``img`` and a polyline per series."""
    font, black, grey = cv2.FONT_HERSHEY_SIMPLEX, (0, 0, 0), (220, 220, 220)
    left, bottom, top, right = 64, 44, 30, 16
    ax0, ay0, ax1, ay1 = x0 + left, y0 + top, x0 + w - right, y0 + h - bottom
    xt = _ticks(float(frames[-1]))
    yt = _ticks(max(float(np.max(s)) for s in series))

    def px(fx, fy):
        return (np.stack([ax0 + fx / xt[-1] * (ax1 - ax0), ay1 - fy / yt[-1] * (ay1 - ay0)], -1)
                .round().astype(np.int32))
    for t in xt:
        (x, _), = px(np.array([t]), np.zeros(1))
        cv2.line(img, (x, ay0), (x, ay1), grey, 1)
        tw = cv2.getTextSize(_label(t), font, 0.4, 1)[0][0]
        cv2.putText(img, _label(t), (x - tw // 2, ay1 + 16), font, 0.4, black, 1, cv2.LINE_AA)
    for t in yt:
        (_, y), = px(np.zeros(1), np.array([t]))
        cv2.line(img, (ax0, y), (ax1, y), grey, 1)
        tw = cv2.getTextSize(_label(t), font, 0.4, 1)[0][0]
        cv2.putText(img, _label(t), (ax0 - 6 - tw, y + 4), font, 0.4, black, 1, cv2.LINE_AA)
    cv2.rectangle(img, (ax0, ay0), (ax1, ay1), black, 1)
    cv2.putText(img, "frames", ((ax0 + ax1) // 2 - 24, ay1 + 36), font, 0.45, black, 1, cv2.LINE_AA)
    cv2.putText(img, title, (ax0, y0 + 20), font, 0.55, black, 1, cv2.LINE_AA)
    for s, colour in zip(series, colours):
        cv2.polylines(img, [px(np.asarray(frames, float), np.asarray(s, float))], False, colour, 2,
                      cv2.LINE_AA)


def figure3(curves, panel=(520, 340)):
    """Figure 3: for each data set a row of two panels, CR (%) and CA (m^2) against frames,
    one curve per method (the mean over its episodes), and one legend below.

    ``curves``: {dataset: {method: {"frames": [T], "CR": [T] (fraction), "CA": [T] (m^2)}}}.
    Returns a BGR image.
    """
    methods = list(dict.fromkeys(m for per in curves.values() for m in per))
    colours = {m: COLOURS[i % len(COLOURS)] for i, m in enumerate(methods)}
    w, h = panel
    legend_h = 24 * math.ceil(len(methods) / 3) + 12
    img = np.full((h * len(curves) + legend_h, 2 * w, 3), 255, np.uint8)
    for row, (dataset, per) in enumerate(curves.items()):
        names = list(per)
        frames = per[names[0]]["frames"]
        cols = [colours[m] for m in names]
        _panel(img, 0, row * h, w, h, frames, [100 * np.asarray(per[m]["CR"]) for m in names],
               f"{dataset}: CR (%)", cols)
        _panel(img, w, row * h, w, h, frames, [per[m]["CA"] for m in names],
               f"{dataset}: CA (m^2)", cols)
    for i, m in enumerate(methods):
        x, y = 64 + (i % 3) * (2 * w - 80) // 3, h * len(curves) + 18 + 24 * (i // 3)
        cv2.line(img, (x, y - 4), (x + 28, y - 4), colours[m], 3, cv2.LINE_AA)
        cv2.putText(img, m, (x + 36, y), cv2.FONT_HERSHEY_SIMPLEX, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def write_png(path, img):
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: could not encode the PNG")
    atomic_write(path, lambda f: f.write(buf.tobytes()))


# ----------------------------------------------------------------------------- videos

def episode_video(cells, snaps, ends, title, frames_per_goal, size=480):
    """Frames (BGR images) of one recorded episode, one per decision up to its end: the true map,
    explored space, frontiers, the next goal, agent and trail (envs.render), cropped to the
    building, under ``title`` and the frame count, coverage and path length.

    ``snaps``: numpy {"belief": [T + 1, M, M], "pose": [T + 1, 3], "goal": [T + 1, 2],
    "path_length": [T + 1]} (at the reset, then after every decision); ``ends``: the decisions
    until the episode ended.
    """
    font = cv2.FONT_HERSHEY_SIMPLEX
    cells = np.asarray(cells)
    rows, cols = np.nonzero((cells & fl.OUTSIDE) == 0)
    r0, c0 = max(rows.min() - 4, 0), max(cols.min() - 4, 0)
    r1, c1 = min(rows.max() + 5, cells.shape[0]), min(cols.max() + 5, cells.shape[1])
    scale = max(1, size // max(r1 - r0, c1 - c0))
    off = np.array([r0, c0], np.float64)
    explorable = max(int(((cells & fl.EXPLORABLE) > 0).sum()), 1)

    def status(frame, cr, path):
        return f"frame {frame}   CR {cr:.1f}%   path {path:.1f} m"
    width = max([(c1 - c0) * scale] + [cv2.getTextSize(x, font, 0.5, 1)[0][0] + 12
                                       for x in (title, status(99999, 100.0, 999.9))])
    out = []
    for t in range(ends + 1):
        b = snaps["belief"][t]
        cr = (((b & EXPLORED) > 0) & ((cells & fl.EXPLORABLE) > 0)).sum() / explorable
        pose = np.concatenate([snaps["pose"][t][:2] - off, snaps["pose"][t][2:]])
        goal = snaps["goal"][min(t + 1, ends)] - off            # where the agent is heading
        m = render_state(cells[r0:r1, c0:c1], b[r0:r1, c0:c1], pose, goal, scale)
        head = np.full((44, width, 3), 255, np.uint8)
        for i, line in enumerate((title, status(t * frames_per_goal, 100 * cr,
                                                snaps["path_length"][t]))):
            cv2.putText(head, line, (6, 17 + 20 * i), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
        frame = np.full((44 + m.shape[0], head.shape[1], 3), 255, np.uint8)
        frame[:44], frame[44:, :m.shape[1]] = head, m
        out.append(frame)
    return out


def write_gif(path, frames, ms_per_frame=250, hold_ms=1500):
    """An animated GIF (OpenCV's encoder), the last frame held ``hold_ms``."""
    anim = cv2.Animation()
    anim.frames = list(frames)
    anim.durations = [ms_per_frame] * (len(frames) - 1) + [hold_ms]
    ok, buf = cv2.imencodeanimation(".gif", anim)
    if not ok:
        raise OSError(f"{path}: could not encode the GIF")
    atomic_write(path, lambda f: f.write(buf.tobytes()))
