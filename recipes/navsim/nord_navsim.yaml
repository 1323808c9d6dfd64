# NoRD RL post-training on NAVSIM with verl (paper §4 "Implementation" and Supp. "RL Finetuning").
# Extends verl's ppo_trainer.yaml; every key here overrides or adds to it.
# Launch: recipes/navsim/run_nord_navsim.sh (or python3 -m verl.trainer.main_ppo
#   --config-path $PWD/recipes/navsim --config-name nord_navsim [overrides]; Hydra resolves a relative path against verl's package).
# Switch Dr. GRPO -> GRPO (std-normalised advantages) with algorithm.adv_estimator=grpo.

hydra:
  # Find verl's own configs (ppo_trainer and its component folders) inside the installed package.
  searchpath:
    - pkg://verl.trainer.config

# Configs this one extends, in merge order.
defaults:
  # verl's PPO trainer config.
  - ppo_trainer
  # The NoRD navsim settings (recipe/nord_navsim.yaml): every key of the method, commented.
  - recipe@_global_: nord_navsim
  # Keys given here are applied last and win.
  - _self_
