"""Difficulty-bias analysis on synthetic dumps written by verl's own dump writer."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pytest

from nord_verl.analysis.difficulty import group_stats, polarisation, tertile_improvement
from nord_verl.analysis.rollouts import read_rollouts


def write_dump(directory: Path, step: int, groups: dict[str, list[float]], with_uid: bool = True,
               extra: dict[str, list] | None = None) -> None:
    """One ``{step}.jsonl`` through verl's ``RayPPOTrainer._write_generations`` (the V1 trainer writes
    the same lines and adds ``uid`` = ``{uuid}_{session}_{index}`` via reward_extra_infos_dict)."""
    from verl.trainer.ppo.ray_trainer import RayPPOTrainer

    inputs, outputs, gts, scores, uids = [], [], [], [], []
    for g, (scene, rewards) in enumerate(groups.items()):
        for i, reward in enumerate(rewards):
            inputs.append(f"user\nprompt of {scene}\nassistant\n")
            outputs.append("TRAJ_0001 " * 8)
            gts.append(scene)
            scores.append(reward)
            uids.append(f"{step:04d}aaaa-{g:04d}-uuid_{i}_0")
    infos = {"uid": uids} if with_uid else {}
    infos.update(extra or {})
    RayPPOTrainer._write_generations(inputs, outputs, gts, scores, infos, str(directory), step)


def test_group_mean_and_sample_std_by_hand(tmp_path: Path) -> None:
    write_dump(tmp_path, 3, {"easy": [1.0, 1.0, 1.0, 1.0], "mid": [0.0, 1.0, 0.0, 1.0], "hard": [0.0, 0.0, 0.0, 0.2]})
    stats = group_stats(read_rollouts(tmp_path, progress=False))
    by_mean = dict(zip(np.round(stats.mean, 6), stats.std))
    assert by_mean[1.0] == 0.0
    assert by_mean[0.5] == pytest.approx(np.sqrt(1 / 3))  # ddof = 1: sum of squares 1 over 3
    assert by_mean[0.05] == pytest.approx(np.std([0, 0, 0, 0.2], ddof=1))
    assert set(stats.size) == {4} and set(stats.step) == {3}

    summary = polarisation(stats, bins=4)
    assert summary["count"] == [1, 0, 1, 1]  # 0.05 | 0.5 | 1.0 (top edge goes into the last bin)
    regions = summary["regions"]
    assert regions["mean<=0.15"]["fraction"] == pytest.approx(1 / 3)
    assert regions["0.2<=mean<=0.65"]["mean_std"] == pytest.approx(np.sqrt(1 / 3))
    assert regions["mean>=0.8"]["mean_std"] == 0.0
    assert summary["corr_mean_std"] > 0.9  # the intermediate group varies most


def test_legacy_dumps_without_uid_group_by_prompt(tmp_path: Path) -> None:
    write_dump(tmp_path, 1, {"a": [0.2, 0.4], "b": [1.0, 0.0, 0.5]}, with_uid=False)
    table = read_rollouts(tmp_path, progress=False)
    stats = group_stats(table)
    assert sorted(stats.size.tolist()) == [2, 3]
    assert sorted(np.round(stats.mean, 6).tolist()) == [0.3, 0.5]
    assert sorted(table.scene_names) == ["a", "b"]


def test_multi_output_session_keeps_its_last_output(tmp_path: Path) -> None:
    lines = [
        {"input": "p", "output": "x", "gts": "s", "score": 0.0, "step": 5, "uid": "u-1_0_0"},
        {"input": "p", "output": "y", "gts": "s", "score": 1.0, "step": 5, "uid": "u-1_0_1"},
        {"input": "p", "output": "z", "gts": "s", "score": 0.5, "step": 5, "uid": "u-1_1_0"},
    ]
    (tmp_path / "5.jsonl").write_text("".join(json.dumps(line) + "\n" for line in lines))
    table = read_rollouts(tmp_path, progress=False)
    assert sorted(table.reward.tolist()) == [0.5, 1.0]
    assert len(set(table.group.tolist())) == 1


def test_validation_dump_extra_field(tmp_path: Path) -> None:
    write_dump(tmp_path, 0, {"a": [0.9, 0.7]}, extra={"pdm_score": [0.8, 0.4]})
    table = read_rollouts(tmp_path, field="pdm_score", progress=False)
    assert table.reward.tolist() == [0.8, 0.4]
    with pytest.raises(ValueError, match=r"0\.jsonl:1: no field 'nc'"):
        read_rollouts(tmp_path, field="nc", progress=False)


def test_tertile_improvement_by_hand(tmp_path: Path) -> None:
    # Nine scenes; before-step std grows with the scene index, so tertiles are {0,1,2}, {3,4,5}, {6,7,8}.
    before, after = {}, {}
    for s in range(9):
        spread = 0.02 * s
        mean = 0.5
        before[f"scene{s}"] = [mean - spread, mean + spread] * 4
        delta = (-0.1, 0.05, 0.2)[s // 3]
        after[f"scene{s}"] = [mean + delta] * 8
    write_dump(tmp_path, 1, before)
    write_dump(tmp_path, 2, {"unmatched": [0.0] * 8})
    write_dump(tmp_path, 9, after)
    stats = group_stats(read_rollouts(tmp_path, progress=False))
    result = tertile_improvement(stats, (1, 1), (9, 9))
    assert result["scenes"] == 9
    tertiles = result["tertiles"]
    assert [tertiles[n]["scenes"] for n in ("low", "medium", "high")] == [3, 3, 3]
    assert tertiles["low"]["mean_delta"] == pytest.approx(-0.1)
    assert tertiles["medium"]["mean_delta"] == pytest.approx(0.05)
    assert tertiles["high"]["mean_delta"] == pytest.approx(0.2)
    assert tertiles["low"]["fraction_worse"] == 1.0 and tertiles["high"]["fraction_improved"] == 1.0


def polarised_run(directory: Path, steps: int = 8, scenes: int = 60, seed: int = 0) -> None:
    """A GRPO-like run: easy scenes near 1 with low variance, hard ones in the middle that improve."""
    rng = np.random.default_rng(seed)
    difficulty = rng.uniform(size=scenes)
    for step in range(1, steps + 1):
        groups = {}
        for s in range(scenes):
            p = np.clip(1.0 - difficulty[s] + 0.03 * step * (difficulty[s] > 0.4), 0, 1)
            groups[f"tok{s:03d}"] = (rng.uniform(size=8) < p).astype(float).tolist()
        write_dump(directory, step, groups)


def cli_args(module, argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser()
    module.add_arguments(parser)
    for action in parser._actions:
        assert action.help, action.dest
    return parser.parse_args(argv)


def test_cli_writes_json_and_plots(tmp_path: Path) -> None:
    from nord_verl.analysis import cli

    dumps = tmp_path / "rollouts"
    polarised_run(dumps)
    out = tmp_path / "out"
    args = cli_args(cli, [str(dumps), "--out", str(out), "--no-progress", "--label", "synthetic"])
    assert cli.main(args) == 0
    summary = json.loads((out / "difficulty.json").read_text())
    assert summary["responses"] == 8 * 60 * 8 and summary["groups"] == 8 * 60 and summary["scenes"] == 60
    assert summary["group_size"] == {"min": 8, "max": 8}
    assert summary["evolution"]["steps"] == list(range(1, 9))
    assert summary["tertile_improvement"]["before_steps"] == [1, 2]
    assert summary["tertile_improvement"]["after_steps"] == [7, 8]
    assert summary["tertile_improvement"]["scenes"] == 60
    density = np.asarray(summary["evolution"]["density"])
    np.testing.assert_allclose(density.sum(axis=1), 1.0)
    assert summary["evolution"]["mean_group_mean"][-1] > summary["evolution"]["mean_group_mean"][0]
    for name in ("polarisation.png", "group_mean_evolution.png", "tertile_improvement.png"):
        data = (out / name).read_bytes()
        assert data[:8] == b"\x89PNG\r\n\x1a\n" and len(data) > 5000, name


def test_two_runs_are_compared(tmp_path: Path) -> None:
    from nord_verl.analysis import cli

    polarised_run(tmp_path / "grpo" / "rollouts", steps=4, scenes=30, seed=1)
    polarised_run(tmp_path / "dr_grpo" / "rollouts", steps=4, scenes=30, seed=2)
    out = tmp_path / "cmp"
    args = cli_args(cli, [str(tmp_path / "grpo" / "rollouts"), str(tmp_path / "dr_grpo" / "rollouts"),
                          "--label", "GRPO", "Dr. GRPO", "--out", str(out), "--no-progress"])
    assert cli.main(args) == 0
    comparison = json.loads((out / "comparison.json").read_text())
    assert sorted(comparison) == ["Dr. GRPO", "GRPO"]
    for label in comparison:
        own = json.loads((out / label / "difficulty.json").read_text())
        assert comparison[label]["mean_reward"] == own["evolution"]["mean_group_mean"]
        assert set(comparison[label]["tertile_mean_delta"]) == {"low", "medium", "high"}
    assert (out / "comparison.png").read_bytes()[:4] == b"\x89PNG"
    with pytest.raises(ValueError, match="2 names for 1"):  # bad input: nord-verl exits with status 2
        cli.main(cli_args(cli, [str(tmp_path / "grpo" / "rollouts"), "--label", "a", "b"]))
    with pytest.raises(ValueError, match="must differ"):
        cli.main(cli_args(cli, [str(tmp_path / "grpo" / "rollouts")] * 2))
    with pytest.raises(ValueError, match="LO must be below HI"):
        cli.main(cli_args(cli, [str(tmp_path / "grpo" / "rollouts"), "--range", "1", "0"]))


def test_bad_input_is_named(tmp_path: Path) -> None:
    with pytest.raises(FileNotFoundError, match="not a directory"):
        read_rollouts(tmp_path / "missing", progress=False)
    with pytest.raises(FileNotFoundError, match="no '<step>.jsonl' dumps"):
        read_rollouts(tmp_path, progress=False)
    (tmp_path / "4.jsonl").write_text('{"input": "p", "gts": "s", "score": "high", "step": 4}\n')
    with pytest.raises(ValueError, match=r"4\.jsonl:1: field 'score' = 'high' is not a number"):
        read_rollouts(tmp_path, progress=False)
    (tmp_path / "4.jsonl").write_text("{not json\n")
    with pytest.raises(ValueError, match=r"4\.jsonl:1: not valid JSON"):
        read_rollouts(tmp_path, progress=False)
    (tmp_path / "4.jsonl").write_text('["input", "output"]\n')
    with pytest.raises(ValueError, match=r"4\.jsonl:1: expected a JSON object, got list"):
        read_rollouts(tmp_path, progress=False)


def test_reward_components_are_recovered_from_a_rollout_dump(tmp_path):
    """verl's training dumps hold the answer and r; r_f, r_l follow from the text, r_d = 1.5 r - r_f - r_l."""
    from nord_verl.analysis.reward_curves import reward_curves
    from nord_verl.trajectory.tokens import format_tokens

    dumps = tmp_path / "rollouts"
    dumps.mkdir()
    answers = [
        format_tokens(list(range(8))),  # well formed, 8 tokens
        format_tokens(list(range(3))),  # well formed, wrong length
        "TRAJ_0001 go",  # malformed
        format_tokens([1, 2, 3, 4, 5, 6, 7, 9999]),  # id beyond a 128-token vocabulary: malformed, 7 valid tokens
    ]
    driving = [0.8, 0.0, 0.0, 0.0]  # r_d of each answer (0 unless the length is right)
    scores = []
    for text, r_d in zip(answers, driving):
        r_f = 0.25 if text != "TRAJ_0001 go" and "9999" not in text else 0.0
        r_l = 0.25 if text == answers[0] else 0.0
        scores.append((r_f + r_l + r_d) / 1.5)
    (dumps / "3.jsonl").write_text("".join(json.dumps({"input": "p", "output": t, "gts": "g", "score": s, "step": 3, "uid": f"u_0_{i}"}) + "\n"
                                           for i, (t, s) in enumerate(zip(answers, scores))))
    [row] = reward_curves(dumps, "navsim", vocab_size=128, progress=False)
    assert row.step == 3 and row.responses == 4
    assert row.format_rate == 0.5 and row.length_rate == 0.25
    assert row.driving == pytest.approx(0.8 / 4, abs=1e-12)
    assert row.reward == pytest.approx(sum(scores) / 4, abs=1e-15)
