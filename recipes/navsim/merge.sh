#!/usr/bin/env bash
# Turn one verl FSDP checkpoint step into a Hugging Face checkpoint (model + tokenizer + processor)
# and read back its codebook record (recipes/common.sh: merge_checkpoint).
#
#   bash recipes/navsim/merge.sh ~/checkpoints/nord/navsim_sft/global_step_450
#   bash recipes/navsim/merge.sh ~/checkpoints/nord/navsim_dr_grpo/global_step_160/actor ~/models/nord_navsim_rl
#
# SFT checkpoints keep the weights directly in global_step_N/; RL checkpoints in global_step_N/actor/.
set -xeuo pipefail

RECIPE_DIR=$(cd "$(dirname "${BASH_SOURCE[0]}")" && pwd)
# shellcheck source=../common.sh
source "$RECIPE_DIR/../common.sh"

merge_checkpoint "$@"
