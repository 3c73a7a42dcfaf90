"""``report.md`` (the paper's Table 2 layout, mean +- 95 % CI) and the PNG plots.

Statistics: per condition (scenario, swarm size, sweep setting) and policy, the mean
over seeds with a 95 % confidence interval from Student's t with n - 1 degrees of
freedom (n = episodes with a defined value). Seeds are paired across policies, so
the best policy in a column is compared with every other one by a two-sided paired
t-test over the seeds both have; a difference with p >= 0.05 is marked as not
significant. Nothing is dropped: every finished episode is in the numbers. Over two or
more scenarios, a pooled section puts every episode of a swarm size and sweep setting in one
table (e.g. a folder of generated maps as one set), paired by (scenario, seed).

Scenarios are labelled by their ``name`` (the record's ``scenario_name``), not by the path a
``--scenarios`` file was given as; two scenarios of one name are told apart by the file's stem,
or by the whole path where the stems agree too (:func:`scenario_labels`).
"""

from __future__ import annotations

import math
from collections import defaultdict
from pathlib import Path

import numpy as np
from scipy import stats

# (metric, column title, higher is better; None: neither, no best is marked)
TABLE2 = (
    ("coverage_pct", "Coverage (%)", True),
    ("coverage_bound_pct", "Coverage bound (%)", None),
    ("energy_wh_per_drone", "Energy (Wh/drone)", False),
    ("detection_accuracy_pct", "Detection accuracy (%)", True),
    ("false_alarms_per_h", "False alarms (/h)", False),
)
PATROL = (
    ("detection_censored_pct", "Detection, late unseen apart (%)", True),
    ("detection_ceiling_pct", "Strict detection ceiling (%)", None),
    ("ttd_median_s", "TTD median (s)", False),
    ("idleness_mean_s", "Idleness mean (s)", False),
    ("crossing_detect_weakest_pct", "Weakest-segment look (%)", True),
    ("energy_wh_per_km2", "Wh per km2 covered", False),
)
SAFETY = (
    ("drones_lost", "Drones lost", False),
    ("no_fly_entries", "No-fly entries", False),
    ("agl_mean_m", "Mean AGL (m)", None),
    ("drones_failed", "Of them hardware failures", None),
)
RESILIENCE = (
    ("coverage_before_loss_pct", "Coverage before loss (%)", True),
    ("coverage_after_loss_pct", "Coverage after loss (%)", True),
    ("resilience_coverage_pct", "Coverage after/before (%)", True),
    ("resilience_idleness_pct", "Idleness before/after (%)", True),
)
TRACKING = (
    ("alert_precision_pct", "Alert precision (%)", True),
    ("time_to_confirm_s", "Time to confirm (s)", False),
    ("tracking_mota", "MOTA", True),
    ("tracking_idf1", "IDF1", True),
    ("tracking_motp_m", "MOTP (m)", False),
    ("id_switches", "ID switches", False),
)
MISSES = (  # diagnostics, not scores: no best is marked
    ("missed_unseen_pct", "Never in view (%)", None),
    ("missed_unreported_pct", "In view, not reported (%)", None),
    ("missed_unconfirmed_pct", "Tracked, not confirmed (%)", None),
)
CONDITION_FACTS = ("coverage_bound_pct",)  # the same for every policy and seed of a condition: shown without a CI
ALPHA = 0.05


def values(records: list[dict], metric: str) -> np.ndarray:
    v = [r.get(metric) for r in records]
    return np.array([x for x in v if x is not None and not math.isnan(x)], dtype=float)


def mean_ci(x: np.ndarray) -> tuple[float, float]:
    """Mean and 95 % CI half-width (Student t); half-width NaN with fewer than 2 values."""
    if len(x) == 0:
        return math.nan, math.nan
    if len(x) < 2:
        return float(x.mean()), math.nan
    half = stats.t.ppf(1 - ALPHA / 2, len(x) - 1) * x.std(ddof=1) / math.sqrt(len(x))
    return float(x.mean()), float(half)


def paired_p(a: list[dict], b: list[dict], metric: str) -> tuple[float, int]:
    """Two-sided paired t-test p-value over the (scenario, seed) episodes both record lists have."""
    va = {(r["scenario"], r["seed"]): r.get(metric) for r in a}
    vb = {(r["scenario"], r["seed"]): r.get(metric) for r in b}
    pairs = [(va[s], vb[s]) for s in va if s in vb and va[s] is not None and vb[s] is not None
             and not math.isnan(va[s]) and not math.isnan(vb[s])]
    if len(pairs) < 2:
        return math.nan, len(pairs)
    x, y = np.array(pairs).T
    if np.allclose(x - y, 0):
        return 1.0, len(pairs)
    return float(stats.ttest_rel(x, y).pvalue), len(pairs)


