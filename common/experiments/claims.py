"""The paper's qualitative claims of section 6, checked one by one against an experiment's intervals.

Each claim gets a verdict per evaluation mode of the learned rows (``sampled``, ``greedy``):

* ``holds``: every comparison it makes is resolved its way (the 95% intervals separate in the
  paper's direction), or a number it quotes lies inside our interval at the paper's own setting;
* ``does not hold``: one of its comparisons is resolved the other way, or the quoted number lies
  outside our interval at the paper's setting;
* ``not resolved``: some interval overlaps another (this budget cannot tell them apart), or the
  experiment did not run the setting the claim is about (the reason says which), or a learned row of
  that mode is a single outcome: one training seed and the same result in every episode (greedy
  actions on a fixed scene are deterministic), whose point interval says nothing of the spread.

An ordering claim ("beats", "0.54 vs 0.48") is checked at whatever P, U, snr0 and T were run (it is
qualitative); a quoted value only at the paper's P, U, snr0 and T = 400.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from disastervc.common.evaluation.report import format_number
from disastervc.common.experiments.plans import DISPLAY_NAMES, PAPER_BEST_CELL
from disastervc.common.experiments.reference import PAPER_T, load_reference
from disastervc.common.experiments.results import ExperimentResult, Row
from disastervc.common.experiments.stats import Interval

HOLDS, FAILS, UNRESOLVED = "holds", "does not hold", "not resolved"
OURS = DISPLAY_NAMES["drl-disastervc"]
BASELINES = tuple(DISPLAY_NAMES[name] for name in ("impala", "impact", "ca2c", "sp-ga", "random"))
LOWER_IS_BETTER = ("sigma", "energy_kj")


@dataclass(frozen=True)
class ClaimCheck:
    """One claim's verdict in one mode, with why (the comparisons or numbers it rests on)."""

    claim: str
    mode: str
    verdict: str
    why: str

    def to_json_dict(self) -> dict[str, str]:
        return asdict(self)


def format_interval(interval: Interval, metric: str) -> str:
    """``0.123 [0.101, 0.140]``: how a mean and its 95% interval read everywhere."""
    digits = 1 if metric == "energy_kj" else 3
    return (f"{format_number(interval.mean, digits)} [{format_number(interval.low, digits)}, "
            f"{format_number(interval.high, digits)}]")


def better(a: Interval, b: Interval, metric: str) -> bool:
    """``a`` resolved better than ``b`` on ``metric`` (higher, or lower for sigma and energy)."""
    return b.above(a) if metric in LOWER_IS_BETTER else a.above(b)


@dataclass
class _Tally:
    """Comparisons a claim makes, each resolved its way, the other way, or not at all."""

    wins: list[str]
    losses: list[str]
    open: list[str]
    missing: list[str]

    @classmethod
    def empty(cls) -> _Tally:
        return cls([], [], [], [])

    def compare(self, what: str, a: Interval, b: Interval, metric: str) -> None:
        if better(a, b, metric):
            self.wins.append(what)
        elif better(b, a, metric):
            self.losses.append(what)
        else:
            self.open.append(what)

    def verdict(self) -> tuple[str, str]:
        parts = [f"{label}: {', '.join(items)}" for label, items in (
            ("resolved against", self.losses), ("intervals overlap", self.open), ("not run", self.missing),
            ("resolved for", self.wins)) if items]
        why = "; ".join(parts) or "nothing to compare"
        if self.losses:
            return FAILS, why
        if self.open or self.missing or not self.wins:
            return UNRESOLVED, why
        return HOLDS, why


def _grid_text(result: ExperimentResult, variable: str) -> str:
    values = sorted({row.setting[variable] for row in result.rows if variable in row.setting})
    return ", ".join(f"{v:g}" for v in values) or "none"


