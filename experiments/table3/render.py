"""REPORT.md of Section 5.2 from the results dict (what ``results.json`` holds); no episode runs here.

``res`` keys: ``meta`` (command, wall_s, trials, steps, workers, executor, load, via, cpus, ...),
``table3`` (``cells`` from stats.aggregate_table3, ``claims``, ``claims_alt``), ``table4``
(``cells``, ``claims``), ``table5`` (``cells`` from run.table5, ``note``), ``timing``
(stats.timing) and ``figures`` (paths); every part is optional but ``meta``.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

from experiments.paper_data import METHOD_ORDER, PAPER_TABLE3, PAPER_TABLE3_MARKS, PAPER_TABLE4, PAPER_TABLE5, TRAJ_ORDER
from experiments.table3.grid import T4_HORIZONS, T5_HORIZONS, T5_METHODS, VARIANTS
from experiments.table3.stats import targets

DISCUSSION = """### What reproduces, what does not, and why

**Pose optimisation pays on trajectory B and costs on trajectory A.** On B, the configuration the
robot starts in runs the wrist_flex joint into its limit around steps 300-400 when it never changes
pose (NPO-HU, NPO-NHU; seed 0: distance to the limit 0, orientation part of the tracking term 586
of 684). Every pose-optimising method keeps clear of the limit (the terminal cost's w_theta
term and the larger J* near the limit steer the choice), so on B PO-HU(20), PO-HU(1), pPO-HU and
PO-NHU all beat both NPO methods by a factor of 4-9 at eta = 0.3, as in the paper. On A no joint
limit is reached, and pose optimisation only adds cost.

**Why switching poses costs in eq. (20).** With the paper's kappa = 1 and tau = dt = 0.1 s,
executing a pose change dtheta costs |u_bar|^2_R = |dtheta / tau|^2 = 100 |dtheta|^2 in eq. (20)'s
control term (plus the pose term kappa |dtheta|^2), while the planner's J* charges only
kappa |dtheta|^2 + w_theta exp(...) for it: J* underestimates by about 100 times what a switch costs
in the metric the table reports. The PO methods switch on 40-60 % of the steps (`pose changes`),
and the `u_bar only` column is the price; the tracking term they save on A is small. That is also
why PO-HU(20) is *not* the cheapest PO variant: with more candidates it finds more (small) J*
improvements and switches more often than PO-HU(1) and pPO-HU, each switch paid at 100x. Reading
eq. (20)'s u(t) as the tracking part u*(0) alone (`C_alt`) removes that charge; the claims table
shows which orderings change then (PO-HU < NPO-HU then holds in every cell). Nothing here is tuned toward
the paper: the weights are the paper's.

