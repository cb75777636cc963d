"""Aggregates of evaluation rows: means with 95 % bootstrap intervals, IQM, across seeds.

One row per episode (see episode.py). Per group (method, map, vehicles) every metric gets its
mean and a percentile bootstrap interval over episodes (seeded, so a report is reproducible).
When rows carry several training seeds (`train_seed`), `across_seeds` summarises the per-seed
means instead: the mean over seeds with a bootstrap interval over seeds, and the interquartile
mean (rliable's IQM) of the episode returns pooled over seeds.

Power (`PowerSpec`, `two_level_variance`, `minimum_detectable_difference`, `pairs_needed`):
the normal-approximation arithmetic of a paired comparison at two-sided alpha 0.05 and 80 %
power, with the training seeds as a second level of variance. The report and the planner both
call these; the reasoning and the study's numbers are in docs/notes/evaluation-power.md.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from statistics import NormalDist
from typing import Any

import numpy as np
import polars as pl

from didrive.data.schema import END_CAUSES, UNTYPED

METRICS: tuple[str, ...] = (
    "success",
    "return",
    "distance",
    "collision",
    "offroad",
    "mean_lateral_deviation",
    "ttc_below_2_5_rate",
    "conflict_ttc_below_2_5_rate",
    "collision_warned_front",
    "collision_warned_conflict",
    "warning_lead_front",
    "warning_lead_conflict",
    "high_risk_throttle_mean",
    "risk_gate_activation",
    "risk_attention_alignment",
    "latency_ms_median",
)
"""Aggregated quantities; booleans become rates (success rate = mean of `success`). The
`collision_warned_*` columns are NaN without a collision, and NaN is dropped everywhere
(undefined for that episode), so their mean is the share of collisions that TTC warned of in
the 3 s before them (evaluate/risk.py); `warning_lead_*`, NaN also without a warning, is how
many seconds before the impact the warned ones were first warned of. An algorithm's own
diagnostics (`Algorithm.diagnostics`, `registry.declared_diagnostics`) are summarised beside
them where a caller names them (`summarize(..., diagnostics=)`)."""
GROUP: tuple[str, ...] = ("method", "map", "vehicles")
BOOTSTRAP_SAMPLES = 2000
CONFIDENCE = 0.95


def bootstrap_ci(
    values: np.ndarray, seed: int = 0, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float]:
    """Percentile bootstrap interval of the mean; NaNs dropped; (nan, nan) when empty."""
    values = np.asarray(values, dtype=np.float64)
    values = values[np.isfinite(values)]
    if len(values) == 0:
        return math.nan, math.nan
    if len(values) == 1:
        return float(values[0]), float(values[0])
    return percentile_interval(bootstrap_means(values, seed, samples))


def bootstrap_means(values: np.ndarray, seed: int = 0, samples: int = BOOTSTRAP_SAMPLES
                    ) -> np.ndarray:
    """The means of `samples` resamples (with replacement) of the finite `values`."""
    rng = np.random.default_rng(seed)
    return values[rng.integers(0, len(values), size=(samples, len(values)))].mean(axis=1)


def percentile_interval(means: np.ndarray) -> tuple[float, float]:
    """The CONFIDENCE percentile interval of resampled means."""
    tail = (1 - CONFIDENCE) / 2 * 100
    low, high = np.percentile(means, [tail, 100 - tail])
    return float(low), float(high)


def bootstrap_p(means: np.ndarray) -> float:
    """Two-sided p-value of "the mean is 0" read off resampled means: twice the share on the
    far side of 0 (ties count half), at least 1 / len(means) (a bootstrap cannot say less)."""
    below = float(np.mean(means < 0) + 0.5 * np.mean(means == 0))
    return float(min(1.0, max(2 * min(below, 1 - below), 1 / len(means))))


def seed_means(values: np.ndarray, groups: np.ndarray) -> list[np.ndarray]:
    """The finite values of each group (training seed), groups in sorted order, empty ones
    dropped."""
    values = np.asarray(values, dtype=np.float64)
    groups = np.asarray(groups)
    out = []
    for group in np.unique(groups):
        chosen = values[groups == group]
        chosen = chosen[np.isfinite(chosen)]
        if len(chosen):
            out.append(chosen)
    return out


def mean_of_seed_means(values: np.ndarray, groups: np.ndarray) -> float:
    """Each training seed's mean over its episodes, averaged over seeds (every seed weighs
    the same, however many episodes it ran)."""
    per_seed = seed_means(values, groups)
    return float(np.mean([v.mean() for v in per_seed])) if per_seed else math.nan


def seeded_bootstrap_ci(
    values: np.ndarray, groups: np.ndarray, seed: int = 0, samples: int = BOOTSTRAP_SAMPLES
) -> tuple[float, float]:
    """Percentile interval of `mean_of_seed_means` by a two-level bootstrap
    (`seeded_bootstrap_means`); with one seed it is the episode bootstrap (`bootstrap_ci`)."""
    per_seed = seed_means(values, groups)
    if not per_seed:
        return math.nan, math.nan
    if len(per_seed) == 1:
        return bootstrap_ci(per_seed[0], seed, samples)
    return percentile_interval(seeded_bootstrap_means(per_seed, seed, samples))


def seeded_bootstrap_means(per_seed: Sequence[np.ndarray], seed: int = 0,
                           samples: int = BOOTSTRAP_SAMPLES) -> np.ndarray:
    """Resampled `mean_of_seed_means` of a two-level bootstrap: draw training seeds with
    replacement, then episodes with replacement within each drawn seed, so that each resample
    carries both the seed-to-seed and the episode-to-episode variance. `per_seed`: each seed's
    finite values (`seed_means`); one seed: the episode bootstrap's means."""
    if len(per_seed) == 1:
        return bootstrap_means(per_seed[0], seed, samples)
    rng = np.random.default_rng(seed)
    count = len(per_seed)
    # draws[b, j]: the seed in slot j of resample b; each slot resamples its episodes afresh
    draws = rng.integers(0, count, size=(samples, count))
    totals = np.zeros(samples)
    for slot in range(count):
        for index, episodes in enumerate(per_seed):
            chosen = draws[:, slot] == index
            if chosen.any():
                picks = rng.integers(0, len(episodes), size=(int(chosen.sum()), len(episodes)))
                totals[chosen] += episodes[picks].mean(axis=1)
    return totals / count


