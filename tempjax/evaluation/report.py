"""Files of an evaluation: CSV tables, a Markdown report and PNG figures, written all or nothing."""
from __future__ import annotations

import csv
import math
from pathlib import Path

import numpy as np

from .. import _staging, plot
from .grid import COLUMNS, GridResult, Summary

MARKER = "results.csv"  # a folder holding it is an earlier report and may be replaced
TOP = 10


def staged_folder(out):
    """`tempjax._staging.staged_folder` for a report: `out` must be empty or an earlier report."""
    return _staging.staged_folder(out, MARKER, "an earlier report")


def check_out(out) -> None:
    """Raise ValueError unless `out` is absent, an empty folder or an earlier report."""
    _staging.check_out(out, MARKER, "an earlier report")


def write_report(folder, result: GridResult, summary: Summary, description: dict) -> list[Path]:
    """Write every file of the report into `folder`; `description` (name -> text) heads results.md.
    Returns the paths written."""
    folder = Path(folder)
    written = [
        _write_csv(folder / "results.csv", ("label",) + COLUMNS,
                   [{"label": label, **row} for label, row in zip(result.labels, summary.rows)]),
        _write_csv(folder / "domination.csv", ("label", "n_d", "n_s", "delta", "mean_deviation"),
                   [{"label": result.labels[i], **{k: summary.rows[i][k] for k in
                     ("n_d", "n_s", "delta", "mean_deviation")}} for i in _by_domination(summary)]),
        _write_csv(folder / "pairwise.csv", ("first", "second", "statistic", "pvalue",
                                             "first_better"), _pairs(result, summary)),
        _write_csv(folder / "cases.csv", ("label", "map_session", "session", "place", "selected",
                                          "n_matched", "n_correct", "n_incorrect", "shift",
                                          "deviation"), _cases(result)),
    ]
    written.append(folder / "results.md")
    written[-1].write_text(markdown(result, summary, description), encoding="utf-8")
    order = _by_deviation(summary)
    best = [i for i in order if i][:TOP]
    cdf_path = folder / "deviation_cdf.png"
    # The x axis reaches the largest deviation of the drawn configurations: every case shows.
    plot.deviation_cdf(result.deviation, result.labels, highlight=best, baseline=0,
                       limit=float(np.max(result.deviation[[0] + best])) * 1.02,
                       title="Heading deviation: the baseline and the ten best configurations"
                       ).savefig(cdf_path)
    shown = sorted(best + [0], key=order.index)
    bars_path = folder / "r_ca.png"
    plot.bars([summary.rows[i]["r_ca"] for i in shown], [result.labels[i] for i in shown],
              "r_c/a (correct / all matches)", baseline=shown.index(0),
              title=f"Share of correct matches: the baseline and\nthe {len(best)} configurations "
                    "of lowest mean deviation", horizontal=True).savefig(bars_path)
    return written + [cdf_path, bars_path]


def _by_deviation(summary: Summary) -> list[int]:
    return sorted(range(len(summary.rows)),
                  key=lambda i: (summary.rows[i]["mean_deviation"], i))


def _by_domination(summary: Summary) -> list[int]:
    return sorted(range(len(summary.rows)),
                  key=lambda i: (-summary.rows[i]["delta"], summary.rows[i]["mean_deviation"], i))


def _pairs(result: GridResult, summary: Summary):
    tests = summary.tests
    count = len(result.labels)
    for i in range(count):
        for j in range(count):
            if i != j:
                yield {"first": result.labels[i], "second": result.labels[j],
                       "statistic": tests.statistic[i, j], "pvalue": tests.pvalue[i, j],
                       "first_better": bool(tests.better[i, j])}


def _cases(result: GridResult):
    for index, label in enumerate(result.labels):
        for case in range(len(result.sessions)):
            yield {"label": label, "session": int(result.sessions[case]),
                   "map_session": ("" if result.map_sessions is None
                                   else int(result.map_sessions[case])),
                   "place": int(result.places[case]), "selected": int(result.selected[index, case]),
                   "n_matched": int(result.n_matched[index, case]),
                   "n_correct": int(result.n_correct[index, case]),
                   "n_incorrect": int(result.n_incorrect[index, case]),
                   "shift": float(result.shift[index, case]),
                   "deviation": float(result.deviation[index, case])}


def _write_csv(path: Path, columns, rows) -> Path:
    with open(path, "w", newline="", encoding="utf-8") as file:
        writer = csv.DictWriter(file, fieldnames=list(columns), extrasaction="ignore")
        writer.writeheader()
        for row in rows:
            writer.writerow({key: _cell(value) for key, value in row.items()})
    return path


def _cell(value) -> str:
    if value is None:
        return ""
    if isinstance(value, (bool, np.bool_)):
        return "true" if value else "false"
    if isinstance(value, (float, np.floating)):
        return "nan" if math.isnan(value) else f"{float(value):.6g}"
    return str(value)


_TABLE = (("configuration", "label"), ("selected", "selected"), ("n_matched", "n_matched"),
          ("n_correct", "n_correct"), ("n_incorrect", "n_incorrect"), ("r_c/a", "r_ca"),
          ("r_c/i", "r_ci"), ("mean dev.", "mean_deviation"), ("median dev.", "median_deviation"),
          ("dev. < 35 px", "share_under_35"), ("n_d", "n_d"), ("n_s", "n_s"), ("δ", "delta"),
          ("Δ dev. [95% CI]", "deviation_interval"), ("p dev. (Holm)", "p_deviation_holm"),
          ("Δ r_c/a [95% CI]", "r_ca_interval"), ("p r_c/a (Holm)", "p_r_ca_holm"),
          ("vs baseline (Holm)", "verdict"))