def _beats_all_baselines(result: ExperimentResult, mode: str) -> ClaimCheck:
    variable = result.sweep_variable
    claim = "DRL-DisasterVC(3D) beats all five baselines on xi" + (f" at every swept {variable}" if variable else "")
    tally = _Tally.empty()
    ours_rows = [row for row in result.rows if row.label == OURS]
    for ours in ours_rows:
        at = f"{variable}={ours.setting[variable]:g}" if variable else ""
        for baseline in BASELINES:
            other = result.row(baseline, **({variable: ours.setting[variable]} if variable else {}))
            what = f"{baseline}{' at ' + at if at else ''}"
            if other is None:
                tally.missing.append(what)
            else:
                tally.compare(what, ours.interval(mode, "xi"), other.interval(mode, "xi"), "xi")
    if not ours_rows:
        tally.missing.append(OURS)
    return ClaimCheck(claim, mode, *tally.verdict())


def _task_caveat(result: ExperimentResult) -> str:
    """Where an ordering was read off a task other than the paper's (its T, its scene), say so."""
    slots = _slots(result)
    scenes = sorted({Path(run.spec.scene).stem for run in result.runs})
    if slots == PAPER_T and "tiny" not in scenes:
        return ""
    return f" (read at T = {slots} on {', '.join(scenes)}, not the paper's task: T = {PAPER_T}, its city)"


def _ordering_at(result: ExperimentResult, mode: str, claim: str, metric: str, setting: dict[str, float],
                 paper: dict[str, float]) -> ClaimCheck:
    """``OURS`` better than each other algorithm of ``paper`` on ``metric`` at ``setting``."""
    where = ", ".join(f"{k}={v:g}" for k, v in setting.items())
    ours = result.row(OURS, **setting)
    quoted = ", ".join(f"{name} {format_number(value, 4)}" for name, value in paper.items())
    if ours is None:
        return ClaimCheck(claim, mode, UNRESOLVED, f"not run at {where} (this preset's grid: "
                          f"{', '.join(f'{k} in {{{_grid_text(result, k)}}}' for k in setting)}); paper: {quoted}")
    tally = _Tally.empty()
    numbers = [f"{OURS} {format_interval(ours.interval(mode, metric), metric)}"]
    for name in paper:
        if name == OURS:
            continue
        other = result.row(name, **setting)
        if other is None:
            tally.missing.append(name)
            continue
        tally.compare(name, ours.interval(mode, metric), other.interval(mode, metric), metric)
        numbers.append(f"{name} {format_interval(other.interval(mode, metric), metric)}")
    verdict, why = tally.verdict()
    return ClaimCheck(claim, mode, verdict, f"{why}. Ours at {where}: {'; '.join(numbers)}; paper: {quoted}")


def _values_at(result: ExperimentResult, mode: str, claim: str, setting: dict[str, float],
               quoted: dict[str, float]) -> ClaimCheck:
    """Each quoted metric of OURS inside our interval, at the paper's setting and T."""
    where = ", ".join(f"{k}={v:g}" for k, v in setting.items())
    ours = result.row(OURS, **setting)
    if ours is None:
        return ClaimCheck(claim, mode, UNRESOLVED, f"not run at {where} (this preset's grid: "
                          f"{', '.join(f'{k} in {{{_grid_text(result, k)}}}' for k in setting)})")
    numbers = "; ".join(f"{metric} {format_interval(ours.interval(mode, metric), metric)} against "
                        f"{format_number(value, 4)}" for metric, value in quoted.items())
    slots = _slots(result)
    if slots != PAPER_T:
        return ClaimCheck(claim, mode, UNRESOLVED, f"ran T = {slots} slots, the paper's numbers are for T = "
                          f"{PAPER_T}: not comparable. Ours: {numbers}")
    outside = [metric for metric, value in quoted.items() if not ours.interval(mode, metric).contains(value)]
    if outside:
        return ClaimCheck(claim, mode, FAILS, f"the paper's {', '.join(outside)} outside our interval: {numbers}")
    return ClaimCheck(claim, mode, HOLDS, f"the paper's numbers inside our intervals: {numbers}")


def _slots(result: ExperimentResult) -> int:
    from disastervc.common.experiments.report import episode_slots

    return episode_slots(result)