def seeded_stats(values: np.ndarray, groups: np.ndarray, seed: int = 0) -> dict[str, float]:
    """{mean, ci_low, ci_high, n (episodes), seeds} of `seeded_bootstrap_ci`."""
    per_seed = seed_means(values, groups)
    low, high = seeded_bootstrap_ci(values, groups, seed)
    return {"mean": mean_of_seed_means(values, groups), "ci_low": low, "ci_high": high,
            "n": int(sum(len(v) for v in per_seed)), "seeds": len(per_seed)}


def iqm(values: np.ndarray) -> float:
    """Interquartile mean: the mean of the middle 50 % (robust to a few outlier episodes)."""
    values = np.sort(np.asarray(values, dtype=np.float64)[np.isfinite(values)])
    if len(values) == 0:
        return math.nan
    cut = len(values) // 4
    middle = values[cut : len(values) - cut] if len(values) - 2 * cut > 0 else values
    return float(middle.mean())


# -- power ----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class PowerSpec:
    """The test a minimum detectable difference refers to: two-sided level `alpha`, `power`."""

    alpha: float = 0.05
    power: float = 0.8

    @property
    def z(self) -> float:
        """z_(1 - alpha/2) + z_(power): 1.960 + 0.842 = 2.802 at the defaults."""
        normal = NormalDist()
        return normal.inv_cdf(1 - self.alpha / 2) + normal.inv_cdf(self.power)


DEFAULT_POWER = PowerSpec()
"""Two-sided alpha 0.05, 80 % power: what every report and plan states."""


MIN_EFFECTIVE_PAIRS = 30
"""Below this many effective pairs (`TwoLevelVariance.effective_pairs`) an interval is not a
result: it is never bold and never called significant. Why 30: the percentile bootstrap of a
mean is, to first order, mean ± z s sqrt((n - 1)/n) / sqrt(n), whose true coverage for normal
data is 2 F_t(n-1)(1.96 sqrt((n - 1)/n)) - 1: 60 % at n = 2, 90 % at 10, 93.6 % at 30 (a
nominal 95 % interval). Binary outcomes make small n worse still: two pairs that agree give a
zero-width interval."""