**Human uncertainty.** In the N experiments HU removes the mean drift D alpha from the reference
increments, which NHU ignores: NPO-HU < NPO-NHU holds in all A_N cells and in B_N at eta = 0.3
(NHU lags the drifting human, tracking error ~11 mm vs ~7.3 mm). In the P experiments the forecast
is the mean path (drift 'mean', alpha = 0 in the planner), so HU and NHU differ only through
Tr(Sigma D'PD) in J*, a constant that does not change the control law u*(k): NPO-HU and NPO-NHU are
then the same controller and give identical episodes (ties, counted as 'does not hold'); with pose
optimisation the constant differs between candidates, so PO-HU and PO-NHU choose differently;
PO-HU < PO-NHU (claims table) by a few percent in P and by ~2x in N at eta = 0.3.

**eta = 0.6** cells have heavy tails (std of the order of the mean): in a few seeds the
stronger disturbance pushes the arm to a limit for every method; the means there rest on a few
episodes, and 20 trials are not enough to order methods reliably.

**Absolute values.** Our costs are far below the paper's (~70-2000 vs ~600-11000): trajectories
A and B are our own (the paper does not give them, DESIGN decision 5) and Sigma_w is read as
per-step standard deviations (DESIGN decision 4); only orderings are comparable.
"""

VARIANT_NOTE = """`darc` is the product's default (`PlannerConfig.variant`, docs/DECISIONS.md decision 9). J*
and Theorem 1 are the paper's; what changes: (1) c(H) prices a pose change at what eq. (20)
charges for executing it, `dtheta' W dtheta` with `W = (R/tau^2 + kappa I)/(1 - (1 - dt/tau)^2)`
(13.9 I at tau = 0.5 s, against kappa |dtheta|^2 = |dtheta|^2 in the paper, whose one-period
execution eq. (20) charges 101 |dtheta|^2); (2) the change is executed over several periods,
dt/tau of what is left per step, capped at half of each joint's velocity limit and refined onto
the current end-effector pose; (3) the previous step's theta_bar* stays a candidate; (4) a
per-joint limit barrier in c(H) (weight 0.3, from 0.3 rad of a limit); (5) the chosen
candidate's inputs come from a QP over the velocity and joint-position limits whenever the
closed form would break one; (6) a heading term in c(H), `0.2 wrap(phi_bar - psi)^2`, psi the
direction of the nominal path over the horizon: the reference's horizontal motion from r~(1) to
r~(H), less the mean drift a forecast window holds (what a pose change is worth is set mostly
after the horizon, by where it leaves the base's heading, which J* does not see).
The plant, eq. (20) and its weights (R = I9, kappa = 1) are the same for both variants.
"""

VARIANT_MISSES = """**Where the targets are missed, and why** (docs/DECISIONS.md §9 has the measurements).
What a pose change is worth is set mostly after the horizon, by where it leaves the base's
heading (replayed choices: +0.08 each on B, about nothing on A, against J* gains 20-50x
smaller), and J* over H steps, with B held, does not see it. The heading term of c(H) (item 6)
prices the heading against the nominal path's direction over the horizon: the nominal window's
motion, or the forecast's with the human's mean drift taken out (about -33 degrees off the walk
on A). Why the arm wants the base turned right of the walk on A is not worked out: a fixed
world heading does as well on A_N, unless it points left of the walk. With it, PO-HU(20) is
not above NPO-HU in any cell, and significantly below in all but A_N, Q 1500, eta 0.6 (p 0.08).
In the four A_P cells PO-NHU is a little lower still (by 0.02-0.44), so PO-HU(20) is the
lowest of the six in 12 of 16: there the forecast holds the drift, and PO-HU and PO-NHU differ
only in the noise term of J*. The heading weight (0.2) is a trade between the plants: the
kinematic A_N cells gain more at 0.3, the physics plant's A_N loses there (its wheels lag).
Scenario version 2 (docs/DECISIONS.md §10) keeps every seed 0-99 within reach, and the spread
targets are met in every cell.
"""

TABLE4_NOTE = """Our tracking error hardly depends on H. It is set by the human's one-step random move w(k):
e(k+1) contains w(k), which no controller can anticipate, and E|w| for the per-step standard
deviations eta (0.011, 0.02, 0.013) m at eta = 0.3 is about 7.2 mm (Monte Carlo), close to the 7.3-8.1 mm measured for every H (the P cells a little higher: forecast error).
The paper's growth with H (which it attributes to executing the whole planned sequence, although
it executes only the first input) does not appear in a receding-horizon loop.
"""

TABLE5_NOTE = ("Ours: one process on this machine, {repeats} plans per entry; "
               "`evaluate` = Planner.evaluate (FK + Jacobians + B + Riccati + J* + argmin for the "
               "whole set, compiled kernel) / candidates; `plan` = the whole Planner.plan "
               "(CVAE candidates + refinement + evaluate + control) / candidates. PO methods evaluate 21 "
               "candidates (20 + the current pose), NPO-HU 1. Paper: AMD 5975WX, candidates "
               "evaluated in parallel, in seconds.")


def render(res: dict, out: Path | None = None) -> str:
    """The whole REPORT.md; ``out`` is where a ``generator-cvae-raw`` supplement run may sit."""
    L = _header(res["meta"])
    if "table3" in res:
        L += _table3(res["table3"]["cells"]) + _terms(res["table3"]["cells"]) + _claims(res["table3"])
        L.append(DISCUSSION)
    for key in sorted(k for k in res if k.startswith("table3_")):
        L += _variant(res, key)
    L += _variant_supplements(res, out)
    if "table4" in res:
        L += _table4(res["table4"])
    if "table5" in res:
        L += _table5(res["table5"])
    if "timing" in res:
        L += _timing(res["timing"], res["meta"])
    L += _supplement(res, out)
    L += _physics(out)
    L.append("## Figures\n")
    for f in res.get("figures", []):
        L.append(f"- `{Path(f).name}`")
    L.append("")
    return "\n".join(L)


# ---------------------------------------------------------------------------- formatting
def _fmt(st: dict, nd: int = 2) -> str:
    return f"{st['mean']:.{nd}f} ± {st['std']:.{nd}f}"


def _p_mark(v: dict | None) -> str:
    """' **' for p < 0.01, ' *' for p < 0.05, '' otherwise or without a finite p."""
    if not v or not math.isfinite(v.get("p", float("nan"))):
        return ""
    return " **" if v["p"] < 0.01 else (" *" if v["p"] < 0.05 else "")


def _cells_short(keys: list[str], n: int) -> str:
    """'all', 'none', or the holding cells grouped by trajectory ('A_N: 4; B_P (1500/0.3)')."""
    if len(keys) == n:
        return "all"
    if not keys:
        return "none"
    by: dict[str, list[str]] = {}
    for k in keys:
        tr, q, eta = k.split("|")
        by.setdefault(tr, []).append(f"{q}/{eta}")
    return "; ".join(f"{tr}: {len(v)}" if len(v) == 4 else f"{tr} ({', '.join(v)})" for tr, v in sorted(by.items()))


def _alt_cells(a: dict | None) -> str:
    return f"{a['cells_holding']} / {a['cells']}" if a else "n/a (no term split via services)"


# ---------------------------------------------------------------------------- sections
def _header(meta: dict) -> list[str]:
    return [
        "# DARC Section 5.2 reproduction (Tables 3-5, Figures 5-6)\n",
        f"Command: `{meta['command']}`  \n" + _wall_line(meta) + "  \n" + _runs_lines(meta.get("runs") or [])
        + f"**Trials per cell: {meta['trials']}** (the paper: 100), steps per episode: {meta['steps']} (paper: 500). "
        f"Seeds 0..{meta['trials'] - 1}, the same in every method (paired).\n",
        "Settings: R = I9, kappa = w_theta = 1, |Theta| = 20 (+ the current pose, `include_current`), "
        "CVAE candidates refined onto the exact pose (`generator=cvae`), P = LSTM forecast, H = 4, drift "
        "'mean'; N = known nominal path, H = 8, drift 'add'. Sigma_w per DESIGN decision 4 (per-step std). "
        "C_total is eq. (20) as the simulator accounts it: u(t) is the command the plant applied "
        "(u*(0) + u_bar, clipped to the velocity limits), theta(t) the configuration the plan started from.\n",
    ]


def _wall_line(meta: dict) -> str:
    """'Wall time: ... s, N worker process(es) (executor), via ...; machine: ... CPUs, load ...'."""
    ex = meta.get("executor") or f"dispatch {meta.get('dispatch', 'local')}"  # results.json before Dask
    ld = meta.get("load")
    load = (f", load average (1 min) {ld['before']:.2f} before, {ld['max']:.2f} at most during "
            f"({ld['samples']} samples), {ld['after']:.2f} after" if ld else "")
    return (f"Wall time of this command: {meta['wall_s']:.0f} s ({meta['wall_s'] / 60:.1f} min), {meta['workers']} worker process(es) "
            f"({ex}), via `{meta['via']}`; machine: {meta['cpus']} CPUs (shared{load}).")


def _runs_lines(runs: list[dict]) -> str:
    """One line per run that computed the cached episodes (``<out>/cache/runs.jsonl``)."""
    out = []
    for k, r in enumerate(runs, 1):
        ld = r.get("load")
        load = f"; load average {ld['before']:.1f} before, {ld['max']:.1f} at most, {ld['after']:.1f} after" if ld else ""
        out.append(f"Episodes computed by run {k}: {r['started_utc']} to {r['finished_utc'][11:]} UTC, "
                   f"{r['wall_s'] / 60:.1f} min, {r['episodes_run']} of {r['episodes_to_run']} episodes "
                   f"({'complete' if r['complete'] else 'stopped'}), {r['workers']} worker process(es) "
                   f"({r['executor']}){load}.  \n")
    return "".join(out)


def _table3(t3: dict) -> list[str]:
    L = ["## Table 3: C_total, ours vs the paper (mean ± std over trials)\n",
         "Each cell: **ours** / paper. Marks on ours: paired t-test against PO-HU(20) over the same seeds, "
         "`*` p < 0.05, `**` p < 0.01 (with few trials the test has little power). Paper's "
         "markers (†/‡/§ 'larger difference') shown as ◆.\n",
         "| traj | Q | eta | " + " | ".join(METHOD_ORDER) + " |",
         "|---" * (3 + len(METHOD_ORDER)) + "|"]
    for key, row in t3.items():
        tr, q, eta = key.split("|")
        pap = PAPER_TABLE3.get((tr, float(q), float(eta)), {})
        marks = PAPER_TABLE3_MARKS.get((tr, float(q), float(eta)), ())
        cells = []
        for m in METHOD_ORDER:
            if m not in row:
                cells.append("-")
                continue
            pm = pap.get(m)
            ps = f"{pm[0]:.1f} ± {pm[1]:.1f}{' ◆' if m in marks else ''}" if pm else "-"
            cells.append(f"**{_fmt(row[m]['total_cost'], 1)}**{_p_mark(row[m].get('vs_PO-HU'))} / {ps}")
        L.append(f"| {tr} | {q} I6 | {eta} | " + " | ".join(cells) + " |")
    L.append("")
    return L


def _terms(t3: dict) -> list[str]:
    L = ["### The three terms of eq. (20) per method (mean over trials)\n",
         "`tracking` = sum e'Qe, `control` = sum u'Ru with u as applied (u*(0) + u_bar), `pose` = sum "
         "kappa |theta_bar* - theta|^2; `u*(0) only` = sum |u*(0)|^2_R (the tracking part of the command), "
         "`u_bar only` = sum |u_bar|^2_R; `C_alt` = tracking + u*(0) only + pose: eq. (20) read with "
         "u(t) = u*(0) (the paper does not say which u it charges). Pose changes = steps whose chosen "
         "candidate differs from the current pose.\n",
         "| traj | Q | eta | method | C_total | tracking | control | pose | u*(0) only | u_bar only | C_alt | pose changes | tracking error (mm) |",
         "|---" * 13 + "|"]
    for key, row in t3.items():
        tr, q, eta = key.split("|")
        for m in METHOD_ORDER:
            if m not in row or "tracking" not in row[m]:
                continue
            s = row[m]
            L.append(f"| {tr} | {q} | {eta} | {m} | {s['total_cost']['mean']:.1f} | {s['tracking']['mean']:.1f} | "
                     f"{s['control']['mean']:.1f} | {s['pose']['mean']:.2f} | {s['control_tracking_only']['mean']:.1f} | "
                     f"{s['control_pose_only']['mean']:.1f} | {s['total_alt']['mean']:.1f}{_p_mark(s.get('vs_PO-HU_alt'))} | "
                     f"{s['pose_changes']['mean']:.1f} | {s['tracking_error']['mean'] * 1e3:.2f} |")
    L.append("")
    return L


def _claims(t3res: dict) -> list[str]:
    L = ["## Claims of Section 5.2\n",
         "C_total as accounted (u applied) and, in the last column, C_alt (u = u*(0)).\n",
         "| claim | paper | ours: cells where it holds | reproduces? | with C_alt | where it holds (ours) |",
         "|---|---|---|---|---|---|"]
    alt = {c["claim"]: c for c in t3res["claims_alt"]}
    for c in t3res["claims"]:
        L.append(f"| {c['claim']} | {c['paper']} | {c['cells_holding']} / {c['cells']} | "
                 f"{'yes' if c['reproduces'] else 'no'} | {_alt_cells(alt.get(c['claim']))} | "
                 f"{_cells_short(c['holds_in'], c['cells'])} |")
    L.append("")
    return L


def _variant(res: dict, key: str) -> list[str]:
    """The section of another planner variant: C_total beside the paper variant's, its terms,
    its claims and issue 14's targets for both."""
    v = res[key]
    name, cells = v["variant"], v["cells"]
    paper = res.get("table3", {}).get("cells", {})
    L = [f"## The `{name}` variant beside the paper's\n", VARIANT_NOTE,
         f"### Table 3 grid: C_total, **{name}** / paper (mean ± std over trials)\n",
         f"Marks on {name}: paired t-test against its own PO-HU(20), `*` p < 0.05, `**` p < 0.01.\n",
         "| traj | Q | eta | " + " | ".join(METHOD_ORDER) + " |", "|---" * (3 + len(METHOD_ORDER)) + "|"]
    for k, row in cells.items():
        tr, q, eta = k.split("|")
        out = []
        for m in METHOD_ORDER:
            if m not in row:
                out.append("-")
                continue
            pm = paper.get(k, {}).get(m)
            ps = _fmt(pm["total_cost"], 1) if pm else "-"
            out.append(f"**{_fmt(row[m]['total_cost'], 1)}**{_p_mark(row[m].get('vs_PO-HU'))} / {ps}")
        L.append(f"| {tr} | {q} I6 | {eta} | " + " | ".join(out) + " |")
    L += ["", f"### Per method ({name}): eq. (20) terms, pose transitions, tails\n",
          "`transitions` = pose transitions started (runs of steps heading for a theta_bar* other than theta0), "
          "`moving` = steps with u_bar != 0, `worst / median` = the cell's worst episode over its median.\n",
          "| cell | method | C_total | tracking | control | pose | transitions | moving | saturated | worst / median (seed) |",
          "|---" * 10 + "|"]
    for k, row in cells.items():
        for m in METHOD_ORDER:
            if m in row and "tracking" in row[m]:
                s = row[m]
                tl = s.get("total_cost_tail", {})
                ratio = f"{tl['max'] / tl['median']:.2f} (seed {tl['worst_seed']})" if tl else "-"
                tr = s.get("pose_switches", {}).get("mean", float("nan"))
                L.append(f"| {_label(k)} | {m} | {s['total_cost']['mean']:.1f} | {s['tracking']['mean']:.1f} | "
                         f"{s['control']['mean']:.1f} | {s['pose']['mean']:.2f} | {tr:.1f} | "
                         f"{s['pose_changes']['mean']:.1f} | {s['saturated']['mean']:.1f} | {ratio} |")
    L += ["", f"### Claims of Section 5.2 ({name})\n", "| claim | paper | cells where it holds | where |", "|---|---|---|---|"]
    for c in v["claims"]:
        L.append(f"| {c['claim']} | {c['paper']} | {c['cells_holding']} / {c['cells']} | {_cells_short(c['holds_in'], c['cells'])} |")
    L += ["", "### Issue 14's targets, both variants\n",
          "| target | goal | " + f"{name} | paper |", "|---|---|---|---|"]
    pres = res.get("table3", {})
    ptg = {t["target"]: t for t in pres.get("targets", targets(pres["cells"]) if "cells" in pres else [])}
    for t in v["targets"]:
        pt = ptg.get(t["target"])
        mark = "met" if t["met"] else "missed"
        pcell = f"{pt['cells_holding']} / {pt['cells']}" if pt and pt["cells"] else "n/a (no per-episode tails kept)" if pt else "-"
        L.append(f"| {t['target']} | {t['goal']} of {t['cells']} | {t['cells_holding']} / {t['cells']} ({mark}) | {pcell} |")
    L += ["", _target_misses(v["targets"], cells), ""]
    L += _targets_per_cell(name, v["targets"], pres.get("targets") if pres.get("cells") else None)
    L += ["", VARIANT_MISSES]
    return L


def _targets_per_cell(name: str, tg: list[dict], ptg: list[dict] | None) -> list[str]:
    """Issue 14's per-cell figures, ``name`` / paper: NPO-HU - PO-HU (paired p), PO-HU lowest of
    six, the largest std / mean and worst / median of the cell's methods."""
    def col(t: list[dict] | None, k: str) -> list[str]:
        if not t:
            return ["-"] * 4
        by = {x["target"].split(" (")[0]: x for x in t}
        pair = by["PO-HU(20) <= NPO-HU"]["worst"].get(k)
        low = by["PO-HU(20) lowest mean C_total of the six"]
        spread = by["no method's std above 50 % of its mean"]["worst"].get(k)
        tail = by["every method's worst episode <= 3x its median"]["worst"].get(k)
        return [f"{pair['mean_NPO_minus_PO']:+.2f} (p {pair['p']:.2g})" if pair else "-",
                ("yes" if k in low["holds_in"] else "no") if low["cells"] else "-",
                f"{spread:.2f}" if spread is not None else "-", f"{tail:.2f}" if tail is not None else "-"]

    L = [f"#### Issue 14's figures per cell: **{name}** / paper\n",
         "`NPO - PO` = mean paired difference NPO-HU minus PO-HU(20) (>= 0, or p >= 0.05, meets the first "
         "target); `std / mean` and `worst / median`: the largest over the cell's methods (goals <= 0.5, <= 3).\n",
         "| cell | NPO - PO (p) | PO-HU lowest of six | std / mean | worst / median |", "|---|---|---|---|---|"]
    for k in _cells_of(tg):
        a, b = col(tg, k), col(ptg, k)
        L.append(f"| {_label(k)} | " + " | ".join(f"**{x}** / {y}" for x, y in zip(a, b)) + " |")
    return L


def _label(k: str) -> str:
    """A cell key 'A_N|1500|0.3' as a table cell can hold it: 'A_N, Q 1500, eta 0.3'."""
    tr, q, eta = k.split("|")
    return f"{tr}, Q {q}, eta {eta}"


def _cells_of(tg: list[dict]) -> list[str]:
    """The cells a target list covers (those of the spread target: every cell)."""
    spread = next(t for t in tg if t["target"].startswith("no method's std"))
    return list(spread["worst"])


def _variant_supplements(res: dict, out: Path | None) -> list[str]:
    """The section of a variant run on its own into ``<out>/variant-<name>/`` (``--variants <name>
    --out <out>/variant-<name>``), beside this report's paper variant."""
    L = []
    for name in VARIANTS:
        key = f"table3_{name}"
        f = out / f"variant-{name}" / "results.json" if out else None
        if key in res or not f or not f.exists():
            continue
        sup = json.loads(f.read_text())
        if key not in sup:
            continue
        m = sup["meta"]
        L.append(f"<!-- {name} variant from variant-{name}/results.json -->")
        sec = _variant({"table3": res.get("table3", {}), key: sup[key]}, key)
        sec.insert(1, f"From `{m['command']}` ({m['trials']} trials per cell, seeds 0..{m['trials'] - 1}, "
                      f"{m['steps']} steps, {m['wall_s'] / 60:.0f} min on {m['workers']} workers; full report in "
                      f"`variant-{name}/REPORT.md`). The paper variant's figures beside it are this report's "
                      f"({res['meta']['trials']} trials, seeds 0..{res['meta']['trials'] - 1}): means over different "
                      "numbers of seeds, so compare orderings; the paired tests and targets use each variant's own "
                      "seeds.\n")
        L += sec
    return L


def _target_misses(tg: list[dict], cells: dict) -> str:
    """Where each target is missed, with the figure it bounds."""
    out = []
    for t in tg:
        miss = sorted(set(t["worst"]) - set(t["holds_in"])) if t["worst"] else []
        if not miss:
            continue
        vals = []
        for k in miss:
            w = t["worst"][k]
            vals.append(f"{k}: p = {w['p']:.3g}, NPO - PO = {w['mean_NPO_minus_PO']:.2f}" if isinstance(w, dict)
                        else f"{k}: {w:.2f}")
        out.append(f"- **{t['target']}** missed in {'; '.join(vals)}")
    return "\n".join(out) if out else "Every target with a per-cell figure holds in every cell."


def _table4(t4res: dict) -> list[str]:
    L = ["## Table 4: PO-HU mean tracking error vs H (Q = 1500 I6, eta = 0.3)\n",
         "Ours: mean over steps of |p_ee - p_human| (m), then mean ± std over trials. The paper gives no "
         "unit; its values look like metres. With the LSTM (P), H = 6, 8 exceed the 6-pose forecast: the "
         "planner holds the last forecast pose (run_episode's window).\n",
         "| traj | " + " | ".join(f"H = {h}" for h in T4_HORIZONS) + " |",
         "|---" * (1 + len(T4_HORIZONS)) + "|"]
    for tr in TRAJ_ORDER:
        d = t4res["cells"].get(tr)
        if not d:
            continue
        cells = []
        for h in T4_HORIZONS:
            st, p = d.get(str(h)), PAPER_TABLE4[tr][h]
            cells.append(f"**{st['mean']:.4f} ± {st['std']:.4f}** / {p[0]:.3f} ± {p[1]:.3f}" if st else "-")
        L.append(f"| {tr} | " + " | ".join(cells) + " |")
    L += ["", TABLE4_NOTE]
    for c in t4res["claims"]:
        L.append(f"- {c['traj']}: H = 1 lowest: {'yes' if c['H1_lowest'] else 'no'}; non-decreasing in H: "
                 f"{'yes' if c['increasing_with_H'] else 'no'}")
    L.append("")
    return L


def _table5(t5res: dict) -> list[str]:
    L = ["## Table 5: time per candidate vs H (seconds)\n", t5res["note"] + "\n",
         "| H | " + " | ".join(f"{m} evaluate / plan (paper)" for m in T5_METHODS) + " |",
         "|---" * (1 + len(T5_METHODS)) + "|"]
    for H in T5_HORIZONS:
        d = t5res["cells"].get(str(H))
        if not d:
            continue
        cells = []
        for m in T5_METHODS:
            e, t = d[m]["evaluate_per_candidate_s"], d[m]["plan_per_candidate_s"]
            p = PAPER_TABLE5[H][m]
            cells.append(f"{e['mean']:.2e} ± {e['std']:.1e} / {t['mean']:.2e} ({p[0]:.4f} ± {p[1]:.5f})")
        L.append(f"| {H} | " + " | ".join(cells) + " |")
    L.append("")
    return L


def _timing(tm: dict, meta: dict) -> list[str]:
    L = ["## Time per episode and the projected full grid\n",
         f"Measured wall time per episode of {meta['steps']} steps (mean over this run's episodes, "
         f"{meta['workers']} worker process(es) sharing the machine):\n",
         "| method | P (LSTM, H = 4) s | N (nominal, H = 8) s |", "|---|---|---|"]
    for m in METHOD_ORDER:
        d = tm["per_episode_s"].get(m, {})
        L.append(f"| {m} | {d.get('P', float('nan')):.3f} | {d.get('N', float('nan')):.3f} |")
    L.append("")
    L.append(f"Projected Table 3 in full (6 methods x 16 cells x 100 trials x 500 steps = 9600 episodes): "
             f"**{tm['projected_full_table3_s'] / 60:.1f} min** of compute at 1 process, "
             f"**{tm['projected_full_table3_s'] / 60 / max(1, tm['workers_for_projection']):.1f} min** with "
             f"{tm['workers_for_projection']} worker processes (ideal scaling; this run's measured throughput "
             f"was {tm['episodes_per_s']:.2f} episodes/s over the {tm.get('grid_episodes_run', tm['episodes_run'])} "
             f"episodes of the grid run, both variants and Table 4 included). Table 4 adds "
             f"{tm['projected_full_table4_extra_episodes']} episodes (H = 1, 6 and H = 8 for P / 4 for N). "
             "NPO-NHU's P time is NPO-HU's: there the two are one controller, and a bundle runs it once "
             "(experiments.episodes.twin_spec); the throughput counts those copies as episodes.\n")
    return L


def _physics(out: Path | None) -> list[str]:
    """The physics plant's Tables 3 and 4 when ``<out>/physics`` holds a ``darc experiment
    physics`` run: its own report (experiments/physics.py), one heading level down."""
    f = out / "physics" / "results.json" if out else None
    if not f or not f.exists():
        return []
    from experiments import physics

    res = json.loads(f.read_text())
    if not res.get("variants"):
        return []
    body = physics.render(res["variants"], res.get("runs", {})).splitlines()[1:]
    return ["## On the physics plant\n", "From `physics/results.json` (`darc experiment physics --variant darc` and "
            "`--variant paper`; full report in `physics/REPORT.md`).", *("#" + x if x.startswith("## ") else x for x in body)]


def _supplement(res: dict, out: Path | None) -> list[str]:
    """Generator comparison (raw CVAE vs refined) when ``<out>/generator-cvae-raw`` holds a run."""
    f = out / "generator-cvae-raw" / "results.json" if out else None
    if not f or not f.exists() or "table3" not in res:
        return []
    sup = json.loads(f.read_text())
    L = ["## Candidate generator: raw CVAE vs refined CVAE\n",
         f"`{sup['meta']['command']}` ({sup['meta']['trials']} trials, {sup['meta']['steps']} steps; full report in "
         "`generator-cvae-raw/REPORT.md`). Raw CVAE candidates keep the paper's filter only and miss the current "
         "end-effector pose by millimetres, so their J* carries that pose error.\n",
         "| cell | method | C_total refined (pose changes) | C_total raw (pose changes) |", "|---|---|---|---|"]
    for key, row in sup["table3"]["cells"].items():
        main_row = res["table3"]["cells"].get(key, {})
        for m in METHOD_ORDER:
            if m in row and m in main_row:
                a, b = main_row[m], row[m]
                L.append(f"| {_label(key)} | {m} | {a['total_cost']['mean']:.1f} ({a['pose_changes']['mean']:.1f}) | "
                         f"{b['total_cost']['mean']:.1f} ({b['pose_changes']['mean']:.1f}) |")
    L.append("\nWith the raw CVAE on A the current pose always wins (0 pose changes), so every PO method equals "
             "its NPO counterpart; on B its few switches (away from the wrist limit) bring PO-HU below NPO-HU, and the refined "
             "candidates (exact pose) do better still.\n")
    return L