def _table(result: GridResult, summary: Summary, indices) -> str:
    lines = ["| " + " | ".join(title for title, _ in _TABLE) + " |",
             "|" + "|".join("---" for _ in _TABLE) + "|"]
    for index in indices:
        row = {"label": result.labels[index], **summary.rows[index]}
        for name in ("deviation", "r_ca"):
            row[f"{name}_interval"] = (
                f"{row[f'{name}_difference']:+.3g} [{row[f'{name}_ci_low']:+.3g}, "
                f"{row[f'{name}_ci_high']:+.3g}]")
        row["verdict"] = ", ".join(f"{verdict} on {name}" for name, verdict in (
            ("deviation", row["deviation_vs_baseline"]), ("r_c/a", row["r_ca_vs_baseline"]))
            if verdict)
        cells = []
        for _, key in _TABLE:
            value = row[key]
            if key == "label" and index == 0:
                value = f"**{value}** (baseline)"
            if index == 0 and key in ("deviation_interval", "p_deviation_holm", "r_ca_interval",
                                      "p_r_ca_holm"):
                value = ""
            cells.append(_markdown_cell(value))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _markdown_cell(value) -> str:
    if isinstance(value, (float, np.floating)):
        return "–" if math.isnan(value) else f"{float(value):.4g}"
    return str(value)


def verdict(result: GridResult, summary: Summary) -> str:
    """Markdown: which configurations are significantly better or worse than the baseline on the
    heading deviation and on r_c/a (paired t-tests, Holm's correction over the configurations)."""
    rows = summary.rows
    alpha, cases, tested = summary.tests.alpha, len(result.sessions), len(rows) - 1
    lines = []
    for name, key in (("lower heading deviation", "deviation"), ("higher r_c/a", "r_ca")):
        winners = [i for i in range(1, len(rows)) if rows[i][f"{key}_vs_baseline"] == "better"]
        losers = [i for i in range(1, len(rows)) if rows[i][f"{key}_vs_baseline"] == "worse"]
        setup = (f"(paired t-test on {cases} paired cases, Holm-corrected for {tested} "
                 f"configurations, p < {alpha:g})")
        if winners:
            best = min(winners, key=lambda i: rows[i][f"p_{key}_holm"])
            text = (f"{len(winners)} configuration(s) have a significantly {name} than the baseline "
                    f"{setup}: " + ", ".join(result.labels[i] for i in winners)
                    + f"; the strongest evidence: {result.labels[best]} (Holm p = "
                    f"{rows[best][f'p_{key}_holm']:.3g}).")
        else:
            text = f"No configuration has a significantly {name} than the baseline {setup}."
        lines.append(f"- {text} {len(losers)} configuration(s) are significantly worse.")
    uncorrected = [i for i in range(1, len(rows)) if rows[i]["vs_baseline"] == "better"]
    lines.append(f"- Without the correction (the thesis' test, used by the domination table): "
                 f"{len(uncorrected)} configuration(s) have a lower deviation at p < {alpha:g}.")
    return "\n".join(lines)


def best_table(result: GridResult, summary: Summary, count: int = TOP) -> str:
    """Markdown: the baseline and the `count` configurations of lowest mean deviation."""
    return _table(result, summary, [0] + [i for i in _by_deviation(summary) if i][:count])


def domination_table(result: GridResult, summary: Summary) -> str:
    """Markdown: n_d, n_s and δ of every configuration, by δ."""
    lines = ["| configuration | n_d | n_s | δ | mean dev. |", "|---|---|---|---|---|"]
    for index in _by_domination(summary):
        row = summary.rows[index]
        lines.append(f"| {result.labels[index]} | {row['n_d']} | {row['n_s']} | {row['delta']} | "
                     f"{row['mean_deviation']:.4g} |")
    return "\n".join(lines)


def markdown(result: GridResult, summary: Summary, description: dict) -> str:
    """results.md: the setup, the verdict against the baseline, the best configurations, the
    domination table and the full table."""
    count = min(TOP, len(summary.rows) - 1)
    lines = ["# Seasonal evaluation", ""]
    lines += [f"- {name}: {text}" for name, text in description.items()]
    lines += [f"- test cases (traversal x local map), paired across configurations: "
              f"{len(result.sessions)}",
              f"- configurations: {len(result.labels)} (the baseline and "
              f"{len(result.labels) - 1} temporal ones)", ""]
    lines += ["## Against the baseline", "", verdict(result, summary), ""]
    lines += [f"## The baseline and the {count} configurations of lowest mean deviation", "",
              best_table(result, summary, count), ""]
    lines += ["## Domination (paired t-tests of the deviations between every two configurations)",
              "", "n_d: configurations it significantly beats; n_s: configurations that "
              "significantly beat it; δ = n_d − n_s.", "", domination_table(result, summary), ""]
    lines += ["## All configurations", "", _table(result, summary, range(len(result.labels))),
              "", "Columns: means over the test cases; r_c/a = correct / all matches, r_c/i = "
              "correct / (incorrect + 1); deviation = |true offset − estimated offset| in pixels; "
              "Δ: mean paired difference from the baseline (configuration − baseline) with its "
              "95% bootstrap interval; p (Holm): the paired t-test against the baseline, "
              "Holm-corrected over the configurations.",
              "", "Figures: deviation_cdf.png (the deviation's distribution), r_ca.png.", ""]
    return "\n".join(lines)
