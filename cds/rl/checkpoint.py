"""Training checkpoints: every tensor of the learner, its optimizers and the replay buffer's
priorities in one safetensors file, the rest (config, loop state, history, RNG-free scalars)
in a JSON file written last, which marks the checkpoint complete. Resuming from one gives
the same weights as an uninterrupted run (tests/rl/test_checkpoint.py).
"""

from __future__ import annotations

import glob
import json
import os
from pathlib import Path

import torch
from safetensors.torch import save_file

from ..errors import CdsLoadError
from ..io import atomic_path, sha256_file, write_json
from .config import LearnerConfig
from .learner import Learner
from .model_io import ERR_LOAD_NOT_MODEL, FORMAT_VERSION, _assign, _read_safetensors

CHECKPOINT_FORMAT = "cds-checkpoint"
ERR_CKPT_HASH = "{path}: checkpoint tensors do not match the sha256 recorded in {json}"
ERR_CKPT_MISMATCH = "{path}: checkpoint was written for a different {what}; refusing to resume"


def _optim_state(opt: torch.optim.Optimizer, prefix: str) -> tuple[dict[str, torch.Tensor], dict]:
    """Optimizer state as tensors (safetensors) + JSON-able param groups and scalars."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{prefix}.{pid}.{k}"] = v.detach().clone().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"param_groups": sd["param_groups"], "scalars": scalars}


def _load_optim_state(opt: torch.optim.Optimizer, prefix: str, tensors: dict, meta: dict) -> None:
    state: dict[int, dict] = {}
    for name, v in tensors.items():
        if name.startswith(prefix + "."):
            pid, k = name[len(prefix) + 1 :].split(".", 1)
            state.setdefault(int(pid), {})[k] = v
    for key, v in meta["scalars"].items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    groups = []
    for g in meta["param_groups"]:
        g = dict(g)
        if "betas" in g:
            g["betas"] = tuple(g["betas"])
        groups.append(g)
    opt.load_state_dict({"state": state, "param_groups": groups})


def _save_checkpoint(
    ckpt_dir: Path, learner: Learner, replay, loop, history: list, data_sha: str,
    best: dict[str, torch.Tensor] | None = None,
) -> Path:
    ckpt_dir.mkdir(parents=True, exist_ok=True)
    step = loop.step
    stem = f"ckpt-{step:010d}"
    tensors = {k: v.detach().clone().contiguous() for k, v in learner.tensors().items()}
    opt_t, opt_meta = _optim_state(learner.optimizer, "optim")
    tensors.update(opt_t)
    bc_meta = None
    if learner.bc_optimizer is not None:
        bc_t, bc_meta = _optim_state(learner.bc_optimizer, "bc_optim")
        tensors.update(bc_t)
    rstate = replay.state_dict()
    if "priorities" in rstate:
        tensors["replay.priorities"] = torch.from_numpy(rstate.pop("priorities"))
    tensors["rng.torch"] = torch.get_rng_state()
    if best is not None:  # val_patience: the weights of the best epoch so far
        tensors.update({f"best.{k}": v.contiguous() for k, v in best.items()})
    st_path = ckpt_dir / f"{stem}.safetensors"
    with atomic_path(st_path) as tmp:
        save_file(tensors, str(tmp), metadata={"format": CHECKPOINT_FORMAT, "format_version": FORMAT_VERSION})
    meta = {
        "format": CHECKPOINT_FORMAT,
        "format_version": FORMAT_VERSION,
        "tensors_file": st_path.name,
        "tensors_sha256": _sha256(st_path),
        "config": learner.config.to_dict(),
        "n_features": learner.n_features,
        "n_actions": learner.n_actions,
        "data_sha256": data_sha,
        "loop": loop.to_dict(),
        "history": history,
        "optimizer": opt_meta,
        "bc_optimizer": bc_meta,
        "scheduler": learner.scheduler.state_dict(),
        "replay": rstate,
    }
    json_path = write_json(ckpt_dir / f"{stem}.json", meta)  # written last: marks the checkpoint complete
    for old in sorted(ckpt_dir.glob("ckpt-*.json")):
        if old.name != json_path.name:
            old.unlink(missing_ok=True)
    for old in sorted(ckpt_dir.glob("ckpt-*.safetensors")):
        if old.name != st_path.name:
            old.unlink(missing_ok=True)
    return json_path


def _sha256(path: Path) -> str:
    return sha256_file(path)


def _latest_checkpoint(ckpt_dir: Path) -> Path | None:
    for stray in glob.glob(str(ckpt_dir / ".ckpt-*.tmp")):  # left by a killed write
        os.unlink(stray)
    found = sorted(ckpt_dir.glob("ckpt-*.json"))
    return found[-1] if found else None


def _load_checkpoint(json_path: Path, learner: Learner, replay, config: LearnerConfig, data_sha: str):
    try:
        meta = json.loads(json_path.read_text())
    except (OSError, ValueError) as exc:
        raise CdsLoadError(f"{json_path}: unreadable checkpoint ({exc})") from None
    if meta.get("format") != CHECKPOINT_FORMAT:
        raise CdsLoadError(
            ERR_LOAD_NOT_MODEL.format(path=json_path, format=meta.get("format"), expected=CHECKPOINT_FORMAT)
        )
    st_path = json_path.parent / meta["tensors_file"]
    if _sha256(st_path) != meta["tensors_sha256"]:
        raise CdsLoadError(ERR_CKPT_HASH.format(path=st_path, json=json_path.name))
    if meta["config"] != json.loads(json.dumps(config.to_dict())):
        raise CdsLoadError(ERR_CKPT_MISMATCH.format(path=json_path, what="config"))
    if meta["data_sha256"] != data_sha:
        raise CdsLoadError(ERR_CKPT_MISMATCH.format(path=json_path, what="data set"))
    tensors = _read_safetensors(st_path)
    weights = {k: v for k, v in tensors.items() if k.split(".", 1)[0] in ("online", "target", "bc")}
    best = {k[len("best."):]: v for k, v in tensors.items() if k.startswith("best.")} or None
    _assign(st_path, learner.tensors(), weights)
    _load_optim_state(learner.optimizer, "optim", tensors, meta["optimizer"])
    if learner.bc_optimizer is not None:
        _load_optim_state(learner.bc_optimizer, "bc_optim", tensors, meta["bc_optimizer"])
    learner.scheduler.load_state_dict(meta["scheduler"])
    rstate = dict(meta["replay"])
    if "replay.priorities" in tensors:
        rstate["priorities"] = tensors["replay.priorities"].numpy()
    replay.load_state_dict(rstate)
    torch.set_rng_state(tensors["rng.torch"])
    # (the loop state as a dict for LoopState.from_dict; the best epoch's weights with val_patience, else None)
    return meta["loop"], meta["history"], best