def condition_label(scenario: str, n: int, sweep: str) -> str:
    return f"{scenario}, {n} drones" + (f", {sweep}" if sweep else "")


def scenario_labels(records: list[dict]) -> dict[str, str]:
    """Each record's ``scenario`` (a built-in name or the path it was given as) -> its label: the
    scenario's ``name`` (``scenario_name``; records without one: the ``scenario`` field itself); where
    two scenarios share a name, ``name (file stem)``, or ``name (path)`` where the stems agree too."""
    names: dict[str, str] = {}
    for r in records:
        names.setdefault(r["scenario"], r.get("scenario_name") or r["scenario"])
    labels = dict(names)
    for candidate in (lambda key: f"{names[key]} ({Path(key).stem})", lambda key: f"{names[key]} ({key})"):
        taken = list(labels.values())
        for key, label in labels.items():
            if taken.count(label) > 1:
                labels[key] = candidate(key)
    return labels


def _group(records):
    by: dict[tuple, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        by[(r["scenario"], r["n_drones"], r["sweep"])][r["policy"]].append(r)
    return by


def _fmt(m: float, h: float) -> str:
    if math.isnan(m):
        return "n/a"
    return f"{m:.1f}" if math.isnan(h) else f"{m:.1f} ± {h:.1f}"


def _table(cond: dict[str, list], policies: list[str], columns, notes: list[tuple], label: str) -> list[str]:
    """One markdown table: a row per policy, a cell per column (mean ± CI; the best bold, † where not
    significantly worse than it; a condition fact, CONDITION_FACTS, as its mean alone)."""
    lines = ["| Policy | " + " | ".join(c[1] for c in columns) + " |",
             "|---|" + "---|" * len(columns)]
    cells = {p: [] for p in policies}
    for metric, title, higher in columns:
        means = {p: mean_ci(values(cond[p], metric)) for p in policies if p in cond}
        defined = {p: m for p, (m, _) in means.items() if not math.isnan(m)}
        best = (max if higher else min)(defined, key=defined.get) if defined and higher is not None else None
        for p in policies:
            if p not in means:
                cells[p].append("—")
                continue
            text = _fmt(means[p][0], math.nan) if metric in CONDITION_FACTS else _fmt(*means[p])
            if p == best and len(defined) > 1:
                text = f"**{text}**"
            elif best is not None and p in defined and p != best:
                pv, n = paired_p(cond[best], cond[p], metric)
                if not math.isnan(pv) and pv >= ALPHA:
                    text += " †"
                    notes.append((label, best, p, f"{title} (p = {pv:.2f}, n = {n})"))
            cells[p].append(text)
    for p in policies:
        lines.append(f"| {p} | " + " | ".join(cells[p]) + " |")
    return lines


POOLED = (*TABLE2[:1], *TABLE2[2:], PATROL[0], *SAFETY[:2])


def _pooled(records: list[dict], policies: list[str], notes: list[tuple]) -> list[str]:
    """Per swarm size and sweep setting over two or more scenarios: every episode of every scenario
    in one table (a folder of generated maps read as one set), paired by (scenario, seed)."""
    by: dict[tuple, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for r in records:
        by[(r["n_drones"], r["sweep"])][r["policy"]].append(r)
    out = []
    for (n, sw), cond in by.items():
        k = len({r["scenario"] for recs in cond.values() for r in recs})
        if k < 2:
            continue
        label = f"{k} scenarios pooled, {n} drones" + (f", {sw}" if sw else "")
        counts = ", ".join(f"{p} {len(v)}" for p, v in cond.items())
        out += [f"## {label}", "", f"Episodes per policy: {counts} (each scenario's seeds; paired by scenario "
                "and seed):", ""]
        out += _table(cond, policies, POOLED, notes, label)
        out.append("")
    return out


def _not_significant(notes: list[tuple]) -> list[str]:
    """One line per (condition, best policy, other policy), listing every column where the best is not
    significantly better (two-sided paired t-test, p >= ALPHA), in the order the tables show them."""
    grouped: dict[tuple, list[str]] = defaultdict(list)
    for label, best, other, item in notes:
        grouped[(label, best, other)].append(item)
    return [f"- {label}: {best} is not significantly better than {other} (paired t-tests) on " + "; ".join(items)
            for (label, best, other), items in grouped.items()]


def write_report(path: str | Path, records: list[dict], command: str, total_planned: int,
                 failed: list[dict] = ()) -> str:
    """Write the markdown report; returns its text."""
    policies = list(dict.fromkeys(r["policy"] for r in records))
    seeds = sorted({r["seed"] for r in records})
    out = ["# bordertwin evaluation", "", "```", command, "```", "",
           f"{len(records)} of {total_planned} planned episodes finished; policies: {', '.join(policies)}; "
           f"seeds: {', '.join(map(str, seeds))} (paired: every policy flies the same seeds).", "",
           "Cells are mean ± 95 % confidence half-width over seeds (Student t, n − 1 dof). "
           "**Bold**: best in the column. †: not significantly different from the best "
           f"(two-sided paired t-test over seeds, p ≥ {ALPHA}). n/a: undefined in every episode "
           "(e.g. no intrusion, no drone lost). Coverage bound: the most any policy could cover with this "
           "scenario's drones and swarm size (all airborne at the widest footprint and top speed, never "
           "overlapping); late unseen apart: detection with the intrusions the episode's end cut short (entered "
           "less than the revisit window before it, still inside and unseen) left out; strict detection ceiling: "
           "the most the strict accuracy could read, had every intrusion but those been detected "
           "(docs/metrics.md).", ""]
    notes: list[tuple] = []  # (condition, best, other, 'metric (p, n)'): _not_significant
    by = _group(records)
    names = scenario_labels(records)
    for (sc, n, sw), cond in by.items():
        label = condition_label(names[sc], n, sw)
        counts = {p: len(v) for p, v in cond.items()}
        out += [f"## {label}", "", "Episodes per policy: " + ", ".join(f"{p} {c}" for p, c in counts.items()), "",
                "Table 2 layout:", ""]
        out += _table(cond, policies, TABLE2, notes, label)
        out += ["", "Patrolling:", ""]
        out += _table(cond, policies, PATROL, notes, label)
        out += ["", "Safety and flight (drones lost include hardware failures, counted apart in the last column):", ""]
        out += _table(cond, policies, SAFETY, notes, label)
        if any(values(v, "intrusions").sum() > 0 for v in cond.values()):
            out += ["", "Why intrusions were missed (shares of all intrusions, twin.metrics; with the strict detection "
                    "accuracy they make 100):",
                    ""]
            out += _table(cond, policies, MISSES, notes, label)
        if any(values(v, "tracks_started").sum() > 0 for v in cond.values()):
            out += ["", "Alerts and tracking (an alert is a confirmed track; twin.tracking):", ""]
            out += _table(cond, policies, TRACKING, notes, label)
        if any(values(v, "resilience_coverage_pct").size for v in cond.values()):
            out += ["", "Resilience (window before vs after the largest loss of drones):", ""]
            out += _table(cond, policies, RESILIENCE, notes, label)
        out.append("")
    out += _pooled(records, policies, notes)
    out += ["## Not significant", ""]
    out += _not_significant(notes) or ["- every best-vs-other difference above is significant at p < 0.05"]
    if failed:
        out += ["", "## Failed episodes (not in the numbers above; `--resume` retries them)", ""]
        out += [f"- {r['policy']} on "
                f"{condition_label(names.get(r['scenario'], r['scenario']), r['n_drones'], r['sweep'])}, "
                f"seed {r['seed']}: {r['error']}" for r in failed]
    out += ["", "## Plots", ""]
    out += [f"![{p.stem}](plots/{p.name})" for p in PLOTS]
    text = "\n".join(out) + "\n"
    from bordertwin.evaluation.harness import atomic_write
    atomic_write(Path(path), text)
    return text


PLOTS = tuple(Path(p) for p in ("coverage_over_time.png", "scalability.png", "resilience.png",
                                "detection_vs_altitude.png"))


def write_plots(out_dir: str | Path, records: list[dict]) -> list[Path]:
    """The four PNG plots under ``out_dir/plots``; returns their paths."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from bordertwin.evaluation.grid import CURVE_EVERY_S
    from bordertwin.evaluation.harness import atomic_write

    plots = Path(out_dir) / "plots"
    plots.mkdir(parents=True, exist_ok=True)
    policies = list(dict.fromkeys(r["policy"] for r in records))
    scenarios = list(dict.fromkeys(r["scenario"] for r in records))
    names = scenario_labels(records)
    sizes = sorted({r["n_drones"] for r in records})
    base = [r for r in records if not r["sweep"]] or records
    n_ref = 20 if 20 in sizes else sizes[0]
    written = []

    def save(fig, name):
        buf = Path(plots / name)
        import io
        b = io.BytesIO()
        fig.savefig(b, format="png", dpi=110, bbox_inches="tight")
        plt.close(fig)
        atomic_write(buf, b.getvalue())
        written.append(buf)

    fig, axes = plt.subplots(1, len(scenarios), figsize=(4.2 * len(scenarios), 3.4), squeeze=False, sharey=True)
    for ax, sc in zip(axes[0], scenarios, strict=True):
        for p in policies:
            curves = [r["coverage_curve_pct"] for r in base if r["scenario"] == sc and r["policy"] == p
                      and r["n_drones"] == n_ref and r.get("coverage_curve_pct")]
            if not curves:
                continue
            k = min(len(c) for c in curves)
            y = np.mean([c[:k] for c in curves], axis=0)
            ax.plot((np.arange(k) + 1) * CURVE_EVERY_S, y, label=p)
        ax.set_title(f"{names[sc]} ({n_ref} drones)")
        ax.set_xlabel("time (s)")
    axes[0][0].set_ylabel("corridor covered within tau (%)")
    axes[0][-1].legend(fontsize=8)
    save(fig, "coverage_over_time.png")

    fig, axes = plt.subplots(1, 2, figsize=(9, 3.4))
    for ax, metric, title in ((axes[0], "coverage_pct", "coverage (%)"),
                              (axes[1], "detection_accuracy_pct", "detection accuracy (%)")):
        for p in policies:
            ms, hs = [], []
            for n in sizes:
                m, h = mean_ci(values([r for r in base if r["policy"] == p and r["n_drones"] == n], metric))
                ms.append(m)
                hs.append(0.0 if math.isnan(h) else h)
            ax.errorbar(sizes, ms, yerr=hs, marker="o", capsize=3, label=p)
        if metric == "coverage_pct":
            bound = [mean_ci(values([r for r in base if r["n_drones"] == n], "coverage_bound_pct"))[0] for n in sizes]
            if not all(math.isnan(b) for b in bound):
                ax.plot(sizes, bound, "k--", lw=1, label="physical bound")
                ax.legend(fontsize=8)
        ax.set_xlabel("drones")
        ax.set_ylabel(title)
        ax.set_title(f"{title} vs swarm size (all scenarios)")
    axes[1].legend(fontsize=8)
    save(fig, "scalability.png")

    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    metric = "resilience_coverage_pct"
    loss_sc = [sc for sc in scenarios if values([r for r in base if r["scenario"] == sc], metric).size]
    width = 0.8 / max(len(policies), 1)
    for j, p in enumerate(policies):
        ms, hs = [], []
        for sc in loss_sc:
            m, h = mean_ci(values([r for r in base if r["scenario"] == sc and r["policy"] == p], metric))
            ms.append(m)
            hs.append(0.0 if math.isnan(h) else h)
        ax.bar(np.arange(len(loss_sc)) + j * width, ms, width, yerr=hs, capsize=3, label=p)
    ax.set_xticks(np.arange(len(loss_sc)) + width * (len(policies) - 1) / 2, [names[sc] for sc in loss_sc])
    ax.set_ylabel("coverage after / before loss (%)")
    ax.set_ylim(0, 150)
    ax.set_title("resilience (episodes that lost drones; axis cut at 150 %)")
    ax.axhline(100, color="k", lw=0.5)
    ax.legend(fontsize=8)
    save(fig, "resilience.png")

    fig, ax = plt.subplots(figsize=(6.5, 3.4))
    for p in policies:
        pts = [(r.get("agl_mean_m"), r.get("detection_accuracy_pct")) for r in records if r["policy"] == p]
        pts = np.array([q for q in pts if q[0] is not None and q[1] is not None], dtype=float).reshape(-1, 2)
        if len(pts):
            ax.scatter(pts[:, 0], pts[:, 1], s=12, alpha=0.6, label=p)
    ax.set_xlabel("mean flying AGL (m)")
    ax.set_ylabel("detection accuracy (%)")
    ax.set_title("detection vs altitude (one point per episode)")
    ax.legend(fontsize=8)
    save(fig, "detection_vs_altitude.png")
    return written
