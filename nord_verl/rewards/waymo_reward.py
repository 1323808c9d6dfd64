"""``reward.custom_reward_function.path=pkg://nord_verl.rewards.waymo_reward``: the NoRD
WaymoE2E reward ``(r_f + r_l + normalised RFS) / 1.5`` of one 10-token response.

Keys: ``score, format, length, driving, num_tokens, rfs, rfs_normalized, ade_3s, ade_5s``.
"""

from nord_verl.rewards.nord_reward import benchmark_compute_score

compute_score = benchmark_compute_score("waymo_e2e")
