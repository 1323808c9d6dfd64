"""Read verl's generation dumps (``trainer.rollout_data_dir`` / ``trainer.validation_data_dir``) into arrays.

verl 0.9.1 writes one ``{global_step}.jsonl`` per dump (``RayPPOTrainer._write_generations``,
the V1 trainer's ``PPOTrainer._write_generations``); each line holds ``input``, ``output``,
``gts`` (the ground truth), ``score`` (the summed token-level reward), ``step`` and, from the
V1 trainer, ``uid`` = ``"{prompt uuid}_{session}_{output index}"``; validation dumps add every
``reward_extra_info`` key (e.g. ``pdm_score``). A group is the responses of one prompt: the
uuid part of ``uid``, or — for dumps without ``uid`` (the legacy trainer) — the identical
``(input, gts)`` pair within the step. A multi-output session keeps only its last output, as
verl's GRPO does. The *scene* of a group (its identity across steps, where uuids change) is
its ground truth, or its prompt text when the ground truth is null.
"""

from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from tqdm.auto import tqdm

from nord_verl.eval.dumps import canonical, dump_files, read_jsonl, uid_parts

SCENE_KEYS = ("auto", "gts", "input")


@dataclass(frozen=True)
class RolloutTable:
    """One row per response (after keeping the last output of each session)."""

    step: np.ndarray  # [R] int64 global step of the dump
    group: np.ndarray  # [R] int64 dense group id, unique across steps
    scene: np.ndarray  # [R] int64 dense scene id, stable across steps
    reward: np.ndarray  # [R] float64 the analysed field
    scene_names: list[str]  # [S] readable scene key (ground truth or a prompt digest)

    def __len__(self) -> int:
        return int(self.step.shape[0])


def _scene_name(record: dict, scene_key: str) -> str:
    gts = record.get("gts")
    if scene_key == "gts" or (scene_key == "auto" and gts is not None):
        if gts is None:
            raise ValueError("a record has gts = null; use --scene-key input")
        text = gts if isinstance(gts, str) else json.dumps(gts, sort_keys=True)
    else:
        text = str(record.get("input", ""))
    if len(text) <= 64:
        return text
    return "sha1:" + hashlib.sha1(text.encode()).hexdigest()[:16]


def read_rollouts(
    directory: str | Path,
    field: str = "score",
    scene_key: str = "auto",
    steps: tuple[int, int] | None = None,
    progress: bool = True,
) -> RolloutTable:
    """All responses of the dumps in ``directory`` (optionally only steps in ``[lo, hi]``)."""
    if scene_key not in SCENE_KEYS:
        raise ValueError(f"scene_key must be one of {SCENE_KEYS}, got {scene_key!r}")
    files = dump_files(directory, config_key="trainer.rollout_data_dir")
    if steps is not None:
        files = [(s, p) for s, p in files if steps[0] <= s <= steps[1]]
        if not files:
            raise ValueError(f"{directory}: no dump with a step in [{steps[0]}, {steps[1]}]")
    rows_step, rows_group, rows_scene, rows_reward = [], [], [], []
    group_ids: dict[tuple[int, str], int] = {}
    scene_ids: dict[str, int] = {}
    for step, path in tqdm(files, desc="reading dumps", disable=not progress):
        last_output: dict[str, tuple[int, int]] = {}  # session -> (output index, row)
        step_rows: list[tuple[str, str, float] | None] = []
        for line_no, record in read_jsonl(path):
            if field not in record:
                raise ValueError(f"{path}:{line_no}: no field {field!r} (fields: {sorted(record)})")
            value = record[field]
            if isinstance(value, bool) or not isinstance(value, (int, float)):
                raise ValueError(f"{path}:{line_no}: field {field!r} = {value!r} is not a number")
            if "uid" in record:
                prompt, session, index = uid_parts(str(record["uid"]))
            else:
                prompt = "legacy:" + canonical([record.get("input"), record.get("gts")])
                session, index = f"{prompt}#{line_no}", 0
            row = len(step_rows)
            previous = last_output.get(session)
            if previous is not None and previous[0] >= index:
                continue
            if previous is not None:
                step_rows[previous[1]] = None  # an earlier output of the same session
            last_output[session] = (index, row)
            step_rows.append((prompt, _scene_name(record, scene_key), float(value)))
        for entry in step_rows:
            if entry is None:
                continue
            prompt, scene, value = entry
            rows_step.append(step)
            rows_group.append(group_ids.setdefault((step, prompt), len(group_ids)))
            rows_scene.append(scene_ids.setdefault(scene, len(scene_ids)))
            rows_reward.append(value)
    if not rows_step:
        raise ValueError(f"{directory}: the dumps hold no responses")
    return RolloutTable(
        step=np.asarray(rows_step, dtype=np.int64),
        group=np.asarray(rows_group, dtype=np.int64),
        scene=np.asarray(rows_scene, dtype=np.int64),
        reward=np.asarray(rows_reward, dtype=np.float64),
        scene_names=list(scene_ids),
    )
