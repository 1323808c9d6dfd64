"""Every change the CPU backend makes to code it does not own, in one place (verl 0.9.1, torch 2.14).

Each is installed only by :func:`nord_verl.cpu_backend.activate` (``VERL_PLATFORM=cpu``), is
idempotent, and names the code it answers. ``tests/test_cpu_backend.py`` fails loudly when a
name patched here disappears, so a verl upgrade cannot silently skip one.

1. **Backend string** — verl builds ``f"cpu:gloo,{device}:{backend}"``
   (``verl/utils/distributed.py``: ``initialize_global_process_group`` for torchrun / the SFT
   trainer, ``initialize_global_process_group_ray`` for Ray workers). On the CPU platform that is
   ``cpu:gloo,cpu:gloo``, which torch refuses ("Duplicate device type cpu"). The wrapper of
   ``torch.distributed.init_process_group`` collapses repeated identical ``device:backend`` pairs.

2. **3-D position ids of equal-length sequences** — the V1 trainer moves Qwen2.5-VL's
   ``position_ids`` ([4, L] per sequence) as jagged nested tensors. Built from sequences of one
   common length, torch marks them ragged at dim 1 (``torch.nested.as_nested_tensor``), and
   ``verl/utils/tensordict_utils.py:maybe_fix_3d_position_ids`` then sets ``_ragged_idx = 2``
   unconditionally (its fix for a tensordict pickling bug), so the next ``unbind`` of the
   mini-batch iterator fails ("split_with_sizes expects split_sizes to sum exactly to ...").
   This is not CPU-specific: a GPU run fails the same way on a mini-batch whose sequences all
   have one length (docs/cpu_training.md has the reproducer). The replacement below re-lays such
   a tensor out ragged at dim 2 and otherwise does what verl's does.
"""

from __future__ import annotations

import functools
import importlib
import sys
from typing import Any, Callable

import torch
import torch.distributed

# Where verl defines maybe_fix_3d_position_ids, and the modules that import it by name. They are
# imported after `import verl` has run this plugin, so replacing the definition reaches them; one
# that is already loaded is patched in place.
POSITION_FIX_HOME = "verl.utils.tensordict_utils"
POSITION_FIX_USERS: tuple[str, ...] = ("verl.workers.engine_workers", "verl.workers.engine.base")
POSITION_FIX_NAME = "maybe_fix_3d_position_ids"

_MARK = "__nord_verl_cpu__"


def dedupe_backend(backend: Any) -> Any:
    """``"cpu:gloo,cpu:gloo"`` -> ``"cpu:gloo"``; anything else is returned as it is."""
    if not isinstance(backend, str) or "," not in backend:
        return backend
    unique = list(dict.fromkeys(part.strip() for part in backend.split(",") if part.strip()))
    devices = [pair.split(":", 1)[0] for pair in unique]
    if len(set(devices)) != len(devices):
        # Two different backends for one device: a real conflict, for torch to report.
        return backend
    return ",".join(unique)


def _deduping(init_process_group: Callable) -> Callable:
    @functools.wraps(init_process_group)
    def init_process_group_deduped(*args: Any, **kwargs: Any) -> Any:
        if args:
            args = (dedupe_backend(args[0]), *args[1:])
        if "backend" in kwargs:
            kwargs["backend"] = dedupe_backend(kwargs["backend"])
        return init_process_group(*args, **kwargs)

    setattr(init_process_group_deduped, _MARK, True)
    return init_process_group_deduped


def ragged_at_last_dim(position_ids: torch.Tensor) -> torch.Tensor:
    """A jagged ``[B, 4, j]`` nested tensor whose ragged dim is the sequence (last) dim.

    verl's position ids are ragged along the sequence. A tensor laid out ragged at dim 1 (what
    torch builds when every sequence has the same length: values ``[B * 4, L]``, offsets ``4 k``)
    is rebuilt; one already laid out along the sequence (values ``[4, sum L]``) only gets its
    ``_ragged_idx`` back, as verl's own fix does.
    """
    values, offsets = position_ids._values, position_ids._offsets
    laid_out_at_dim_1 = values.dim() == 2 and int(offsets[-1]) == values.shape[0] != values.shape[1]
    if not laid_out_at_dim_1:
        position_ids._ragged_idx = 2
        return position_ids
    rows = [values[int(start):int(end)] for start, end in zip(offsets[:-1], offsets[1:])]  # each [4, L]
    lengths = torch.tensor([row.shape[1] for row in rows], dtype=torch.long)
    rebuilt_offsets = torch.zeros(len(rows) + 1, dtype=torch.long)
    torch.cumsum(lengths, dim=0, out=rebuilt_offsets[1:])
    return torch.nested.nested_tensor_from_jagged(torch.cat(rows, dim=1), offsets=rebuilt_offsets, jagged_dim=2)


def maybe_fix_3d_position_ids(data: Any) -> None:
    """Drop-in for verl's ``maybe_fix_3d_position_ids`` that also handles equal-length batches."""
    if "position_ids" in data.keys():
        position_ids = data["position_ids"]
        if position_ids.dim() == 3 and position_ids.is_nested:
            data["position_ids"] = ragged_at_last_dim(position_ids)


setattr(maybe_fix_3d_position_ids, _MARK, True)


def install() -> None:
    """Install both workarounds in this process (idempotent)."""
    if not getattr(torch.distributed.init_process_group, _MARK, False):
        torch.distributed.init_process_group = _deduping(torch.distributed.init_process_group)
    home = importlib.import_module(POSITION_FIX_HOME)
    if not hasattr(home, POSITION_FIX_NAME):
        raise AttributeError(f"nord_verl CPU backend: {POSITION_FIX_HOME}.{POSITION_FIX_NAME} is gone; this verl is not 0.9.1")
    setattr(home, POSITION_FIX_NAME, maybe_fix_3d_position_ids)
    for module_name in POSITION_FIX_USERS:
        if module_name in sys.modules:
            setattr(sys.modules[module_name], POSITION_FIX_NAME, maybe_fix_3d_position_ids)
