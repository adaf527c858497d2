"""The paper's reports of an evaluation: Tables I and II (Markdown, CSV, JSON), figure 3 (CR and CA
against frames, one curve per method) and episode videos, drawn with OpenCV, written atomically.

A row is a dict: ``method``, ``dataset``, ``episodes`` and, for each metric of the paper (CR, CA
in m^2, APL in m, SR), its mean over the episodes and ``<metric>_std``; ``per_episode`` keeps each
metric's episodes (seed-major, then floor: the same order for every method of a sweep), which
``paired`` compares episode by episode.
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
from envs.world import trained_world
from lite_jax.checkpoint import atomic_write
from lite_jax.topology import STATES

METRICS = ("CR", "CA", "APL", "SR")
HEADERS = {"CR": "CR↑", "CA": "CA (m²)↑", "APL": "APL (m)↑", "SR": "SR↑"}
DIGITS = {"CR": 3, "CA": 1, "APL": 3, "SR": 3, "Steps": 0}   # as printed in the paper's tables
TABLE3_PAIRED = ("CR", "Steps", "SR")      # Table III's metrics compared per building episode
# one colour per method (BGR; matplotlib's tab10)
COLOURS = [(180, 119, 31), (14, 127, 255), (44, 160, 44), (40, 39, 214), (189, 103, 148),
           (75, 86, 140), (194, 119, 227), (127, 127, 127), (34, 189, 188), (207, 190, 23)]


# ----------------------------------------------------------------------------- tables

def summarize(method, dataset, cr, ca, apl, success, floor=None):
    """A row from per-episode metrics: mean and (population) std over all episodes. ``floor``:
    each episode's floor (or building), the unit its standard errors take (``clustered_se``);
    None: every episode on a floor of its own."""
    row = {"method": method, "dataset": dataset, "episodes": int(np.size(cr)), "per_episode": {}}
    for name, v in zip(METRICS, (cr, ca, apl, success)):
        v = np.asarray(v, np.float64).ravel()
        row[name], row[name + "_std"] = float(v.mean()), float(v.std())
        row["per_episode"][name] = v.tolist()
    if floor is not None:
        row["per_episode"]["floor"] = np.asarray(floor).ravel().tolist()
    return row


def clustered_se(x, cluster=None):
    """Standard error of the mean of ``x`` with the cluster (the floor) as the unit: the sample std
    of the clusters' means / sqrt(clusters). Seeds on one floor are not independent samples of
    the floors, so counting each episode as one would overstate a margin. (Every cluster holds
    as many episodes here: the mean of the cluster means is the mean.)"""
    x = np.asarray(x, np.float64)
    if cluster is None:
        means = x
    else:
        ids, inv = np.unique(np.asarray(cluster), return_inverse=True)
        means = np.bincount(inv, weights=x) / np.bincount(inv)
    return float(means.std(ddof=1) / math.sqrt(means.size)) if means.size > 1 else float("nan")


def paired(rows, reference, metrics=METRICS):
    """Each row's difference from the ``reference`` method's row of its data set, episode by
    episode (same floors, same seeds): per metric the mean difference and its standard error
    with the floor as the unit (``clustered_se``; rows without floors: the episode). Far smaller
    than the std over floors, which the floors' own spread dominates. Rows without a reference
    row of the same episodes are left out."""
    ref = {r.get("dataset"): r for r in rows if r["method"] == reference}
    out = []
    for r in rows:
        base, n = ref.get(r.get("dataset")), len(r["per_episode"][metrics[0]])
        if base is None or r is base or n != len(base["per_episode"][metrics[0]]) or n < 2:
            continue
        floor = r["per_episode"].get("floor")
        if floor != base["per_episode"].get("floor"):
            continue   # not the same episodes
        row = {"method": r["method"], "dataset": r.get("dataset"), "reference": reference, "episodes": n,
               "floors": len(set(floor)) if floor is not None else n}
        for m in metrics:
            d = np.asarray(r["per_episode"][m]) - np.asarray(base["per_episode"][m])
            row[m], row[m + "_se"] = float(d.mean()), clustered_se(d, floor)
        out.append(row)
    return out


def markdown_paired(rows, metrics=METRICS, digits=DIGITS):
    """``paired``'s rows: mean difference (± its standard error) per metric and data set."""
    datasets = list(dict.fromkeys(r["dataset"] for r in rows))
    methods = list(dict.fromkeys(r["method"] for r in rows))
    by = {(r["method"], r["dataset"]): r for r in rows}
    head = ["Method"] + [f"{d} Δ{m}" if d else f"Δ{m}" for d in datasets for m in metrics]
    lines = [f"Against {rows[0]['reference']}, episode by episode (± standard error, the floor as the unit):"
             if rows else "", "",
             "| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for meth in methods:
        cells = [f"{by[meth, d][m]:+.{digits[m]}f}(±{by[meth, d][m + '_se']:.{digits[m]}f})"
                 if (meth, d) in by else "–" for d in datasets for m in metrics]
        lines.append("| " + " | ".join([meth] + cells) + " |")
    return "\n".join(lines) + "\n"


# what makes two runs' episodes the same: per data set for Table I / II (results.json), per run for
# Table III (table3.json)
SAME_2D = ("source", "floors", "world")
SAME_3 = ("preset", "split", "meshes", "sensing", "world", "topology", "frames_per_floor",
          "camera_pitch_deg", "floors", "seeds")


def merge_runs(paths):
    """The rows of several eval.py runs of the same episodes, for ``paired`` across runs (e.g. a
    ``--greedy`` run against the baselines of another): results.json (Tables I and II; the data
    sets they share must have the same source (split or files), floors, world and seeds) or
    table3.json (Table III; the same buildings, world, topology, sensing and seeds), not a mix.
    A row (method, data set) in two runs must be the same episodes, else SystemExit names the file
    and field. Returns (rows, the metrics to pair: ``METRICS`` or ``TABLE3_PAIRED``)."""
    merged, first, first_kind = {}, {}, None
    for path in paths:
        try:
            with open(path) as f:
                run = json.load(f)
            rows, seeds = run["rows"], run["seeds"]
            kind = "table3.json" if "buildings" in run else "results.json"
            datasets = {None: {k: run[k] for k in SAME_3}} if kind == "table3.json" else \
                {name: {**{k: ds.get(k) for k in SAME_2D}, "seeds": seeds} for name, ds in run["datasets"].items()}
        except (OSError, ValueError, KeyError, TypeError, AttributeError) as e:
            raise SystemExit(f"{path}: not an eval.py results.json or table3.json ({type(e).__name__}: {e})")
        first_kind = first_kind or (kind, path)
        if kind != first_kind[0]:
            raise SystemExit(f"{path}: a {kind}, {first_kind[1]} is the other kind: pair Table I / II runs or "
                             "Table III runs, not both")
        for name, ds in datasets.items():
            if isinstance(ds.get("world"), dict):   # G = 0 is G = M
                ds["world"] = trained_world(ds["world"])
            seen = first.setdefault(name, (path, ds))
            for field in ds:
                mine, theirs = ds[field], seen[1][field]
                where = f"datasets.{name}.{field}" if name and field != "seeds" else field
                if mine != theirs and isinstance(mine, dict) and isinstance(theirs, dict):   # name the key
                    k = next(k for k in {**theirs, **mine} if mine.get(k) != theirs.get(k))
                    where, mine, theirs = f"{where}.{k}", mine.get(k), theirs.get(k)
                if mine != theirs:
                    raise SystemExit(f"{path}: {where} is {mine!r}; expected {theirs!r} as in "
                                     f"{seen[0]} (not the same episodes)")
        for r in rows:
            if "per_episode" not in r:
                raise SystemExit(f"{path}: row {r.get('method')!r} has no per_episode (an eval.py run before "
                                 "paired.md); rerun it")
            key = (r["method"], r.get("dataset"))
            if key in merged and merged[key][1]["per_episode"] != r["per_episode"]:
                on = f" on {key[1]}" if key[1] else ""
                raise SystemExit(f"{path}: row {key[0]!r}{on} differs from {merged[key][0]}'s episode "
                                 "by episode (not the same episodes)")
            merged.setdefault(key, (path, r))
    return [r for _, r in merged.values()], TABLE3_PAIRED if first_kind and first_kind[0] == "table3.json" else METRICS


def main(argv=None):
    """``python -m lite_jax.report paired RUN/results.json ... [--reference LABEL]``: paired.md's
    table over the rows of several runs of the same episodes (or their table3.json: Table III's
    CR, Steps and SR per building episode)."""
    import argparse
    ap = argparse.ArgumentParser(description=main.__doc__)
    sub = ap.add_subparsers(dest="cmd", required=True)
    pp = sub.add_parser("paired", help="every row against one, episode by episode, across runs")
    pp.add_argument("results", nargs="+", help="eval.py results.json files (2D runs) or table3.json files "
                    "(--multi-floor runs)")
    pp.add_argument("--reference", default="Nearest Frontier", help="the row label to subtract "
                    "(default: %(default)s)")
    a = ap.parse_args(argv)
    rows, metrics = merge_runs(a.results)
    if not any(r["method"] == a.reference for r in rows):
        raise SystemExit(f"--reference {a.reference!r}: no such row; rows: "
                         f"{', '.join(sorted({r['method'] for r in rows}))}")
    text = markdown_paired(paired(rows, a.reference, metrics), metrics)
    print(text, end="")
    return text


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


def summarize_goal_trace(method, dataset, expert, trace):
    """Where a method's goals go against an expert's on the method's own observations
    (``rollout.record_episodes``' goal trace, {name: [T, B]} NaN where not counted): the
    quartiles of each distance in cells, and the share of goals within 10 cells (0.5 m) of the
    expert's."""
    gap = np.asarray(trace["expert_gap"], np.float64)
    row = {"method": method, "dataset": dataset, "expert": expert,
           "decisions": int(np.isfinite(np.asarray(trace["goal_range"])).sum()),
           "compared": int(np.isfinite(gap).sum()),
           "within_10": float(np.mean(gap[np.isfinite(gap)] < 10)) if np.isfinite(gap).any() else float("nan")}
    for name in ("expert_gap", "frontier_gap", "goal_range", "expert_range"):
        v = np.asarray(trace[name], np.float64)
        v = v[np.isfinite(v)]
        row[name] = np.percentile(v, [25, 50, 75]).tolist() if v.size else [float("nan")] * 3
    return row


def markdown_goal_trace(rows):
    """The goal trace's rows: medians (quartiles) in cells."""
    q = lambda v: f"{v[1]:.1f} ({v[0]:.1f}-{v[2]:.1f})"
    lines = ["| Method | data set | decisions | to the expert's goal | within 10 cells | to a frontier "
             "| from the agent | expert's from the agent |", "|" + "---|" * 8]
    for r in rows:
        lines.append(f"| {r['method']} | {r['dataset']} | {r['compared']}/{r['decisions']} | {q(r['expert_gap'])} "
                     f"| {r['within_10']:.2f} | {q(r['frontier_gap'])} | {q(r['goal_range'])} "
                     f"| {q(r['expert_range'])} |")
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
    boxes, scale = legend_layout(methods, 2 * w)
    legend_h = max([b[3] for b in boxes], default=0) + 12
    img = np.full((h * len(curves) + legend_h, 2 * w, 3), 255, np.uint8)
    for row, (dataset, per) in enumerate(curves.items()):
        names = list(per)
        frames = per[names[0]]["frames"]
        cols = [colours[m] for m in names]
        _panel(img, 0, row * h, w, h, frames, [100 * np.asarray(per[m]["CR"]) for m in names],
               f"{dataset}: CR (%)", cols)
        _panel(img, w, row * h, w, h, frames, [per[m]["CA"] for m in names],
               f"{dataset}: CA (m^2)", cols)
    for m, (x, y0, _, y1) in zip(methods, boxes):
        y = h * len(curves) + y1 - 6       # the text's baseline
        cv2.line(img, (x, y - 4), (x + 28, y - 4), colours[m], 3, cv2.LINE_AA)
        cv2.putText(img, m, (x + 36, y), cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def legend_layout(labels, width, scale=0.5, margin=16):
    """(boxes, font scale) of figure 3's legend: one (x0, y0, x1, y1) per label (a 28 px line, then
    the label), y from the legend's top, in as many equal columns (at most 3) as the longest label
    allows, every box inside [margin, width - margin]; a label too long for the width shrinks the font."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    avail = width - 2 * margin
    text_w = max([cv2.getTextSize(m, font, scale, 1)[0][0] for m in labels], default=0)
    while 36 + text_w > avail and scale > 0.05:   # (text width is not quite linear in the scale)
        scale *= 0.97 * avail / (36 + text_w)
        text_w = max(cv2.getTextSize(m, font, scale, 1)[0][0] for m in labels)
    col_w = 36 + text_w + 24
    cols = max(1, min(3, len(labels), avail // col_w))
    col_w = avail // cols
    boxes = []
    for i, m in enumerate(labels):
        x0, y0 = margin + (i % cols) * col_w, 6 + 24 * (i // cols)
        boxes.append((x0, y0, x0 + 36 + cv2.getTextSize(m, font, scale, 1)[0][0], y0 + 24))
    return boxes, scale


def write_png(path, img):
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise OSError(f"{path}: could not encode the PNG")
    atomic_write(path, lambda f: f.write(buf.tobytes()))


# ----------------------------------------------------------------------------- videos

def building_box(cells, margin=4):
    """(r0, r1, c0, c1): the rows and columns of a map (or of a stack of maps) inside the
    building, with ``margin`` cells around."""
    inside = np.any((np.asarray(cells) & fl.OUTSIDE) == 0, axis=tuple(range(np.ndim(cells) - 2)))
    rows, cols = np.nonzero(inside)
    return (max(rows.min() - margin, 0), min(rows.max() + margin + 1, inside.shape[0]),
            max(cols.min() - margin, 0), min(cols.max() + margin + 1, inside.shape[1]))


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
    r0, r1, c0, c1 = building_box(cells)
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


# ----------------------------------------------------------------------------- Table III

def summarize_multifloor(method, coverage, n_floors, frames, all_explored, floors_reached, building=None):
    """A Table III row from per-building results: ``coverage`` [E, F] (CR of each floor; floors
    >= ``n_floors`` [E] are padding), ``frames`` [E] until AllExplored (or the budget),
    ``all_explored`` [E] and ``floors_reached`` [E]. CR is the mean (and population std) over
    every floor of every building, ``CR_floor<f>`` over the buildings with a floor f; Steps the
    mean frames; SR the share of buildings where AllExplored came with every floor reached.
    ``building`` [E]: each episode's building, the unit of paired standard errors."""
    cov, n = np.asarray(coverage, np.float64), np.asarray(n_floors)
    real = np.arange(cov.shape[1])[None] < n[:, None]
    steps = np.asarray(frames, np.float64)
    done = np.asarray(all_explored, bool) & (np.asarray(floors_reached) == n)
    row = {"method": method, "buildings": int(len(n)), "floors": int(real.sum()),
           "CR": float(cov[real].mean()), "CR_std": float(cov[real].std()),
           "Steps": float(steps.mean()), "Steps_std": float(steps.std()), "SR": float(done.mean()),
           "floors_reached": float((np.asarray(floors_reached) / n).mean()),
           # per building episode, for ``paired(rows, ref, TABLE3_PAIRED)``: CR the mean of its floors
           "per_episode": {"CR": (np.where(real, cov, 0).sum(1) / n).tolist(), "Steps": steps.tolist(),
                           "SR": done.astype(np.float64).tolist()}}
    if building is not None:   # the unit of its standard errors
        row["per_episode"]["floor"] = np.asarray(building).ravel().tolist()
    for f in range(cov.shape[1]):
        row[f"CR_floor{f}"] = float(cov[real[:, f], f].mean()) if real[:, f].any() else None
    return row


def _floor_columns(rows):
    return sorted({k for r in rows for k in r if k.startswith("CR_floor")}, key=lambda k: int(k[8:]))


def markdown3(rows):
    """Table III: a row per method, CR and Steps (mean ± std), SR, the share of floors reached
    and the mean CR of each floor (floor 0 is the ground floor); best CR, Steps and SR in bold."""
    floors = _floor_columns(rows)
    head = ["Method", "CR↑", "Steps↓", "SR↑", "floors reached"] + [f"CR floor {k[8:]}" for k in floors]
    top = {"CR": max(round(r["CR"], 3) for r in rows), "Steps": min(round(r["Steps"]) for r in rows),
           "SR": max(round(r["SR"], 3) for r in rows)}

    def entry(r, k, text):
        best = round(r[k]) == top[k] if k == "Steps" else round(r[k], 3) == top[k]
        return f"**{text}**" if best else text
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["method"], entry(r, "CR", f"{r['CR']:.3f}") + f"(±{r['CR_std']:.3f})",
                 entry(r, "Steps", f"{r['Steps']:.0f}") + f"(±{r['Steps_std']:.0f})",
                 entry(r, "SR", f"{r['SR']:.3f}"), f"{r['floors_reached']:.3f}"]
        cells += ["–" if r.get(k) is None else f"{r[k]:.3f}" for k in floors]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def csv3_text(rows):
    """Table III's rows as CSV, numbers at full precision (empty: no building has that floor)."""
    fields = ["method", "buildings", "floors", "CR", "CR_std", "Steps", "Steps_std", "SR",
              "floors_reached"] + _floor_columns(rows)
    out = io.StringIO()
    w = csv.DictWriter(out, fields, lineterminator="\n")
    w.writeheader()
    w.writerows({k: "" if r.get(k) is None else r[k] for k in fields} for r in rows)
    return out.getvalue()


# ----------------------------------------------------------------------------- multi-floor maps

_EDGE_OPEN, _EDGE_VISITED, _EDGE_UNREACHABLE = (0, 140, 255), (0, 160, 0), (0, 0, 220)


def titled(img, lines, width=None):
    """``img`` under lines of text (BGR, white background)."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    width = max([width or 0, img.shape[1]] + [cv2.getTextSize(t, font, 0.5, 1)[0][0] + 12 for t in lines])
    out = np.full((20 * len(lines) + 6 + img.shape[0], width, 3), 255, np.uint8)
    for i, t in enumerate(lines):
        cv2.putText(out, t, (6, 17 + 20 * i), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    out[20 * len(lines) + 6:, :img.shape[1]] = img
    return out


def floor_map(cells, belief, box, scale, pose=None, goal=None):
    """A floor's true map and final belief (envs.render), cropped to ``box`` (building_box), world
    y up; the agent and its goal where given (global (row, col[, yaw]))."""
    r0, r1, c0, c1 = box
    off = np.array([r0, c0], np.float64)
    p = np.array([-1e4, -1e4, 0.0]) if pose is None else \
        np.concatenate([np.asarray(pose)[:2] - off, np.asarray(pose)[2:3]])   # no agent: off the picture
    return np.ascontiguousarray(render_state(np.asarray(cells)[r0:r1, c0:c1], np.asarray(belief)[r0:r1, c0:c1],
                                             p, None if goal is None else np.asarray(goal) - off, scale))


def node_floors(topo, floor_z, tol):
    """The building floor of each topology node (-1: none at its height, or not seen)."""
    d = np.abs(np.asarray(topo.z)[:, None] - np.asarray(floor_z)[None])
    return np.where(np.asarray(topo.seen) & (d.min(1) <= tol), d.argmin(1), -1)


def topology_picture(topo, cells, floor_z, tol, title, width=400):
    """The final floor-stair topology: a box per floor node (its map on the floor's true map,
    higher floors above, labelled with the floor, z, CR and done), a bracket on the right per stair
    edge between the nodes it joins (green visited, red unreachable, orange open; a stub when
    not traversed), each stair's fitted rectangle outlined on its nodes. ``topo``: one numpy
    Topology; ``cells`` [F, M, M]; ``floor_z`` [F]."""
    font = cv2.FONT_HERSHEY_SIMPLEX
    cells = np.asarray(cells)
    node_floor = node_floors(topo, floor_z, tol)
    nodes = sorted(np.nonzero(node_floor >= 0)[0], key=lambda i: -float(topo.z[i]))
    box = building_box(cells)
    r0, r1, c0, c1 = box
    scale = max(1, width // max(r1 - r0, c1 - c0))
    valid = np.nonzero(np.asarray(topo.valid))[0]
    colour = {int(k): _EDGE_UNREACHABLE if topo.unreachable[k] else _EDGE_VISITED if topo.visited[k]
              else _EDGE_OPEN for k in valid}
    tiles, anchor = [], {}
    for i in nodes:
        f = int(node_floor[i])
        here = int(topo.floor) == i
        img = floor_map(cells[f], topo.belief[i], box, scale, np.asarray(topo.pose)[[0, 1, 3]] if here else None)
        for k in valid:
            if i not in (int(topo.floor_a[k]), int(topo.floor_b[k])):
                continue
            c, a = np.asarray(topo.centre[k], np.float64), np.asarray(topo.axis[k], np.float64)
            n = np.array([-a[1], a[0]])
            corners = [c + sa * float(topo.half_len[k]) * a + sn * float(topo.half_wid[k]) * n
                       for sa, sn in ((1, 1), (1, -1), (-1, -1), (-1, 1))]
            px = np.array([[(q[1] - c0) * scale, (r1 - q[0]) * scale] for q in corners], np.int32)
            cv2.polylines(img, [px], True, colour[int(k)], 2, cv2.LINE_AA)
            cv2.putText(img, f"e{k}", tuple(px.min(0) - [0, 4]), font, 0.45, colour[int(k)], 1, cv2.LINE_AA)
        explorable = (cells[f] & fl.EXPLORABLE) > 0
        cr = (((np.asarray(topo.belief[i]) & EXPLORED) > 0) & explorable).sum() / max(explorable.sum(), 1)
        tile = titled(img, [f"floor {f}  z={float(topo.z[i]):.1f} m  CR {cr:.3f}"
                             + ("  done" if topo.done[i] else "") + ("  (agent)" if here else "")])
        tiles.append(tile)
    w = max(t.shape[1] for t in tiles) if tiles else width
    gap, margin = 16, 40 + 24 * len(valid)
    y, pieces = 0, []
    for i, t in zip(nodes, tiles):
        anchor[i] = y + t.shape[0] // 2
        y += t.shape[0] + gap
        pieces.append(t)
    canvas = np.full((max(y, 1), w + margin, 3), 255, np.uint8)
    y = 0
    for t in pieces:
        canvas[y:y + t.shape[0], :t.shape[1]] = t
        y += t.shape[0] + gap
    for j, k in enumerate(valid):
        a, b = int(topo.floor_a[k]), int(topo.floor_b[k])
        if a not in anchor:
            continue
        x = w + 16 + 24 * j
        ya = anchor[a]
        yb = anchor[b] if b in anchor else ya - 30
        cv2.line(canvas, (w, ya), (x, ya), colour[int(k)], 2)
        cv2.line(canvas, (x, ya), (x, yb), colour[int(k)], 2)
        cv2.line(canvas, (w, yb) if b in anchor else (x, yb), (x, yb), colour[int(k)], 2)
        cv2.putText(canvas, f"e{k}" if b in anchor else f"e{k}?", (x - 8, (ya + yb) // 2), font, 0.45,
                    (0, 0, 0), 1, cv2.LINE_AA)
    return titled(canvas, [title, f"final state {STATES[int(topo.state)]}; stairs: green visited, "
                                   "red unreachable, orange open"])


if __name__ == "__main__":
    main()
