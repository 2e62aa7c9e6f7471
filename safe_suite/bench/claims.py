"""The paper's five experimental claims, checked on a bench folder's summaries.

``safe-suite report DIR --claims`` prints, per env, what the numbers say about each claim of
Section 5 and Appendix A of the CRPO paper, from the same summaries as the table (final = mean of
the last 10 iterations; mean ± std over seeds):

(a) CRPO's return is at least PDO's at feasibility (all seeds, and the seeds that end feasible);
(b) CRPO's constraints track their limits closely (PDO over- or under-enforces them);
(c) CRPO becomes feasible sooner than PDO;
(d) CRPO is insensitive to its tolerance eta;
(e) PDO is sensitive to its dual step size.

Each line gives the numbers and a verdict computed by a fixed rule, stated in the line, so a
reader can disagree with the rule and still use the numbers. Only the runs the report counts
(finished and intact, see ``report``) enter. A claim whose variants are missing from the folder is
skipped. The variants read are ``crpo`` and ``pdo`` (the algorithms' defaults)
and, for (d) and (e), ``crpo-eta=<v>`` and ``pdo-dual_lr=<v>`` with the default run as one point.
Where the folder also holds the baselines (``cpo``, ``trpo-pid``, ``ppo-lag``), the rules of (a)-(c)
are applied again with each of them in PDO's place, for ``crpo`` and for
``crpo-rectification=projected``.
"""

from __future__ import annotations

import math
import os
import re
import statistics
from typing import Optional, Sequence

from safe_suite.bench.data import RunData, load_bench
from safe_suite.bench.summaries import GroupSummary, Statistic, summarize

SWEEPS = {"d": ("crpo", "eta"), "e": ("pdo", "dual_lr")}
CRPO_VARIANTS = {"crpo": "CRPO", "crpo-rectification=projected": "CRPO projected"}
"""The CRPO variants that the baselines are set beside, with their names in the lines."""
BASELINES = {"cpo": "CPO", "trpo-pid": "TRPO-PID", "ppo-lag": "PPO-Lag"}
"""The baselines that take PDO's place in (a)-(c), with their names in the lines."""


def _difference(a: Statistic, a_seeds: int, b: Statistic, b_seeds: int) -> tuple[float, float]:
    """a.mean - b.mean and its standard error (independent seeds; population stds as stored)."""
    error = math.sqrt(a.std**2 / max(a_seeds - 1, 1) + b.std**2 / max(b_seeds - 1, 1))
    return a.mean - b.mean, error


def limit_ratios(group: GroupSummary) -> dict[str, float]:
    """Final J_i / d_i per cost (mean over seeds); NaN where a limit is 0."""
    return {name: (stat.mean / group.cost_limits[name] if group.cost_limits[name] else float("nan"))
            for name, stat in group.final_costs.items()}


def tracking_error(group: GroupSummary) -> float:
    """Mean over seeds and costs of |J_i / d_i - 1|: 0 when every final cost sits on its limit."""
    errors = [abs(seed["final_costs"][name] / limit - 1.0)
              for seed in group.per_seed for name, limit in group.cost_limits.items() if limit]
    return statistics.fmean(errors) if errors else float("nan")


def _feasible_return(group: GroupSummary) -> str:
    """Mean final return of the seeds that end feasible, with their count."""
    returns = [seed["final_return"] for seed in group.per_seed if seed["feasible"]]
    if not returns:
        return f"none feasible (0/{group.seeds})"
    return f"{statistics.fmean(returns):.1f} ({len(returns)}/{group.seeds} seeds)"


def _ratios_text(group: GroupSummary) -> str:
    return ", ".join(f"{name} {ratio:.2f}" for name, ratio in limit_ratios(group).items())


def sweep_groups(groups: Sequence[GroupSummary], algo: str, key: str,
                 default: Optional[float]) -> list[tuple[float, GroupSummary]]:
    """(value, group) of every ``<algo>-<key>=<v>`` variant, plus the default variant at ``default``."""
    points: dict[float, GroupSummary] = {}
    pattern = re.compile(rf"^{re.escape(algo)}-{re.escape(key)}=([^-].*)$")
    for group in groups:
        match = pattern.match(group.variant)
        if match:
            try:
                points[float(match.group(1))] = group
            except ValueError:
                continue
        elif group.variant == algo and default is not None:
            points.setdefault(float(default), group)
    return sorted(points.items(), key=lambda item: -item[0])


