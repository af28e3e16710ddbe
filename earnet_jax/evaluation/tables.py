"""The one table writer of evaluate.py and training: Markdown tables of summary rows, a
one-line summary for log lines, and `results.json` / `results.md` files.

A summary row is a dict with mean / median (degrees), acc10 (a fraction), ns / nt
(`evaluation.TableAccumulator.summary`) and optionally timings and other columns.
"""

import json
import pathlib

import numpy as np

# Accuracy columns only: training's tables, and any table without timings.
ACCURACY_COLUMNS = ("mean", "median", "acc10", "nsnt")


def markdown_table(rows, columns=None):
    """Markdown table of `[(name, summary dict)]`. Columns: Mn, Med, Acc@10 (%), NS/NT, times
    (a missing value, None or not finite, is "-"); `acc<t>` / `auc<t>` columns are
    printed in percent."""
    columns = columns or ("mean", "median", "acc10", "nsnt", "model_s", "averaging_s", "total_s")
    titles = dict(mean="Mn (deg)", median="Med (deg)", nsnt="NS/NT",
                  model_s="Model (s)", averaging_s="Averaging (s)", total_s="Total (s)",
                  num_cameras="#Cam.", time_s="t (s)", peak_rss_mb="peak RSS (MB)",
                  device_peak_mb="device peak (MB)", num_edges="#Edges", k="k",
                  selected_step="selected step", selected_value="val. criterion (deg)",
                  last_step="last step", last_value="val. at last (deg)")
    for t in (5, 10, 20):
        titles.update({f"acc{t}": f"Acc@{t} (%)", f"auc{t}": f"AUC@{t} (%)"})
    lines = ["| Method | " + " | ".join(titles[c] for c in columns) + " |",
             "|---|" + "---:|" * len(columns)]

    def cell(s, c):
        if c == "nsnt":
            return f"{s['ns']}/{s['nt']}"
        v = s.get(c)
        if v is None or (isinstance(v, (float, np.floating)) and not np.isfinite(v)):
            return "-"
        if c.startswith(("acc", "auc")):
            return f"{100 * v:.2f}"
        if isinstance(v, (int, np.integer)):
            return str(v)
        return f"{v:.4f}" if c.endswith("_s") else f"{v:.2f}"

    for name, s in rows:
        lines.append(f"| {name} | " + " | ".join(cell(s, c) for c in columns) + " |")
    return "\n".join(lines)


def _json_default(x):
    if isinstance(x, (np.floating, np.integer)):
        return x.item()
    if isinstance(x, np.ndarray):
        return x.tolist()
    raise TypeError(type(x))


def write_results(out_dir, results, markdown):
    """Writes `results.json` and `results.md` into out_dir and prints the Markdown."""
    out_dir = pathlib.Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "results.json").write_text(json.dumps(results, indent=2, default=_json_default)
                                          + "\n")
    (out_dir / "results.md").write_text(markdown + "\n")
    print(markdown)


def format_summary(summary):
    """One line of a summary row: mean, median, Acc@10 and NS/NT."""
    return (f"mean {summary['mean']:.2f} deg, median {summary['median']:.2f} deg, "
            f"Acc@10 {100 * summary['acc10']:.1f}%, NS/NT {summary['ns']}/{summary['nt']}")