@dataclass(frozen=True)
class TwoLevelVariance:
    """Variance components of per-episode values (paired differences) nested in training
    seeds, x_(s,e) = mu + a_s + e_(s,e), Var(a_s) = sd_seeds², Var(e_(s,e)) = sd²; the mean
    is the mean over the S seeds of each seed's mean of its m_s episodes."""

    sd: float
    """Within seeds: the pooled SD of the episodes around their seed's mean."""
    sd_seeds: float
    """Between seeds (method of moments); 0 with one seed, where it cannot be estimated and
    the comparison is one of these checkpoints, not of the method."""
    episodes: tuple[int, ...]
    """m_s per seed."""

    @property
    def seeds(self) -> int:
        return len(self.episodes)

    @property
    def pairs(self) -> int:
        return sum(self.episodes)

    @property
    def variance_of_mean(self) -> float:
        """Var(mean of seed means) = sd_seeds² / S + sd² / S² · sum_s 1 / m_s, which is
        sd_seeds² / S + sd² / (S m) with m episodes per seed."""
        if self.pairs < 2 or math.isnan(self.sd):
            return math.nan
        inverse = sum(1 / m for m in self.episodes)
        return self.sd_seeds**2 / self.seeds + self.sd**2 * inverse / self.seeds**2

    @property
    def design_effect(self) -> float:
        """DEFF = Var(mean of seed means) / ((sd² + sd_seeds²) / N), N = sum_s m_s: with m
        episodes per seed 1 + (m - 1) rho, rho = sd_seeds² / (sd² + sd_seeds²) (Kish). 1 where
        nothing varies."""
        total = self.sd**2 + self.sd_seeds**2
        if math.isnan(self.variance_of_mean):
            return math.nan
        return 1.0 if total == 0 else self.variance_of_mean / (total / self.pairs)

    @property
    def effective_pairs(self) -> float:
        """N / DEFF: the independent pairs whose plain mean would be as precise."""
        deff = self.design_effect
        return math.nan if math.isnan(deff) else self.pairs / deff

    @property
    def trusted(self) -> bool:
        """At least MIN_EFFECTIVE_PAIRS effective pairs: an interval that means something."""
        return bool(self.effective_pairs >= MIN_EFFECTIVE_PAIRS)

    def mdd(self, spec: PowerSpec = DEFAULT_POWER) -> float:
        """`minimum_detectable_difference` of this comparison."""
        return minimum_detectable_difference(self.variance_of_mean, spec)


def two_level_variance(values: np.ndarray, groups: np.ndarray) -> TwoLevelVariance:
    """Estimate the components of `TwoLevelVariance` (one-way random effects, unbalanced):
    sd² = sum_s (m_s - 1) s_s² / sum_s (m_s - 1), the pooled within-seed variance; sd_seeds² =
    max(0, Var_s(seed means) - sd² · mean_s(1 / m_s)), the seed means' variance less what
    their own episodes put in it. Non-finite values are dropped."""
    per_seed = seed_means(values, groups)
    counts = tuple(len(v) for v in per_seed)
    freedom = sum(m - 1 for m in counts)
    within = (sum(float(np.var(v, ddof=1)) * (len(v) - 1) for v in per_seed if len(v) > 1)
              / freedom) if freedom else math.nan
    if len(per_seed) < 2:
        return TwoLevelVariance(math.sqrt(within), 0.0, counts)
    between = float(np.var([v.mean() for v in per_seed], ddof=1))
    if math.isnan(within):  # one episode per seed: all the spread is the seeds'
        return TwoLevelVariance(0.0, math.sqrt(between), counts)
    own = within * float(np.mean([1 / m for m in counts]))
    return TwoLevelVariance(math.sqrt(within), math.sqrt(max(0.0, between - own)), counts)


def minimum_detectable_difference(variance_of_mean: float,
                                  spec: PowerSpec = DEFAULT_POWER) -> float:
    """The true difference a two-sided z-test at level alpha detects with probability `power`:
    MDD = (z_(1 - alpha/2) + z_(power)) · sqrt(Var(mean difference)); one seed of n pairs of
    SD sd: 2.802 sd / sqrt(n)."""
    return spec.z * math.sqrt(variance_of_mean) if variance_of_mean >= 0 else math.nan


def pairs_needed(difference: float, sd: float, sd_seeds: float = 0.0, seeds: int = 1,
                 spec: PowerSpec = DEFAULT_POWER) -> int | None:
    """Episodes per seed (per cell) at which the MDD is `difference`: solve
    sd_seeds² / S + sd² / (S m) = (difference / z)² for m, m = sd² / (S (difference / z)² -
    sd_seeds²), rounded up; None where S seeds cannot get there (S (difference / z)² <=
    sd_seeds²: more episodes per seed never average the seeds' own spread away). One seed and
    sd_seeds 0: n = (z sd / difference)², e.g. sd 0.665, 10 points: 348."""
    if difference <= 0 or seeds < 1:
        raise ValueError(f"pairs_needed: difference > 0 and seeds >= 1, got {difference}, "
                         f"{seeds}")
    room = seeds * (difference / spec.z) ** 2 - sd_seeds**2
    if room <= 0:
        return None
    return max(1, math.ceil(sd**2 / room))