def _monotone_pairs(tally: _Tally, rows: dict[int, Row], mode: str, peak: int, name: str) -> tuple[bool, bool]:
    """Consecutive values up to ``peak`` rising, after it falling; (has a rising pair, has a falling pair)."""
    keys = sorted(rows)
    rising = falling = False
    for low, high in zip(keys, keys[1:], strict=False):
        if high <= peak:
            rising = True
            tally.compare(f"{name}={high} over {name}={low}", rows[high].interval(mode, "xi"),
                          rows[low].interval(mode, "xi"), "xi")
        elif low >= peak:
            falling = True
            tally.compare(f"{name}={low} over {name}={high}", rows[low].interval(mode, "xi"),
                          rows[high].interval(mode, "xi"), "xi")
    return rising, falling


def _cells(result: ExperimentResult, fixed: str, value: int, key: str) -> dict[int, Row]:
    return {int(row.setting[key]): row for row in result.rows if int(row.setting[fixed]) == value}


def _bk_peaks_at_3(result: ExperimentResult, mode: str) -> ClaimCheck:
    heads, peak = PAPER_BEST_CELL
    claim = f"xi rises with b_K up to {peak} then drops (read at H = {heads})"
    rows = _cells(result, "H", heads, "b_K")
    if peak not in rows:
        return ClaimCheck(claim, mode, UNRESOLVED, f"no run at H = {heads}, b_K = {peak} (ran b_K in "
                          f"{{{_grid_text(result, 'b_K')}}}, H in {{{_grid_text(result, 'H')}}})")
    tally = _Tally.empty()
    rising, falling = _monotone_pairs(tally, rows, mode, peak, "b_K")
    if not rising:
        tally.missing.append(f"a b_K below {peak}")
    if not falling:
        tally.missing.append(f"a b_K above {peak}")
    verdict, why = tally.verdict()
    numbers = "; ".join(f"b_K={k} {format_interval(rows[k].interval(mode, 'xi'), 'xi')}" for k in sorted(rows))
    return ClaimCheck(claim, mode, verdict, f"{why}. Ours: {numbers}")


def _h4_best(result: ExperimentResult, mode: str) -> ClaimCheck:
    best, b_k = PAPER_BEST_CELL
    claim = f"H = {best} is best (read at b_K = {b_k})"
    rows = _cells(result, "b_K", b_k, "H")
    if best not in rows or len(rows) < 2:
        return ClaimCheck(claim, mode, UNRESOLVED, f"needs H = {best} and another H at b_K = {b_k} (ran H in "
                          f"{{{', '.join(str(h) for h in sorted(rows)) or 'none'}}} there)")
    tally = _Tally.empty()
    for heads in sorted(rows):
        if heads != best:
            tally.compare(f"over H={heads}", rows[best].interval(mode, "xi"), rows[heads].interval(mode, "xi"), "xi")
    verdict, why = tally.verdict()
    numbers = "; ".join(f"H={h} {format_interval(rows[h].interval(mode, 'xi'), 'xi')}" for h in sorted(rows))
    return ClaimCheck(claim, mode, verdict, f"{why}. Ours: {numbers}")


def _full_model_best(result: ExperimentResult, mode: str) -> ClaimCheck:
    claim = "the full model beats each ablated variant on xi (Table 1)"
    ours = result.row(OURS)
    tally = _Tally.empty()
    for row in result.rows:
        if ours is not None and row.label != OURS:
            tally.compare(row.label, ours.interval(mode, "xi"), row.interval(mode, "xi"), "xi")
    if ours is None:
        tally.missing.append(OURS)
    return ClaimCheck(claim, mode, *tally.verdict())


def _text_figure(setting_text: str, metric: str) -> dict[str, float]:
    for raw in load_reference()["text_figures"]:
        if raw["setting"] == setting_text and raw["metric"] == metric:
            return {k: float(v) for k, v in raw.items() if k not in ("setting", "metric", "note", "over")}
    raise KeyError(f"reference_results.json has no text figure {setting_text!r} / {metric!r}")


