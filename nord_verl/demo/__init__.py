"""``nord-verl demo``: the NoRD pipeline in miniature on CPU (docs/demo.md).

Modules: :mod:`~nord_verl.demo.world` (synthetic scenes, camera JPEGs, driving samples on
disk), :mod:`~nord_verl.demo.render` (three pinhole camera views), :mod:`~nord_verl.demo.policy`
(prompt tensors, log-probs, sampling), :mod:`~nord_verl.demo.train` (SFT and the GRPO /
Dr. GRPO loop on verl's registry functions), :mod:`~nord_verl.demo.evaluate` (PDMS tables),
:mod:`~nord_verl.demo.report` (Markdown and plots), :mod:`~nord_verl.demo.pipeline`
(``run_demo``) and :mod:`~nord_verl.demo.cli` (the command).
"""
