"""``reward.custom_reward_function.path=pkg://nord_verl.rewards.navsim_reward``: the NoRD
NAVSIM reward ``(r_f + r_l + PDMS) / 1.5`` of one 8-token response.

Keys: ``score, format, length, driving, num_tokens, pdm_score, nc, dac, ddc, ttc, ep, comfort``.
"""

from nord_verl.rewards.nord_reward import benchmark_compute_score

compute_score = benchmark_compute_score("navsim")
