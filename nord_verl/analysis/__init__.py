"""Difficulty-bias statistics from verl rollout dumps (NoRD §3, Supp. "Comparison between GRPO and Dr. GRPO")."""
