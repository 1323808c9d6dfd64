"""`nord-verl score-navsim SCENES TRAJECTORIES`: NAVSIM v1.1 PDM scores of trajectories.

SCENES is a directory of nord scene v1 JSON files (``<token>.json``), one such file, or a
scene store file.
TRAJECTORIES is a JSONL file, one object per line::

    {"token": "1e14b33638449cdd", "poses": [[x, y, heading], ... 8 poses]}
    {"token": "1e14b33638449cdd", "poses": [[[x, y, heading], ... 8], ... G candidates]}

Poses are rear-axle poses in the ego frame at t0 (x forward, y left, heading
counter-clockwise) at 0.5, 1.0, … 4.0 s. The candidates of a line are scored together, each
paired with the PDM-Closed reference alone (official pairing). Writes one row per candidate
(JSONL or CSV) and prints the means. As in NAVSIM's ``run_pdm_score``, a line whose scene or
trajectory is broken is reported as invalid and left out of the means (``--strict`` stops);
the exit status is then 1. It is 2 when SCENES or TRAJECTORIES cannot be read at all.
"""

from __future__ import annotations

import argparse
import csv
import json
import sys
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
from tqdm import tqdm

from nord_verl.rewards.navsim import METRIC_KEYS as RESULT_KEYS
from nord_verl.rewards.navsim import find_scene, load_scene_json, result_dict
from nord_verl.rewards.pdm.scorer import pdm_score_batch
from nord_verl.scenes import Scene
COLUMNS = ("line", "token", "candidate", "valid", *RESULT_KEYS, "error")
MAX_ERRORS_SHOWN = 20


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.formatter_class = argparse.RawDescriptionHelpFormatter
    parser.description = __doc__.split("\n", 2)[2].replace("``", "").replace("::", ":")  # plain text, not reST
    parser.add_argument("scenes", metavar="SCENES", type=Path, help="directory of <token>.json scene records, one scene .json file, or a scene store file")
    parser.add_argument("trajectories", metavar="TRAJECTORIES", type=Path, help="JSONL: one {'token', 'poses'} object per line (poses [8, 3] or [G, 8, 3])")
    parser.add_argument("-o", "--output", type=Path, default=None, help="per-candidate results; .csv writes CSV, anything else JSONL (default: TRAJECTORIES with suffix .pdm.jsonl)")
    parser.add_argument("--resume", action="store_true", help="keep the rows already in OUTPUT and score only the lines not yet there")
    parser.add_argument("--strict", action="store_true", help="stop at the first broken line instead of reporting it as invalid")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def main(args: argparse.Namespace) -> int:
    output = args.output or args.trajectories.with_suffix(".pdm.jsonl")
    # Unusable inputs raise ValueError / OSError naming the file; nord-verl prints them in one line.
    scenes = _SceneSource(args.scenes)
    done, previous = _existing_rows(output) if args.resume else (set(), [])
    lines = list(_read_lines(args.trajectories))
    writer = _RowWriter(output, append=bool(args.resume and previous))
    rows = list(previous)
    try:
        for line_number, record in tqdm(lines, desc="score-navsim", unit="line", disable=args.quiet):
            if line_number in done:
                continue
            new_rows = _score_line(line_number, record, scenes, strict=args.strict)
            for row in new_rows:
                writer.write(row)
            rows.extend(new_rows)
    finally:
        writer.close()
    _print_summary(rows, output)
    return 0 if all(row["valid"] for row in rows) else 1


def _score_line(line_number: int, record: Any, scenes: _SceneSource, strict: bool) -> list[dict[str, Any]]:
    token = record.get("token") if isinstance(record, dict) else None
    try:
        if token is None or "poses" not in record:
            raise ValueError(f"line {line_number}: expected an object with 'token' and 'poses'")
        try:
            poses = np.asarray(record["poses"], dtype=np.float64)
        except (TypeError, ValueError) as error:
            raise ValueError(f"line {line_number}: 'poses' is not a numeric [8, 3] or [G, 8, 3] array ({error})") from None
        poses = poses[None] if poses.ndim == 2 else poses
        results = pdm_score_batch(scenes.get(str(token)), poses)
    except (ValueError, LookupError, OSError) as error:
        if strict:
            raise
        count = len(record["poses"]) if isinstance(record, dict) and np.ndim(record.get("poses")) == 3 else 1
        return [_invalid_row(line_number, token, i, f"{type(error).__name__}: {error}") for i in range(count)]
    return [
        {"line": line_number, "token": token, "candidate": i, "valid": True, **result_dict(r), "error": ""}
        for i, r in enumerate(results)
    ]