def sweep_spread(points: Sequence[tuple[float, GroupSummary]]) -> dict[str, float]:
    """How far the final means move across a sweep, against the seed-to-seed spread.

    ``return_range`` = max - min of the return means; ``seed_std`` = the mean over the points of
    the return std over seeds; ``ratio`` = return_range / seed_std; ``feasible_min`` and
    ``feasible_max`` = the extreme feasible fractions.
    """
    means = [g.final_return.mean for _, g in points]
    seed_std = statistics.fmean(g.final_return.std for _, g in points)
    spread = max(means) - min(means)
    return {"return_range": spread, "seed_std": seed_std,
            "ratio": spread / seed_std if seed_std > 0 else float("inf"),
            "feasible_min": min(g.feasible_fraction for _, g in points),
            "feasible_max": max(g.feasible_fraction for _, g in points)}


def _steps_text(group: GroupSummary) -> str:
    if group.seeds_kept_feasible == 0:
        return f"never (0/{group.seeds})"
    return f"{group.steps_to_feasible.mean:,.0f} steps ({group.seeds_kept_feasible}/{group.seeds} seeds)"


def _return_verdict(a: GroupSummary, b: GroupSummary) -> tuple[float, float, str]:
    """Claim (a)'s rule on final returns: a - b, its standard error, and the verdict."""
    diff, error = _difference(a.final_return, a.seeds, b.final_return, b.seeds)
    if diff > error:
        return diff, error, "holds"
    return diff, error, "a tie within noise" if diff >= -error else "does not hold"


TRACKING_DIGITS = 2
"""Decimals of the printed mean |J/d - 1|; claim (b) compares the errors at this precision."""


def _tracking_verdict(a: GroupSummary, b: GroupSummary) -> str:
    """Claim (b)'s rule: a's mean |J/d - 1| is the smaller as printed; equal as printed is a tie, which does not hold."""
    a_error, b_error = round(tracking_error(a), TRACKING_DIGITS), round(tracking_error(b), TRACKING_DIGITS)
    if a_error == b_error:
        return "a tie"
    return "holds" if a_error < b_error else "does not hold"


def _feasible_verdict(a: GroupSummary, b: GroupSummary) -> str:
    """Claim (c)'s rule: more seeds feasible and kept so; as many: sooner by more than 1 s.e."""
    a_share, b_share = a.seeds_kept_feasible / a.seeds, b.seeds_kept_feasible / b.seeds
    if a_share != b_share or a_share == 0:
        return "holds" if a_share > b_share else "does not hold"
    diff, error = _difference(a.steps_to_feasible, a.seeds_kept_feasible, b.steps_to_feasible, b.seeds_kept_feasible)
    return "holds" if diff < -error else ("a tie within noise" if diff <= error else "does not hold")


def _beside_line(crpo_name: str, crpo: GroupSummary, name: str, other: GroupSummary) -> str:
    """Claims (a)-(c) with a baseline in PDO's place, on one line."""
    diff, error, verdict = _return_verdict(crpo, other)
    return (f"  {crpo_name} vs {name}: (a) return {crpo.final_return.mean:.1f} vs {other.final_return.mean:.1f}, "
            f"{diff:+.1f} ± {error:.1f} -> {verdict}; feasible seeds {_feasible_return(crpo)} vs "
            f"{_feasible_return(other)}; (b) |J/d - 1| {tracking_error(crpo):.2f} vs {tracking_error(other):.2f} "
            f"-> {_tracking_verdict(crpo, other)}; (c) {_steps_text(crpo)} vs {_steps_text(other)} "
            f"-> {_feasible_verdict(crpo, other)}")


