"""`nord-verl demo`: synthetic world, renderer, and a shortened end-to-end run."""

from __future__ import annotations

import argparse
import json
import math
import os

import numpy as np
import pytest
import torch

from nord_verl.demo.render import CAMERA_NAMES, COLOURS, CameraRig, render_cameras
from nord_verl.scenes import Scene
from nord_verl.scenes.synthetic import FAMILIES, make_scene
from nord_verl.vehicle import PACIFICA


def test_scenes_are_valid_and_deterministic():
    for i, family in enumerate(FAMILIES):
        first = make_scene(100 + i, family)
        again = make_scene(100 + i, family)
        assert json.dumps(first.record) == json.dumps(again.record)
        scene = Scene.from_json(first.record)
        assert first.record["format"] == "nord scene v1"
        assert len(first.record["pdm_closed"]) == 51
        assert first.expert.shape == (8, 3) and first.history.shape == (3, 3)
        # the expert starts at the ego: pdm_closed[0] is the ego rear axle
        ego = first.record["ego"]
        assert math.hypot(first.record["pdm_closed"][0][0] - ego["x"], first.record["pdm_closed"][0][1] - ego["y"]) < 1e-5
        assert scene.ego.vx == pytest.approx(first.velocity[0])


def test_expert_drives_well_and_constant_velocity_does_not_everywhere():
    from nord_verl.rewards.pdm import pdm_score

    def scores(family: str, seeds: range) -> tuple[float, float]:
        expert, constant = [], []
        for seed in seeds:
            synthetic = make_scene(seed, family)
            scene = Scene.from_json(synthetic.record)
            t = 0.5 * np.arange(1, 9)
            expert.append(pdm_score(scene, synthetic.expert).score)
            constant.append(pdm_score(scene, np.stack([synthetic.velocity[0] * t, 0 * t, 0 * t], axis=-1)).score)
        return float(np.mean(expert)), float(np.mean(constant))

    expert_all = [scores(family, range(7_000, 7_003))[0] for family in FAMILIES]
    assert np.mean(expert_all) > 0.9
    # driving straight on towards a stopped car or off a left bend must be punished
    for family in ("stopped_lead", "curve_left"):
        expert, constant = scores(family, range(7_100, 7_108))
        assert constant < expert - 0.25, family


def test_stopped_lead_expert_stops_behind_the_lead():
    synthetic = make_scene(11, "stopped_lead")
    lead = next(o for o in synthetic.record["objects"] if o["token"].endswith("0001"))
    ego = synthetic.record["ego"]
    c, s = math.cos(ego["heading"]), math.sin(ego["heading"])
    dx, dy = lead["boxes"][0][0] - ego["x"], lead["boxes"][0][1] - ego["y"]
    lead_rear_x = c * dx + s * dy - lead["boxes"][0][3] / 2
    assert synthetic.expert[-1, 0] + PACIFICA.front_length < lead_rear_x
    assert synthetic.expert[-1, 0] > 0


def test_cameras_show_road_and_lead_vehicle():
    rig = CameraRig()
    follow = render_cameras(make_scene(3, "stopped_lead").record, rig)
    assert set(follow) == set(CAMERA_NAMES)
    front = np.asarray(follow["front"]).astype(int)
    assert front.shape == (rig.height, rig.width, 3)
    near_road = front[-3:, rig.width // 2]  # straight ahead, just in front of the bonnet
    assert np.abs(near_road - np.array(COLOURS["road"])).max() < 20
    red = (front[..., 0] > 120) & (front[..., 1] < 80) & (front[..., 2] < 80)
    assert red.sum() > 0, "the stopped lead vehicle must be visible in the front camera"
    side = np.asarray(follow["front_right"]).astype(int)
    assert not np.array_equal(side, front)


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory):
    from nord_verl.demo.pipeline import DemoConfig, ModelConfig, run_demo
    from nord_verl.demo.train import RLConfig, SFTConfig
    from nord_verl.demo.world import WorldSizes

    config = DemoConfig(
        out=str(tmp_path_factory.mktemp("demo")),
        world=WorldSizes(sft=16, rl=8, eval=8),
        codebook_vocab=64,
        model=ModelConfig(hidden_size=64, num_layers=1),
        sft=SFTConfig(steps=60, batch_size=8, lr=3e-3),
        rl=RLConfig(steps=2, prompts_per_step=2, group_size=8, mini_batches=2, lr=1e-3),
        progress=False,
    )
    return config, run_demo(config)