def seeds_needed(difference: float, sd_seeds: float, spec: PowerSpec = DEFAULT_POWER) -> int:
    """The fewest training seeds at which `pairs_needed` has an answer: S > sd_seeds² (z /
    difference)² (with infinitely many pairs per seed, the seeds' own spread is left)."""
    return math.floor(sd_seeds**2 * (spec.z / difference) ** 2) + 1


def power_fields(variance: TwoLevelVariance, spec: PowerSpec = DEFAULT_POWER) -> dict[str, Any]:
    """A comparison's power as JSON-ready fields beside its interval."""
    return {"sd": variance.sd, "sd_seeds": variance.sd_seeds, "seeds": variance.seeds,
            "design_effect": variance.design_effect,
            "effective_pairs": variance.effective_pairs, "mdd": variance.mdd(spec),
            "alpha": spec.alpha, "power": spec.power, "trusted": variance.trusted}


def pooled_components(comparisons: Sequence[dict[str, Any]]) -> tuple[float, float]:
    """(sd, sd_seeds) pooled over comparisons' `power_fields` (with their n pairs and seeds):
    sd² = sum (n - S) sd_c² / sum (n - S), sd_seeds² = sum (S - 1) sd_seeds_c² / sum (S - 1),
    each weighted by its degrees of freedom; sd_seeds 0 where no comparison has two seeds."""
    finite = [c for c in comparisons if math.isfinite(c["sd"])]
    within = sum((c["n"] - c["seeds"]) * c["sd"] ** 2 for c in finite)
    freedom = sum(c["n"] - c["seeds"] for c in finite)
    between = sum((c["seeds"] - 1) * c["sd_seeds"] ** 2 for c in finite)
    seed_freedom = sum(c["seeds"] - 1 for c in finite)
    if freedom <= 0:
        raise ValueError("pooled_components: no comparison with a within-seed variance")
    return math.sqrt(within / freedom), math.sqrt(between / seed_freedom) if seed_freedom else 0.0


def significant(stats: dict[str, Any]) -> bool:
    """A difference whose interval excludes 0 and rests on enough pairs to mean it
    (`MIN_EFFECTIVE_PAIRS`)."""
    excludes = stats["ci_low"] > 0 or stats["ci_high"] < 0
    return bool(stats.get("trusted", False) and excludes)


def _stats(values: np.ndarray, seed: int) -> dict[str, float]:
    finite = values[np.isfinite(values)]
    low, high = bootstrap_ci(values, seed)
    return {
        "mean": float(finite.mean()) if len(finite) else math.nan,
        "ci_low": low,
        "ci_high": high,
        "n": len(finite),
    }


def canonical_order(rows: pl.DataFrame, by: Sequence[str]) -> pl.DataFrame:
    """`rows` sorted by `by`, then by what identifies an episode (training seed, episode keys,
    branch point, where present). A bootstrap draws rows by position, so its interval must not
    depend on the order rows were read in, or on which other methods' rows came with them."""
    identity = [k for k in (SEED_KEY, *PAIR_KEYS, BRANCH_KEY) if k in rows.columns
                and k not in by]
    return rows.sort([*by, *identity], nulls_last=True, maintain_order=True)


def summarize(rows: pl.DataFrame, by: Sequence[str] = GROUP, seed: int = 0,
              diagnostics: Sequence[str] = ()) -> list[dict[str, Any]]:
    """One summary per group: {group keys, episodes, <metric>: {mean, ci_low, ci_high, n}}, for
    METRICS and the named `diagnostics` columns the rows hold."""
    out = []
    for keys, group in canonical_order(rows, by).group_by(list(by), maintain_order=True):
        entry: dict[str, Any] = dict(zip(by, keys, strict=True))
        entry["episodes"] = group.height
        for metric in dict.fromkeys((*METRICS, *diagnostics)):
            if metric in group.columns:
                entry[metric] = _stats(group[metric].cast(pl.Float64).to_numpy(), seed)
        entry["return_iqm"] = iqm(group["return"].to_numpy())
        out.append(entry)
    return out


