"""The comparison's acceptance bars (issue 11), judged from `training.compare.summarise`'s summary.

Each bar is met, missed, or not judged (an algorithm it needs is not in the comparison),
so that the results table says plainly where APO-MORL falls short.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from training.paired import ALPHA

#: The deployment rules of APO-MORL that the bars judge (the article's, and the utility rule).
RULES = ("apo-morl", "apo-morl-utility")
#: The evolutionary baselines APO-MORL must match on mean utility and hypervolume.
RIVALS = ("spea2", "nsga2")
#: Training seeds the issue asks for, per algorithm.
SEEDS_WANTED = {"apo-morl": 10, "spea2": 10, "nsga2": 10, "moead": 10}
MIN_WINS = 8
#: The evaluation protocol's preferences that MIN_WINS counts against.
N_PREFERENCES = 15


@dataclass(frozen=True)
class Bar:
    rule: str
    bar: str
    measured: str
    met: bool | None  # None: not judged (an algorithm it needs is missing)

    def to_dict(self) -> dict[str, Any]:
        return {"rule": self.rule, "bar": self.bar, "measured": self.measured, "met": self.met}


def judge(summary: Mapping[str, Any]) -> list[Bar]:
    """Every bar, for each APO-MORL rule present; rivals missing from the summary are not judged."""
    rows: Mapping[str, Mapping[str, Any]] = summary["algorithms"]
    out: list[Bar] = []
    for rule in (r for r in RULES if r in rows):
        row = rows[rule]
        v = row.get("vs_scripted")
        if v is None:
            out.append(Bar(rule, "against the scripted controller", "no paired evaluation", None))
        else:
            n = v["win"] + v["tie"] + v["loss"]
            worse = "no preference significantly worse than scripted"
            better = f"significantly better than scripted at >= {MIN_WINS} of {N_PREFERENCES} preferences"
            out.append(Bar(rule, worse, _count(v["loss"], "loss", "losses"), v["loss"] == 0))
            # The bar is 8 of the protocol's 15 preferences; another protocol is not judged by it.
            wins = _count(v["win"], "win", "wins") + ("" if n == N_PREFERENCES else f" of {n} preferences")
            out.append(Bar(rule, better, wins, v["win"] >= MIN_WINS if n == N_PREFERENCES else None))
        for rival in RIVALS:
            for key, what in (("utility_mean", "mean utility"), ("hv_mean", "mean hypervolume")):
                bar = f"{what} >= {rival}'s"
                if rival not in rows:
                    out.append(Bar(rule, bar, f"{rival} not compared", None))
                elif key not in rows[rival] or key not in row:
                    out.append(Bar(rule, bar, "no per-episode scores", None))
                else:
                    a, b = row[key], rows[rival][key]
                    out.append(Bar(rule, bar, f"{a:.4f} vs {b:.4f}", a >= b))
        p = row.get("hv_vs_scripted_p")
        out.append(
            Bar(
                rule,
                f"hypervolume against scripted: Mann-Whitney p < {ALPHA}",
                "scripted not compared" if p is None else f"p = {p:.2g}",
                None if p is None else bool(p < ALPHA and row["hv_mean"] > rows["scripted"]["hv_mean"]),
            )
        )
        collisions = "0 collisions over every evaluation episode"
        if "collisions" in row:
            n_col = row["collisions"]
            out.append(Bar(rule, collisions, f"{n_col} in {row['evaluation_episodes']}", n_col == 0))
        else:
            out.append(Bar(rule, collisions, "no per-episode record", None))
    for algo, want in SEEDS_WANTED.items():
        have = rows[algo]["runs"] if algo in rows else 0
        out.append(Bar(algo, f"{want} training seeds", f"{have}", have >= want if algo in rows else None))
    return out


def _count(n: int, one: str, many: str) -> str:
    return f"{n} {one if n == 1 else many}"


def markdown(bars: list[Bar]) -> list[str]:
    verdict = {True: "met", False: "**missed**", None: "not judged"}
    md = ["| rule or algorithm | bar | measured | verdict |", "|---|---|---|---|"]
    md += [f"| {b.rule} | {b.bar} | {b.measured} | {verdict[b.met]} |" for b in bars]
    return md