def test_quick_demo_writes_every_artifact(quick_run):
    config, summary = quick_run
    for name in ("report", "sft_loss", "rl_reward", "group_stats", "pdms", "cameras", "summary"):
        path = summary.artifacts[name]
        assert path and os.path.getsize(path) > 0, name
    record = json.loads(open(summary.artifacts["summary"]).read())
    assert set(record["rl_logs"]) == {"grpo", "dr_grpo"}
    report = open(summary.artifacts["report"]).read()
    for row in ("constant velocity", "expert via codebook", "SFT + GRPO", "SFT + Dr. GRPO"):
        assert f"| {row} |" in report
    for checkpoint in ("base", "nord", "sft", "grpo", "dr_grpo"):
        assert os.path.isfile(f"{config.out}/model/{checkpoint}/config.json"), checkpoint
    samples = open(f"{config.out}/data/samples.jsonl").read().splitlines()
    assert len(samples) == 32
    assert (summary.evals["expert"].pdms > 0.9) and (summary.evals["expert via codebook"].pdms > 0.8)


def test_quick_demo_rewards_in_range_and_sft_learns(quick_run):
    _, summary = quick_run
    losses = summary.sft_losses
    assert np.mean(losses[-5:]) < 0.8 * losses[0]
    for logs in summary.rl_logs.values():
        assert len(logs) == 2
        for log in logs:
            assert 0.0 <= log.reward_mean <= 1.0 and 0.0 <= log.driving_mean <= 1.0
            assert all(0.0 <= m <= 1.0 for m in log.group_means)
            assert all(0.0 <= s <= 1.0 for s in log.group_stds)
            assert math.isfinite(log.pg_loss) and math.isfinite(log.ppo_kl)
    for result in summary.evals.values():
        for key, value in result.row().items():
            assert 0.0 <= value <= 1.0, key


def test_quick_demo_rl_changes_the_policy(quick_run):
    _, summary = quick_run
    for name, change in summary.policy_change.items():
        # the SFT model must already give groups with unequal rewards, else RL has no signal
        assert max(s for log in summary.rl_logs[name] for s in log.group_stds) > 0.0, name
        assert change > 0.0, name


def test_advantages_come_from_verl_registry():
    import verl  # noqa: F401  loads the nord_verl plugin registrations

    from nord_verl.demo.train import ALGORITHMS, compute_advantages

    scores = torch.tensor([1.0, 0.0, 0.5, 0.5, 0.2, 0.4])
    rewards = torch.zeros(6, 3)
    rewards[:, -1] = scores
    mask = torch.ones(6, 3)
    index = np.array(["a", "a", "b", "b", "c", "c"], dtype=object)
    dr = compute_advantages(ALGORITHMS["dr_grpo"], rewards, mask, index)
    torch.testing.assert_close(dr[:, 0], torch.tensor([0.5, -0.5, 0.0, 0.0, -0.1, 0.1]))
    grpo = compute_advantages(ALGORITHMS["grpo"], rewards, mask, index)
    std_ab = torch.tensor([1.0, 0.0]).std()
    torch.testing.assert_close(grpo[0, 0], 0.5 / (std_ab + 1e-6))
    # the difficulty bias: a low-variance group gets the same advantage size as a high-variance one
    torch.testing.assert_close(grpo[4, 0].abs(), grpo[0, 0].abs(), atol=1e-4, rtol=1e-4)


def test_cli_help_explains_every_option():
    from nord_verl.demo import cli

    parser = argparse.ArgumentParser()
    cli.add_arguments(parser)
    for action in parser._actions:
        if action.option_strings and action.dest != "help":
            assert action.help, action.dest
    args = parser.parse_args(["--quick", "--rl-steps", "3"])
    config = cli.config_from_args(args)
    assert config.rl.steps == 3 and config.world.sft == cli.QUICK["sft_scenes"]


def test_bad_settings_name_the_field():
    from nord_verl.demo.train import RLConfig, SFTConfig
    from nord_verl.demo.world import WorldSizes

    with pytest.raises(ValueError, match="RLConfig.group_size"):
        RLConfig(group_size=1)
    with pytest.raises(ValueError, match="mini_batches"):
        RLConfig(prompts_per_step=3, group_size=3, mini_batches=2)
    with pytest.raises(ValueError, match="SFTConfig.steps"):
        SFTConfig(steps=0)
    with pytest.raises(ValueError, match="WorldSizes.eval"):
        WorldSizes(eval=0)
    with pytest.raises(ValueError, match="family"):
        make_scene(0, "roundabout")


def test_demo_is_a_nord_verl_command(capsys):
    from nord_verl.cli import main

    with pytest.raises(SystemExit) as exit_info:
        main(["demo", "--help"])
    assert exit_info.value.code == 0
    assert "--rl-steps" in capsys.readouterr().out