def across_seeds(rows: pl.DataFrame, seed: int = 0) -> list[dict[str, Any]]:
    """Per (method, map, vehicles): the mean over training seeds of each seed's mean."""
    if "train_seed" not in rows.columns:
        raise ValueError("rows carry no train_seed column: evaluate several seeds first")
    per_seed = rows.group_by([*GROUP, "train_seed"]).agg(  # NaN: undefined, as in summarize
        [pl.col(m).cast(pl.Float64).fill_nan(None).mean() for m in METRICS if m in rows.columns]
    )
    out = []
    for keys, group in canonical_order(per_seed, GROUP).group_by(list(GROUP),
                                                                 maintain_order=True):
        entry: dict[str, Any] = dict(zip(GROUP, keys, strict=True))
        entry["seeds"] = group.height
        for metric in METRICS:
            if metric in group.columns:
                entry[metric] = _stats(group[metric].to_numpy(), seed)
        pooled = rows.filter(
            pl.all_horizontal([pl.col(k) == v for k, v in zip(GROUP, keys, strict=True)])
        )
        entry["return_iqm"] = iqm(pooled["return"].to_numpy())
        out.append(entry)
    return out


PAIR_KEYS: tuple[str, ...] = ("map", "vehicles", "episode_id", "seed")
BRANCH_KEY = "start_step"
"""Branched evaluation's rows (evaluate/branches.py) pair by their branch point too."""
"""What identifies one episode across methods: the same keys are the same world seed."""
SEED_KEY = "train_seed"


def paired_difference(
    rows: pl.DataFrame, reference: pl.DataFrame, metrics: Sequence[str] = ("success", "return"),
    by: Sequence[str] = ("map", "vehicles"), seed: int = 0, spec: PowerSpec = DEFAULT_POWER,
) -> list[dict[str, Any]]:
    """Per group: the mean of `rows` minus `reference` over the episodes both ran (paired by
    PAIR_KEYS, and by training seed where both carry several), with a bootstrap interval over
    those differences (`seeded_stats`: over seeds, then episodes) and its power
    (`power_fields`: the variance components of the differences, the minimum detectable
    difference, whether there are enough pairs to trust the interval). An interval that
    excludes 0 on enough pairs (`significant`) is a difference these episodes resolve."""
    seeded = all(SEED_KEY in frame.columns and frame[SEED_KEY].drop_nulls().n_unique() > 1
                 for frame in (rows, reference))
    keys = [*PAIR_KEYS, SEED_KEY] if seeded else list(PAIR_KEYS)
    if all(BRANCH_KEY in frame.columns for frame in (rows, reference)):
        keys.append(BRANCH_KEY)  # branch rows: one per point of an episode
    grouping = [k for k in by if k not in keys]  # e.g. a suite's family: the same on both sides
    left = rows.select([*keys, *grouping, *metrics])
    right = reference.select([*keys, *metrics])
    joined = left.join(right, on=keys, how="inner", suffix="_reference")
    if joined.height == 0:
        raise ValueError("paired_difference: no episode in common (different evaluation "
                         "seeds, maps or densities?)")
    out = []
    for group_keys, group in canonical_order(joined, by).group_by(list(by), maintain_order=True):
        entry: dict[str, Any] = dict(zip(by, group_keys, strict=True))
        entry["pairs"] = group.height
        for metric in metrics:
            diff = (group[metric].cast(pl.Float64)
                    - group[f"{metric}_reference"].cast(pl.Float64)).to_numpy()
            seeds = group[SEED_KEY].to_numpy() if seeded else np.zeros(len(diff))
            stats = seeded_stats(diff, seeds, seed) if seeded else _stats(diff, seed)
            entry[metric] = {**stats, **power_fields(two_level_variance(diff, seeds), spec)}
        out.append(entry)
    return out


def end_causes(rows: pl.DataFrame, by: Sequence[str] = ("method", "map")) -> pl.DataFrame:
    """Per group: episodes, and the share of them each cause ended (`world/collisions.py`;
    "none": ran to the end). Rows written before causes were recorded count as "untyped"."""
    causes = rows["end_cause"] if "end_cause" in rows.columns else None
    typed = rows.with_columns(
        end_cause=pl.lit(UNTYPED) if causes is None else causes.fill_null(UNTYPED))
    present = set(typed["end_cause"].unique().to_list())
    order = [*END_CAUSES, *sorted(present - set(END_CAUSES))]  # untyped (old rows) at the end
    return (
        typed.group_by(list(by))
        .agg(pl.len().alias("episodes"),
             *[(pl.col("end_cause") == cause).mean().alias(cause) for cause in order])
        .sort(list(by))
    )
