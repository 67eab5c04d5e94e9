"""The policy checkpoint on disk: weights in safetensors, everything else in JSON.

A checkpoint is a folder (LeRobot's `model.safetensors` + `config.json` shape):

  model.safetensors   the model's tensors (no code: safetensors holds only arrays)
  policy.json         format, the PolicySpec (model config, normalisation, instruction
                      embeddings, frozen visual encoder), the training step and config
                      digest, and `interface`: what a robot must send and gets back
                      (observation keys with shapes and dtypes, cameras with resolution,
                      action dimension and its dataset key, fps, chunk, frame stack,
                      instructions, collage version, training data fingerprints)

`policy.json` is written last, so a folder that has it is complete. Loading never
unpickles: the legacy `policy.pt` (a torch pickle, `collage-policy/1`) is refused with
the one-time conversion command (`collage policy upgrade`), the only place that reads one.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from collage.atomic import atomic_dir, atomic_file, write_json
from collage.errors import UserError

FORMAT = "collage-policy/2"
LEGACY_FORMAT = "collage-policy/1"
WEIGHTS_FILE = "model.safetensors"
SPEC_FILE = "policy.json"
LEGACY_FILE = "policy.pt"


@dataclass
class Checkpoint:
    """A loaded checkpoint: `policy` (PolicySpec.to_dict()), `model` (state dict), the
    step it was taken at, its configuration digest and the robot interface."""

    policy: dict[str, Any]
    model: dict[str, torch.Tensor]
    step: int
    config_digest: str
    interface: dict[str, Any]
    path: Path


def is_checkpoint(folder: Path) -> bool:
    return (folder / SPEC_FILE).is_file()


def save_checkpoint(
    folder: str | Path,
    policy: Mapping[str, Any],
    state: Mapping[str, torch.Tensor],
    *,
    step: int,
    config_digest: str,
    interface: Mapping[str, Any],
) -> Path:
    """Write `folder/model.safetensors`, then `folder/policy.json` (each atomically; the
    JSON last, so its presence means complete). Same inputs, same bytes."""
    from safetensors.torch import save as st_save

    out = Path(folder)
    out.mkdir(parents=True, exist_ok=True)
    tensors = {k: v.detach().cpu().contiguous() for k, v in state.items()}
    blob = st_save(tensors, metadata={"format": FORMAT})
    with atomic_file(out / WEIGHTS_FILE, overwrite=True) as tmp:
        tmp.write_bytes(blob)
    doc = {
        "format": FORMAT,
        "step": int(step),
        "config_digest": config_digest,
        "interface": dict(interface),
        "policy": dict(policy),
    }
    write_json(out / SPEC_FILE, doc, overwrite=True, indent=1)
    return out


def checkpoint_folder(path: str | Path) -> Path:
    """The checkpoint folder `path` names: the folder itself, or the folder of its
    `policy.json` / `model.safetensors`; a legacy `policy.pt` is refused in one line."""
    p = Path(path)
    if p.is_file() and p.name in (SPEC_FILE, WEIGHTS_FILE):
        p = p.parent
    legacy = p if p.suffix == ".pt" else p / LEGACY_FILE
    if legacy.is_file() and not is_checkpoint(p if p.is_dir() else p.parent):
        raise UserError(
            f"{legacy}: a {LEGACY_FORMAT} checkpoint (a torch pickle; loading one can run "
            "code it carries, so collage no longer reads it). If you trust its source, "
            f"convert it once: collage policy upgrade {legacy} NEW_FOLDER"
        )
    if not p.exists():
        raise UserError(f"{path}: no such checkpoint")
    if not is_checkpoint(p):
        raise UserError(
            f"{path}: not a policy checkpoint (no {SPEC_FILE}; a checkpoint "
            f"folder holds {WEIGHTS_FILE} and {SPEC_FILE})"
        )
    return p


def load_checkpoint(path: str | Path) -> Checkpoint:
    """Read a checkpoint folder (see `checkpoint_folder` for what `path` may be)."""
    from safetensors import SafetensorError
    from safetensors.torch import load as st_load

    folder = checkpoint_folder(path)
    spec_file = folder / SPEC_FILE
    try:
        doc = json.loads(spec_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as err:
        raise UserError(f"{spec_file}: not readable JSON ({err})") from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        found = doc.get("format") if isinstance(doc, dict) else type(doc).__name__
        raise UserError(f"{spec_file}: not a {FORMAT} checkpoint (format {found!r})")
    try:
        model = st_load((folder / WEIGHTS_FILE).read_bytes())
    except FileNotFoundError:
        raise UserError(f"{folder}: {WEIGHTS_FILE} is missing") from None
    except (SafetensorError, OSError) as err:
        raise UserError(f"{folder / WEIGHTS_FILE}: not readable safetensors ({err})") from None
    for key in ("policy", "step", "config_digest"):
        if key not in doc:
            raise UserError(f"{spec_file}: lacks {key!r}")
    return Checkpoint(
        doc["policy"],
        model,
        int(doc["step"]),
        str(doc["config_digest"]),
        dict(doc.get("interface") or {}),
        folder,
    )


def upgrade_legacy(old: str | Path, new: str | Path) -> Path:
    """Convert a legacy `policy.pt` (torch pickle) into a checkpoint folder, once.

    This unpickles `old`, which can run code it carries: the caller asked for it
    explicitly (`collage policy upgrade`). Its interface is what the old file recorded:
    shapes per key were not, so only their total width is known.
    """
    from collage.atomic import check_dir_location

    src, dst = Path(old), Path(new)
    if src.is_dir():
        src = src / LEGACY_FILE
    if not src.is_file():
        raise UserError(f"{old}: no such file")
    if dst.exists():
        raise UserError(f"{dst}: already exists (refusing to overwrite; name a new folder)")
    check_dir_location(dst.parent, shown=dst)
    try:
        raw = torch.load(src, map_location="cpu", weights_only=False)
    except Exception as err:
        raise UserError(
            f"{src}: not a readable checkpoint (torch.load failed with {type(err).__name__})"
        ) from None
    if not isinstance(raw, dict) or raw.get("format") != LEGACY_FORMAT:
        raise UserError(f"{src}: not a {LEGACY_FORMAT} checkpoint")
    policy = raw["policy"]
    with atomic_dir(dst) as tmp:  # nothing half-written at NEW
        save_checkpoint(
            tmp,
            policy,
            raw["model"],
            step=int(raw.get("step", 0)),
            config_digest=str(raw.get("config_digest", "")),
            interface=legacy_interface(policy),
        )
    return dst


def legacy_interface(policy: Mapping[str, Any]) -> dict[str, Any]:
    """The interface an old checkpoint's spec implies (widths, not per-key shapes)."""
    from collage.policy.interface import collage_version

    model = policy["model"]
    return {
        "observation": {},
        "observation_width": int(policy["lowdim_dim"]),
        "observation_keys": list(model.get("obs_keys", ())),
        "cameras": {c: {"shape": None, "dtype": "uint8"} for c in model.get("cameras", ())},
        "action": {"dim": int(policy["action_dim"]), "key": None, "names": None},
        "fps": None,
        "action_chunk": int(model.get("action_chunk", 1)),
        "frame_stack": int(model.get("frame_stack", 1)),
        "instructions": sorted(policy.get("instructions", {})),
        "collage_version": f"{collage_version()} (converted from {LEGACY_FORMAT})",
        "training_data": {},
    }
