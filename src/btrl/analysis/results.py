"""The project's measured results: one JSON file per study under `results/` (schemas in results/README.md).

Studies write here through `save` / `merge_rows`, so every file keeps one layout: the study's top-level keys,
then its rows one per line (a diff shows which rows changed, and a file of 100 runs stays readable).
"""

from __future__ import annotations

import json
from collections.abc import Callable, Iterable, Mapping
from pathlib import Path
from typing import Any

from btrl.analysis.runs import project_root

ROWS_KEYS = ("rows", "runs", "studies")  # the list of records a study file holds, written one record per line


def results_dir(path: str | Path | None = None) -> Path:
    """`path` if given, else `results/` at the project root."""
    return Path(path) if path is not None else project_root() / "results"


def load(name: str, directory: str | Path | None = None) -> dict[str, Any]:
    """The study file `results/<name>.json` as a dict; a clear error when it is missing."""
    path = results_dir(directory) / f"{name}.json"
    if not path.exists():
        raise FileNotFoundError(f"no results file {path} (studies: {', '.join(studies(directory)) or 'none'})")
    return json.loads(path.read_text())


def studies(directory: str | Path | None = None) -> list[str]:
    """Names of the study files in the results folder."""
    return sorted(p.stem for p in results_dir(directory).glob("*.json"))


def dumps(data: Mapping[str, Any]) -> str:
    """JSON with the top-level keys one per line and each record of a rows list on a line of its own."""
    lines = ["{"]
    items = list(data.items())
    for i, (key, value) in enumerate(items):
        comma = "," if i < len(items) - 1 else ""
        if key in ROWS_KEYS and isinstance(value, list):
            body = ",\n".join("  " + json.dumps(record, ensure_ascii=False) for record in value)
            lines.append(f"{json.dumps(key)}: [\n{body}\n]{comma}" if value else f"{json.dumps(key)}: []{comma}")
        elif key in ROWS_KEYS and isinstance(value, dict):  # keyed records (e.g. learn-check rows by name)
            body = ",\n".join(f"  {json.dumps(k)}: {json.dumps(v, ensure_ascii=False)}" for k, v in value.items())
            lines.append(f"{json.dumps(key)}: {{\n{body}\n}}{comma}" if value else f"{json.dumps(key)}: {{}}{comma}")
        else:
            lines.append(f"{json.dumps(key)}: {json.dumps(value, ensure_ascii=False)}{comma}")
    lines.append("}")
    return "\n".join(lines) + "\n"


def save(name: str, data: Mapping[str, Any], directory: str | Path | None = None) -> Path:
    """Write `results/<name>.json` in the one layout every study file has."""
    path = results_dir(directory) / f"{name}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    # Whole or not at all: a study file is rewritten after every run of a long benchmark, which a kill may cut short.
    part = path.with_name(f".{path.name}.tmp")
    part.write_text(dumps(data))
    part.replace(path)
    return path


def merge_rows(name: str, rows: Iterable[dict], key: Callable[[dict], tuple], directory: str | Path | None = None,
               header: Mapping[str, Any] | None = None, list_key: str = "rows") -> Path:
    """Add `rows` to a study file: a row whose `key` matches an existing one replaces it, the others append.

    `header`: the file's other top-level keys, used when the file does not exist yet (and merged into it).
    """
    path = results_dir(directory) / f"{name}.json"
    data = json.loads(path.read_text()) if path.exists() else {}
    data = {**(header or {}), **data}
    new = list(rows)
    replaced = {key(r) for r in new}
    data[list_key] = [r for r in data.get(list_key, []) if key(r) not in replaced] + new
    return save(name, data, directory)
