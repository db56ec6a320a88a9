"""Rankings that claim only what the intervals resolve.

A row's rank is 1 + the number of rows resolved better than it (their 95% intervals separate from its,
on the better side). Rows nobody resolves above share rank 1; two rows whose intervals overlap are
"not resolved" against each other whatever their means say.
"""

from __future__ import annotations

from disastervc.common.experiments.claims import LOWER_IS_BETTER, better, format_interval
from disastervc.common.experiments.results import Row


def resolved_ranks(rows: list[Row], mode: str, metric: str) -> list[tuple[int, Row]]:
    """(rank, row), best first: by rank, then by mean (higher first, lower for sigma and energy)."""
    intervals = [row.interval(mode, metric) for row in rows]
    ranks = [1 + sum(better(other, mine, metric) for other in intervals) for mine in intervals]
    sign = -1.0 if metric in LOWER_IS_BETTER else 1.0
    order = sorted(range(len(rows)), key=lambda i: (ranks[i], -sign * intervals[i].mean))
    return [(ranks[i], rows[i]) for i in order]


def ranking_lines(rows: list[Row], mode: str, metric: str) -> list[str]:
    """A numbered Markdown list: each row's rank, its interval, and whom it is resolved against."""
    if not rows:
        return ["(no rows)"]
    lines = []
    for rank, row in resolved_ranks(rows, mode, metric):
        mine = row.interval(mode, metric)
        above = [o.label for o in rows if o is not row and better(mine, o.interval(mode, metric), metric)]
        below = [o.label for o in rows if o is not row and better(o.interval(mode, metric), mine, metric)]
        tied = [o.label for o in rows if o is not row and o.label not in above and o.label not in below]
        parts = [f"better than {', '.join(above)}" if above else "",
                 f"worse than {', '.join(below)}" if below else "",
                 f"not resolved against {', '.join(tied)}" if tied else ""]
        detail = "; ".join(part for part in parts if part)
        lines.append(f"- rank {rank}: **{row.label}** {format_interval(mine, metric)}"
                     + (f" ({detail})" if detail else ""))
    return lines
