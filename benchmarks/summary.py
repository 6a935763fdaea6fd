"""The project's headline figures, one file: benchmarks/results/summary.json.

    {"metrics": [{"name", "value", "unit", "device", "commit", "source"}, ...]}

`source` names the detailed results file the figure was read from (a path relative to the repository
root). Each benchmark writes its own rows with `update` and leaves every other row as it was, so the
file gathers figures measured by different benchmarks, on different days and devices; every row says
which. Ratios (speed-ups) are against a baseline measured in the same run as the figure.

    python -m benchmarks.summary            # the rows as a table
    python -m benchmarks.summary --check    # validate the file (exit 1 with the problem)
"""

from __future__ import annotations

import argparse
import json
import math
import os
import pathlib
import sys
from typing import Any, Iterable, Mapping

ROOT = pathlib.Path(__file__).resolve().parents[1]
SUMMARY = ROOT / "benchmarks" / "results" / "summary.json"
FIELDS = ("name", "value", "unit", "device", "commit", "source")


def check_row(row: Mapping[str, Any]) -> dict[str, Any]:
    """A validated copy of one row: exactly FIELDS, a finite numeric value, non-empty texts."""
    if not isinstance(row, Mapping):
        raise ValueError(f"a summary row must be a mapping with {list(FIELDS)}; got {type(row).__name__}")
    missing = [k for k in FIELDS if k not in row]
    extra = [k for k in row if k not in FIELDS]
    if missing or extra:
        raise ValueError(f"summary row {row.get('name', '?')!r}: missing {missing}, unknown {extra}; "
                         f"a row has exactly {list(FIELDS)}")
    value = row["value"]
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
        raise ValueError(f"summary row {row['name']!r}: value must be a finite number; got {value!r}")
    for k in ("name", "unit", "device", "commit", "source"):
        if not isinstance(row[k], str) or not row[k].strip():
            raise ValueError(f"summary row {row['name']!r}: {k} must be a non-empty string; got {row[k]!r}")
    return {k: (float(value) if k == "value" else row[k]) for k in FIELDS}


def load(path: str | pathlib.Path = SUMMARY) -> list[dict[str, Any]]:
    """The rows of a summary file ([] when it does not exist); a malformed file raises ValueError."""
    path = pathlib.Path(path)
    if not path.exists():
        return []
    try:
        doc = json.loads(path.read_text())
    except json.JSONDecodeError as exc:
        raise ValueError(f"{path} is not JSON: {exc}") from None
    if not isinstance(doc, dict) or not isinstance(doc.get("metrics"), list):
        raise ValueError(f"{path} must hold {{\"metrics\": [rows]}}")
    rows = [check_row(r) for r in doc["metrics"]]
    names = [r["name"] for r in rows]
    dup = sorted({n for n in names if names.count(n) > 1})
    if dup:
        raise ValueError(f"{path}: metric name(s) {dup} appear more than once")
    return rows


def update(rows: Iterable[Mapping[str, Any]], path: str | pathlib.Path = SUMMARY) -> list[dict[str, Any]]:
    """Replace the rows of the same names (or add them), keep every other row; written atomically,
    sorted by name. Returns the file's rows."""
    new = [check_row(r) for r in rows]
    names = [r["name"] for r in new]
    if len(set(names)) != len(names):
        raise ValueError(f"summary update names a metric twice: {names}")
    path = pathlib.Path(path)
    kept = [r for r in load(path) if r["name"] not in set(names)]
    out = sorted(kept + new, key=lambda r: r["name"])
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps({"metrics": out}, indent=1) + "\n")
    tmp.replace(path)
    return out


def source_of(path: str | pathlib.Path) -> str:
    """A results file's path as a row's `source`: relative to the repository root when inside it."""
    path = pathlib.Path(path).resolve()
    try:
        return str(path.relative_to(ROOT))
    except ValueError:
        return str(path)


def table(rows: Iterable[Mapping[str, Any]]) -> str:
    """A markdown table of the rows (the README's headline table)."""
    lines = ["| metric | value | unit | device | source |", "|---|---|---|---|---|"]
    for r in rows:
        v = r["value"]
        text = f"{v:.3g}" if abs(v) < 1000 else f"{v:,.0f}"
        lines.append(f"| `{r['name']}` | {text} | {r['unit']} | {r['device']} | `{r['source']}` |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--path", default=str(SUMMARY))
    p.add_argument("--check", action="store_true", help="validate the file and exit")
    a = p.parse_args(argv)
    try:
        rows = load(a.path)
    except ValueError as exc:
        print(f"benchmarks.summary: error: {exc}", file=sys.stderr)
        return 1
    if not a.check:
        print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