def _invalid_row(line_number: int, token: Any, candidate: int, error: str) -> dict[str, Any]:
    return {"line": line_number, "token": token, "candidate": candidate, "valid": False,
            **dict.fromkeys(RESULT_KEYS, float("nan")), "error": error}


class _SceneSource:
    """Scenes by token from a directory of JSON files, one scene JSON file (other tokens are
    looked up next to it), or a scene store; found and cached as the NAVSIM reward does."""

    def __init__(self, path: Path):
        self._single: Scene | None = None
        self._location: dict[str, str] = {}
        if path.is_file() and path.suffix == ".json":
            self._single = load_scene_json(path)
            self._location = {"scene_dir": str(path.parent)}
        elif path.is_file():
            from nord_verl.scenes.store import SceneStore

            SceneStore.open(path)  # an unreadable store fails here, before any line is scored
            self._location = {"scene_store": str(path)}
        elif path.is_dir():
            self._location = {"scene_dir": str(path)}
        else:
            raise FileNotFoundError(f"{path}: SCENES is neither a directory of scene JSONs nor a scene store file")

    def get(self, token: str) -> Scene:
        if self._single is not None and self._single.token == token:
            return self._single
        return find_scene({"scene_token": token}, **self._location)


def _read_lines(path: Path) -> Iterator[tuple[int, Any]]:
    with path.open("r", encoding="utf-8") as f:
        for line_number, line in enumerate(f, start=1):
            if not line.strip():
                continue
            try:
                yield line_number, json.loads(line)
            except json.JSONDecodeError as error:
                raise ValueError(f"{path}:{line_number}: not valid JSON ({error})") from None


def _existing_rows(output: Path) -> tuple[set[int], list[dict[str, Any]]]:
    if not output.exists():
        return set(), []
    if output.suffix == ".csv":
        with output.open(newline="", encoding="utf-8") as f:
            rows = [_typed_csv_row(row) for row in csv.DictReader(f)]
    else:
        with output.open(encoding="utf-8") as f:
            rows = [json.loads(line) for line in f if line.strip()]
    return {int(row["line"]) for row in rows}, rows


def _typed_csv_row(row: dict[str, str]) -> dict[str, Any]:
    typed: dict[str, Any] = dict(row)
    typed["line"], typed["candidate"] = int(row["line"]), int(row["candidate"])
    typed["valid"] = row["valid"] == "True"
    for key in RESULT_KEYS:
        typed[key] = float(row[key])
    return typed


class _RowWriter:
    def __init__(self, path: Path, append: bool):
        path.parent.mkdir(parents=True, exist_ok=True)
        self._csv = path.suffix == ".csv"
        self._file = path.open("a" if append else "w", newline="" if self._csv else None, encoding="utf-8")
        if self._csv:
            self._writer = csv.DictWriter(self._file, fieldnames=COLUMNS)
            if not append:
                self._writer.writeheader()

    def write(self, row: dict[str, Any]) -> None:
        if self._csv:
            self._writer.writerow(row)
        else:  # JSON has no NaN: the sub-scores of an invalid row are null
            clean = {k: (None if isinstance(v, float) and np.isnan(v) else v) for k, v in row.items()}
            self._file.write(json.dumps(clean) + "\n")
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def _print_summary(rows: list[dict[str, Any]], output: Path) -> None:
    valid = [row for row in rows if row["valid"]]
    print(f"{len(valid)} valid / {len(rows)} candidates -> {output}", file=sys.stderr)
    if valid:
        means = {key: float(np.mean([row[key] for row in valid])) for key in RESULT_KEYS}
        print("  ".join(f"{key.upper() if key != 'pdm_score' else 'PDMS'} {means[key]:.4f}" for key in RESULT_KEYS))
    invalid = [row for row in rows if not row["valid"]]
    for row in invalid[:MAX_ERRORS_SHOWN]:
        print(f"invalid: line {row['line']} token {row['token']}: {row['error']}", file=sys.stderr)
    if len(invalid) > MAX_ERRORS_SHOWN:
        print(f"... and {len(invalid) - MAX_ERRORS_SHOWN} more invalid rows (column 'error' of {output})", file=sys.stderr)
