"""Checkpoints as safetensors (never pickle) with their JSON config beside them.

A checkpoint is a folder ``DIR`` holding ``<name>.safetensors`` (the tensors) and
``<name>.json`` (the config that rebuilds the module, plus free-form metadata). Loading
checks that every tensor of the module is present with the same shape and names the file
and the first mismatches otherwise.
"""
from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import torch
from safetensors import SafetensorError
from safetensors.torch import load_file, save_file

from dexvitac_lib.errors import ConfigError


def save_checkpoint(tensors: dict[str, torch.Tensor], folder: str | Path, name: str, config: dict[str, Any]) -> Path:
    """Write ``folder/<name>.safetensors`` and ``folder/<name>.json`` atomically; returns the folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    st, js = folder / f"{name}.safetensors", folder / f"{name}.json"
    tmp_st, tmp_js = st.with_suffix(".safetensors.tmp"), js.with_suffix(".json.tmp")
    save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, str(tmp_st))
    tmp_js.write_text(json.dumps(config, indent=2, sort_keys=True))
    tmp_st.replace(st)
    tmp_js.replace(js)
    return folder


def load_checkpoint(folder: str | Path, name: str) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Read ``folder/<name>.{safetensors,json}``; a clear ConfigError naming the file otherwise."""
    folder = Path(folder)
    st, js = folder / f"{name}.safetensors", folder / f"{name}.json"
    for p in (st, js):
        if not p.is_file():
            raise ConfigError(f"{p}: checkpoint file not found")
    try:
        config = json.loads(js.read_text())
    except ValueError as exc:
        raise ConfigError(f"{js}: checkpoint config is not valid JSON ({exc})") from None
    try:
        tensors = load_file(str(st))
    except (SafetensorError, OSError, ValueError) as exc:
        raise ConfigError(f"{st}: not a readable safetensors checkpoint ({exc})") from None
    return tensors, config


def load_into(module: torch.nn.Module, tensors: dict[str, torch.Tensor], source: str | Path) -> None:
    """``module.load_state_dict(tensors)``, refusing missing, unexpected or mis-shaped tensors by name."""
    own = module.state_dict()
    missing = sorted(set(own) - set(tensors))
    extra = sorted(set(tensors) - set(own))
    shaped = sorted(k for k in set(own) & set(tensors) if tuple(own[k].shape) != tuple(tensors[k].shape))
    if missing or extra or shaped:
        parts = []
        if missing:
            parts.append(f"missing {missing[:3]}")
        if extra:
            parts.append(f"unexpected {extra[:3]}")
        if shaped:
            k = shaped[0]
            parts.append(f"shape of {k}: {tuple(tensors[k].shape)} in the file vs {tuple(own[k].shape)} in the model")
        raise ConfigError(f"{source}: checkpoint does not match the model ({'; '.join(parts)})")
    module.load_state_dict(tensors)
