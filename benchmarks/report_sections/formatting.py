"""How every generated block writes a figure: numbers, percentages, the
spread of repeated runs, Markdown tables, and the text of a measure the
results file does not hold. The section renderers all write through
these, so one figure reads the same in every table.
"""

from __future__ import annotations

MISSING = "(not in this results file)"


def fmt(x, digits: int | None = None) -> str:
    if x is None:
        return "–"
    if isinstance(x, bool):
        return "yes" if x else "no"
    if isinstance(x, int):
        return f"{x:,}"
    if isinstance(x, float):
        if digits is not None:
            return f"{x:,.{digits}f}"
        return f"{x:,.1f}" if abs(x) >= 10 else f"{x:.2f}"
    return str(x)


def pct(x) -> str:
    return "–" if x is None else f"{x:.2f} %"


def span(values: list, digits: int = 2, unit: str = "") -> str:
    """"a" if all equal, else "min–max" (the spread of repeated runs)."""
    v = [x for x in values if x is not None]
    if not v:
        return "–"
    lo, hi = min(v), max(v)
    if f"{lo:.{digits}f}" == f"{hi:.{digits}f}":
        return f"{lo:.{digits}f}{unit}"
    return f"{lo:.{digits}f}–{hi:.{digits}f}{unit}"


def md_table(header: list[str], rows: list[list], align: str | None = None) -> str:
    align = align or ("l" + "r" * (len(header) - 1))
    sep = ["---" if a == "l" else "---:" for a in align]
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join(sep) + "|"]
    for r in rows:
        lines.append("| " + " | ".join(c if isinstance(c, str) else fmt(c) for c in r) + " |")
    return "\n".join(lines)


def measured(res: dict, name: str) -> dict | None:
    """The figures of measure `name`, or None if the results file does not
    hold it or it failed (then its blocks render as MISSING)."""
    r = res.get(name)
    return r if isinstance(r, dict) and "error" not in r else None


def verdict(met) -> str:
    """"met", "**missed**", or "–" when the results file does not say."""
    return "–" if met is None else ("met" if met else "**missed**")