def check_claims(groups: Sequence[GroupSummary], defaults: dict[str, dict[str, float]]) -> str:
    """The claims' lines for every env of ``groups``; ``defaults[env][key]`` is the default run's
    value of a swept key (eta, dual_lr), read from its config. After (a)-(c) against PDO, the same
    three rules put each baseline of the folder (``BASELINES``) in PDO's place, for CRPO and for its
    projected variant (``crpo-rectification=projected``) where the folder has them."""
    lines = []
    for env_id in dict.fromkeys(g.env_id for g in groups):
        by_variant = {g.variant: g for g in groups if g.env_id == env_id}
        crpo, pdo = by_variant.get("crpo"), by_variant.get("pdo")
        lines.append(f"{env_id}:")
        if crpo and pdo:
            diff, error, verdict = _return_verdict(crpo, pdo)
            lines.append(
                f"  (a) return: CRPO {crpo.final_return.format()} (feasible {crpo.feasible_fraction:.0%}) vs PDO "
                f"{pdo.final_return.format()} (feasible {pdo.feasible_fraction:.0%}); CRPO - PDO = {diff:+.1f} ± "
                f"{error:.1f} (s.e.) -> {verdict} (rule: holds above +1 s.e., fails below -1 s.e.); "
                f"feasible seeds only: CRPO {_feasible_return(crpo)} vs PDO {_feasible_return(pdo)}")
            lines.append(
                f"  (b) tracking: final J/d CRPO {_ratios_text(crpo)} vs PDO {_ratios_text(pdo)}; mean |J/d - 1| "
                f"CRPO {tracking_error(crpo):.2f} vs PDO {tracking_error(pdo):.2f} -> {_tracking_verdict(crpo, pdo)} "
                f"(rule: CRPO's is the smaller at the printed precision; equal is a tie)")
            lines.append(
                f"  (c) feasible and kept from: CRPO {_steps_text(crpo)} vs PDO {_steps_text(pdo)} -> "
                f"{_feasible_verdict(crpo, pdo)} (rule: more seeds get there; as many: sooner by more than 1 s.e.)")
        pairs = [(crpo_name, by_variant[crpo_variant], name, by_variant[variant])
                 for crpo_variant, crpo_name in CRPO_VARIANTS.items() if crpo_variant in by_variant
                 for variant, name in BASELINES.items() if variant in by_variant]
        if pairs:
            lines.append("  the same rules with a baseline in PDO's place (a: return; b: tracking; c: feasible sooner):")
            lines.extend(_beside_line(*pair) for pair in pairs)
        for claim, (algo, key) in SWEEPS.items():
            points = sweep_groups([g for g in groups if g.env_id == env_id], algo, key,
                                  defaults.get(env_id, {}).get(key))
            if len(points) < 2:
                continue
            spread = sweep_spread(points)
            returns = ", ".join(f"{value:g}: {g.final_return.mean:.1f}" for value, g in points)
            feasible = ", ".join(f"{g.feasible_fraction:.0%}" for _, g in points)
            sensitive = spread["ratio"] > 2.0 or spread["feasible_max"] - spread["feasible_min"] >= 0.5
            if claim == "d":
                verdict = "does not hold" if sensitive else "holds"
                what = "CRPO over eta"
            else:
                verdict = "holds" if sensitive else "does not hold"
                what = "PDO over dual_lr"
            lines.append(
                f"  ({claim}) {what}: return {returns}; feasible {feasible}; range of means "
                f"{spread['return_range']:.1f} = {spread['ratio']:.1f} x the seed std {spread['seed_std']:.1f} "
                f"-> {verdict} (rule: sensitive when the range exceeds 2 seed stds or the feasible "
                f"fraction moves by 50 points or more)")
    return "\n".join(lines)


def claims_for_runs(runs: Sequence[RunData]) -> str:
    """:func:`check_claims` on counted runs (the default runs' eta and dual_lr read from their configs)."""
    defaults: dict[str, dict[str, float]] = {}
    for run in runs:
        if run.variant in ("crpo", "pdo"):
            for key in ("eta", "dual_lr"):
                value = run.config.get(key)
                if isinstance(value, (int, float)) and not isinstance(value, bool):
                    defaults.setdefault(run.env_id, {})[key] = float(value)
    return check_claims(summarize(runs), defaults)


def claims_for_folder(folder: str | os.PathLike) -> str:
    """:func:`claims_for_runs` on a bench folder's counted runs (:func:`safe_suite.bench.data.load_bench`)."""
    return claims_for_runs(load_bench(folder).runs)