def _pois_claims(result: ExperimentResult, mode: str) -> list[ClaimCheck]:
    setting = {"P": 475.0, "U": 2.0, "snr0": 15.0}
    xi = _text_figure("P=475, U=2, snr0=15", "xi")[OURS]
    kappa = _text_figure("P=475, U=2, snr0=15", "kappa")[OURS]
    return [_values_at(result, mode, f"xi(P = 475) = {xi:g} and kappa = {kappa:g}", setting,
                       {"xi": xi, "kappa": kappa})]


def _uvs_claims(result: ExperimentResult, mode: str) -> list[ClaimCheck]:
    at10 = _text_figure("U=10, P=250, snr0=15", "xi")
    energy = _text_figure("U=6, P=250, snr0=15", "energy_kJ")
    return [
        _ordering_at(result, mode, f"xi(U = 10): {OURS} {at10[OURS]:g} above IMPACT {at10['IMPACT']:g}", "xi",
                     {"U": 10.0}, {OURS: at10[OURS], "IMPACT": at10["IMPACT"]}),
        _ordering_at(result, mode, f"energy at U = 6: {OURS} {energy[OURS]:,.2f} kJ below SP {energy['SP']:,.2f} kJ",
                     "energy_kj", {"U": 6.0}, energy),
    ]


def _snr_claims(result: ExperimentResult, mode: str) -> list[ClaimCheck]:
    zeta = _text_figure("snr0=17, U=2, P=250", "zeta")
    return [_ordering_at(result, mode, f"zeta(snr0 = 17): {OURS} {zeta[OURS]:g} above IMPACT {zeta['IMPACT']:g} "
                         f"and IMPALA {zeta['IMPALA']:g}", "zeta", {"snr0": 17.0}, zeta)]


CLAIMS: dict[str, tuple[Callable[[ExperimentResult, str], ClaimCheck | list[ClaimCheck]], ...]] = {
    "main": (_beats_all_baselines,),
    "ablation": (_full_model_best,),
    "heads-bk": (_bk_peaks_at_3, _h4_best),
    "pois": (_beats_all_baselines, _pois_claims),
    "uvs": (_beats_all_baselines, _uvs_claims),
    "snr": (_beats_all_baselines, _snr_claims),
}
"""The claims each experiment can speak to (the list of issue 13), in report order."""


def _flatten(checks: Iterable[ClaimCheck | list[ClaimCheck]]) -> list[ClaimCheck]:
    out: list[ClaimCheck] = []
    for check in checks:
        out.extend(check if isinstance(check, list) else [check])
    return out


def single_outcome_rows(rows: Iterable[Row], mode: str) -> list[str]:
    """Labels of the learned rows whose ``mode`` is one outcome: one training seed, and every episode
    the same in every metric, so their interval is a point that separates from anything."""
    labels = [row.label for row in rows if row.learned and len(row.runs) == 1 and mode in row.modes
              and all(len(set(values)) == 1 for values in row.runs[0].evaluations[mode].episodes.values())]
    return list(dict.fromkeys(labels))


def _unless_single_outcomes(check: ClaimCheck, result: ExperimentResult) -> ClaimCheck:
    single = single_outcome_rows(result.rows, check.mode)
    if not single or check.verdict == UNRESOLVED:
        return check
    return replace(check, verdict=UNRESOLVED, why=(
        f"would be '{check.verdict}' by the intervals, but {'; '.join(single)} had one training seed and the "
        f"same outcome in every {check.mode} episode: one policy's result, no spread to compare. {check.why}"))


def check_claims(result: ExperimentResult) -> list[ClaimCheck]:
    """Every claim of ``result.experiment`` in every evaluation mode, claim by claim; where the task was not
    the paper's (its T, its city), each reason says so."""
    caveat = _task_caveat(result)
    checks = _flatten(check(result, mode) for check in CLAIMS[result.experiment] for mode in result.modes)
    checks = [_unless_single_outcomes(check, result) for check in checks]
    return [replace(check, why=check.why + caveat) for check in checks]
