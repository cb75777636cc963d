"""The paper's reported success rates (Tables 1–3 of the DiDrive paper), and how a report's
ranking of the same methods compares with them.

Tables 1 (town03) and 2 (town05) give each method's success rate over 100 closed-loop episodes
at 20 / 40 / 60 background vehicles; Table 3 the ablation rows A–E on town03. The paper's
numbers are transcribed here once, by its labels (`tab:town03_benchmark`,
`tab:town05_generalization`, `tab:ablation_study`); a report compares orders, not levels: its
metric (a scenario suite's pass rate, or success on this world's random episodes) is not the
paper's, and only whether the methods come in the same order can be read across.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from itertools import combinations

PAPER_SUCCESS: dict[str, dict[int, dict[str, float]]] = {
    "town03": {  # Table 1, tab:town03_benchmark
        20: {"iql": 0.77, "cql": 0.86, "optidice": 0.21, "td3_bc": 0.87, "qgpo": 0.16,
             "diffusion_ql": 0.90, "didrive": 0.92},
        40: {"iql": 0.56, "cql": 0.83, "optidice": 0.20, "td3_bc": 0.83, "qgpo": 0.14,
             "diffusion_ql": 0.85, "didrive": 0.88},
        60: {"iql": 0.33, "cql": 0.74, "optidice": 0.17, "td3_bc": 0.72, "qgpo": 0.09,
             "diffusion_ql": 0.77, "didrive": 0.85},
    },
    "town05": {  # Table 2, tab:town05_generalization (its columns list QGPO last but one)
        20: {"iql": 0.72, "cql": 0.85, "optidice": 0.08, "td3_bc": 0.81, "qgpo": 0.72,
             "diffusion_ql": 0.82, "didrive": 0.89},
        40: {"iql": 0.68, "cql": 0.81, "optidice": 0.07, "td3_bc": 0.65, "qgpo": 0.63,
             "diffusion_ql": 0.77, "didrive": 0.86},
        60: {"iql": 0.58, "cql": 0.70, "optidice": 0.07, "td3_bc": 0.35, "qgpo": 0.49,
             "diffusion_ql": 0.66, "didrive": 0.81},
    },
}
"""map -> vehicles -> method (registry name) -> success rate."""

PAPER_ABLATION_SUCCESS: dict[int, dict[str, float]] = {  # Table 3, tab:ablation_study (town03)
    20: {"didrive[A]": 0.73, "didrive[B]": 0.86, "didrive[C]": 0.77, "didrive[D]": 0.90,
         "didrive": 0.92},
    40: {"didrive[A]": 0.66, "didrive[B]": 0.83, "didrive[C]": 0.76, "didrive[D]": 0.84,
         "didrive": 0.86},
    60: {"didrive[A]": 0.44, "didrive[B]": 0.78, "didrive[C]": 0.67, "didrive[D]": 0.80,
         "didrive": 0.85},
}
"""vehicles -> report table key (row E is `didrive`) -> success rate. The paper names no map
for Table 3; its row E is Table 1's town03 DiDrive at 20 and 60 vehicles (at 40: 86 % against
Table 1's 88 %), so it is read as town03."""


def paper_rates(map_name: str, vehicles: int, ablation: bool) -> dict[str, float]:
    """The paper's success rates of one comparison: the methods of Table 1 or 2, or Table 3's
    ablation rows (town03 only); empty where the paper has no such column."""
    if ablation:
        return dict(PAPER_ABLATION_SUCCESS.get(vehicles, {})) if map_name == "town03" else {}
    return dict(PAPER_SUCCESS.get(map_name, {}).get(vehicles, {}))


def pair_orders(paper: Mapping[str, float], ours: Mapping[str, float]
                ) -> tuple[list[tuple[str, str]], list[tuple[str, str]], list[tuple[str, str]]]:
    """Every pair of keys in both, as (the paper's better, its worse): the pairs our rates
    order the same way, the other way, and level (or level in the paper)."""
    agree, disagree, level = [], [], []
    for a, b in combinations(sorted(set(paper) & set(ours)), 2):
        better, worse = (a, b) if paper[a] >= paper[b] else (b, a)
        if paper[a] == paper[b] or ours[a] == ours[b]:
            level.append((better, worse))
        elif ours[better] > ours[worse]:
            agree.append((better, worse))
        else:
            disagree.append((better, worse))
    return agree, disagree, level


def ranking_lines(title: str, paper: Mapping[str, float], ours: Mapping[str, float],
                  names: Mapping[str, str], our_metric: str) -> list[str]:
    """A Markdown table of the keys in both, in the paper's order with each side's rate and
    rank, and the pairwise verdict; [] for fewer than two keys in common."""
    common = sorted(set(paper) & set(ours), key=lambda k: (-paper[k], k))
    if len(common) < 2:
        return []
    ours_order = sorted(common, key=lambda k: (-ours[k], k))
    agree, disagree, level = pair_orders(paper, ours)
    lines = [f"**{title}**", "", f"| method | paper SR | paper rank | ours: {our_metric} | "
             "our rank |", "|---|---|---|---|---|"]
    for rank, key in enumerate(common, start=1):
        lines.append(f"| {names.get(key, key)} | {100 * paper[key]:.0f} | {rank} | "
                     f"{100 * ours[key]:.1f} | {ours_order.index(key) + 1} |")
    pairs = len(common) * (len(common) - 1) // 2
    lines += ["", f"Pairs ordered as in the paper: {len(agree)} of {pairs}; the other way: "
              f"{len(disagree)}; level on either side: {len(level)}."]
    if disagree:
        shown = ", ".join(f"{names.get(b, b)} > {names.get(w, w)}" for b, w in disagree)
        lines.append(f"The paper's order that ours reverses: {shown}.")
    return [*lines, ""]


def comparison_titles(maps: Sequence[str]) -> list[tuple[str, str, bool]]:
    """(title, map, ablation) of each comparison a report can make: Table 1 on town03, Table 2
    on town05, Table 3 on town03."""
    out = []
    if "town03" in maps:
        out.append(("Table 1 (town03)", "town03", False))
    if "town05" in maps:
        out.append(("Table 2 (town05)", "town05", False))
    if "town03" in maps:
        out.append(("Table 3 (ablation, town03)", "town03", True))
    return out
