"""Logged driving for the vehicle domain: collecting it, its file, and its rewards.

``collect`` drives highway-env with an epsilon-greedy behaviour (``idm``: highway-env's IDM
+ MOBIL decision for the ego, mapped to the nearest meta-action; ``random``; or a trained
run) and logs the transitions, with the probability of each logged action under the
behaviour and, per step, whether it ended unsafe (a crash, THW < 1 s or TTC < 3 s in the
true state). ``save_transitions`` / ``load_transitions`` keep them as safetensors with the
observation settings in the metadata (``cds vehicle collect`` writes one);
``shaped_rewards`` charges the safety cost of a training config on the unsafe steps, for
offline training and for pretraining (``cds.vehicle.train``).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

from ..errors import CdsInputError
from ..io import atomic_path
from ..progress import progress as progress_bar
from ..rl.transitions import Transitions
from ..runs import code_version
from .config import VehicleConfig, vehicle_preset
from .env import SafetyThresholds, make_env, safety_measures
from .policies import load_run_policy
from .spec import ACTION_LABELS, KINEMATIC_FEATURES

DATA_FORMAT = "cds-vehicle-transitions"
ERR_DATA = "{path}: not a cds vehicle transitions file ({reason})"
ERR_DATA_ENV = "{path}: the transitions were logged with observation {got}, this config observes {want}"
ERR_DATA_SAFETY = ("{path}: the file records no safe/unsafe flag per step, which the safety cost {cost:g} needs; "
                   "log it again with `cds vehicle collect`")
ERR_BEHAVIOUR = "--behaviour {value!r}: expected `idm`, `random` or a vehicle run directory"
SAFE = SafetyThresholds()  # the safety cost's thresholds: those of the SS metric


def idm_action(env) -> int:
    """The discrete meta-action nearest to what highway-env's IDM + MOBIL model would do in
    the ego's place: a lane change if MOBIL picks another lane, else FASTER / SLOWER when
    the IDM acceleration exceeds +-0.5 m/s^2 (and the speed can still change), else IDLE."""
    # lazy: highway-env imports pygame and registers its environments; the rule features and the shield need neither
    from highway_env.vehicle.behavior import IDMVehicle

    u = env.unwrapped
    ego = u.vehicle
    idm = IDMVehicle.create_from(ego)
    idm.target_speed = float(u.config["reward_speed_range"][1])
    idm.change_lane_policy()
    if idm.target_lane_index != ego.lane_index:
        return 0 if idm.target_lane_index[2] < ego.lane_index[2] else 2
    front, rear = u.road.neighbour_vehicles(ego, ego.lane_index)
    acc = idm.acceleration(ego_vehicle=idm, front_vehicle=front, rear_vehicle=rear)
    top = len(ego.target_speeds) - 1
    if acc > 0.5 and ego.speed_index < top:
        return 3
    if acc < -0.5 and ego.speed_index > 0:
        return 4
    return 1


def collect(config: VehicleConfig, *, steps: int, behaviour: str = "idm", epsilon: float = 0.1,
            seed: int = 0, progress: bool = True) -> tuple[Transitions, np.ndarray]:
    """Log ``steps`` transitions with an epsilon-greedy behaviour policy: ``idm``
    (``idm_action``), ``random`` or a vehicle run directory (its greedy policy).
    ``behaviour_prob`` holds the probability of the logged action under the behaviour.
    Returns (transitions, unsafe): ``unsafe`` flags the steps that ended in a crash or with
    THW < 1 s or TTC < 3 s in the true state (what the safety cost charges)."""
    greedy = None
    if behaviour not in ("idm", "random"):
        run = Path(behaviour)
        if not (run / "manifest.json").is_file():
            raise CdsInputError(ERR_BEHAVIOUR.format(value=behaviour))

        greedy = load_run_policy(run)
    n_actions = len(ACTION_LABELS)
    rng = np.random.default_rng(seed)
    env = make_env(config)
    F = config.n_features
    obs_l, act_l, rew_l, next_l, term_l, to_l, prob_l, ep_l, st_l, unsafe_l = ([] for _ in range(10))
    obs, _ = env.reset(seed=seed)
    obs = obs.reshape(-1)
    ep, k = 0, 0
    bar = progress_bar(total=steps, desc=f"collecting ({behaviour if greedy is None else 'run'} behaviour)",
                       unit="steps", enabled=progress)
    try:
        for t in range(steps):
            bar.update(1)
            if behaviour == "random":
                base = int(rng.integers(n_actions))
                eps = 1.0
            else:
                base = idm_action(env) if greedy is None else int(greedy.act(obs.reshape(-1, len(KINEMATIC_FEATURES)), env))
                eps = epsilon
            a = int(rng.integers(n_actions)) if rng.random() < eps else base
            prob = eps / n_actions + (1 - eps) * (a == base)
            nxt, r, terminated, truncated, _ = env.step(a)
            nxt = nxt.reshape(-1)
            _, thw, ttc = safety_measures(env)
            unsafe_l.append(bool(terminated or thw < SAFE.thw_s or ttc < SAFE.ttc_s))
            obs_l.append(obs)
            act_l.append(a)
            rew_l.append(r)
            next_l.append(nxt)
            term_l.append(float(terminated))
            to_l.append(bool(truncated and not terminated))
            prob_l.append(prob)
            ep_l.append(ep)
            st_l.append(k)
            k += 1
            if terminated or truncated:
                obs, _ = env.reset()
                obs = obs.reshape(-1)
                ep, k = ep + 1, 0
            else:
                obs = nxt
            if (t + 1) % 1000 == 0:
                bar.set_postfix({"episodes": ep}, refresh=False)
    finally:
        bar.close()
        env.close()
    return Transitions(
        obs=np.asarray(obs_l, dtype=np.float32).reshape(-1, F),
        action=np.asarray(act_l, dtype=np.int64),
        reward=np.asarray(rew_l, dtype=np.float32),
        next_obs=np.asarray(next_l, dtype=np.float32).reshape(-1, F),
        terminal=np.asarray(term_l, dtype=np.float32),
        timeout=np.asarray(to_l, dtype=bool),
        behaviour_prob=np.asarray(prob_l, dtype=np.float32),
        stay_id=np.asarray(ep_l, dtype=np.int64),
        step=np.asarray(st_l, dtype=np.int64),
    ), np.asarray(unsafe_l, dtype=bool)


_FIELDS = ("obs", "action", "reward", "next_obs", "terminal", "timeout", "behaviour_prob", "stay_id", "step")


def save_transitions(path: str | Path, tr: Transitions, meta: dict, unsafe: np.ndarray | None = None) -> Path:
    """Transitions as safetensors (numpy arrays; ``timeout`` and ``unsafe`` as uint8), ``meta`` as JSON."""
    path = Path(path)
    arrays = {f: np.ascontiguousarray(getattr(tr, f)) for f in _FIELDS}
    arrays["timeout"] = arrays["timeout"].astype(np.uint8)
    if unsafe is not None:
        if len(unsafe) != len(tr):
            raise ValueError(f"unsafe: {len(unsafe)} flags for {len(tr)} transitions")
        arrays["unsafe"] = np.ascontiguousarray(unsafe, dtype=np.uint8)
    with atomic_path(path) as tmp:
        save_file(arrays, str(tmp), metadata={"format": DATA_FORMAT, "meta": json.dumps(meta)})
    return path


def load_transitions(path: str | Path) -> tuple[Transitions, dict, np.ndarray | None]:
    """(transitions, metadata, unsafe flags or None for a file logged before they were recorded)."""
    path = Path(path)
    if not path.is_file():
        raise CdsInputError(ERR_DATA.format(path=path, reason="no such file"))
    try:
        with safe_open(str(path), framework="numpy") as f:
            md = f.metadata() or {}
            arrays = {k: f.get_tensor(k) for k in f.keys()}  # noqa: SIM118
    except Exception as exc:  # safetensors raises its own error types for a bad header
        raise CdsInputError(ERR_DATA.format(path=path, reason=" ".join(str(exc).split()))) from None
    if md.get("format") != DATA_FORMAT or set(arrays) - {"unsafe"} != set(_FIELDS):
        raise CdsInputError(ERR_DATA.format(path=path, reason="wrong format or arrays"))
    arrays["timeout"] = arrays["timeout"].astype(bool)
    unsafe = arrays.pop("unsafe", None)
    try:
        tr = Transitions(**arrays)
    except (TypeError, ValueError) as exc:
        raise CdsInputError(ERR_DATA.format(path=path, reason=" ".join(str(exc).split()))) from None
    if unsafe is not None and len(unsafe) != len(tr):
        raise CdsInputError(ERR_DATA.format(path=path, reason=f"{len(unsafe)} unsafe flags for {len(tr)} transitions"))
    return tr, json.loads(md.get("meta", "{}")), None if unsafe is None else unsafe.astype(bool)


def shaped_rewards(tr: Transitions, unsafe: np.ndarray | None, safety_cost: float, path) -> np.ndarray:
    """The logged rewards with the safety cost: r - c on the steps that ended unsafe (a crash,
    THW < 1 s or TTC < 3 s, as ``collect`` recorded them)."""
    if safety_cost <= 0:
        return np.asarray(tr.reward, dtype=np.float32)
    if unsafe is None:
        raise CdsInputError(ERR_DATA_SAFETY.format(path=path, cost=safety_cost))
    return (np.asarray(tr.reward, dtype=np.float32) - np.float32(safety_cost) * unsafe.astype(np.float32))


def collect_to_file(*, out: str | Path, steps: int, behaviour: str = "idm", epsilon: float = 0.1, seed: int = 0,
                    env_id: str = "highway-fast-v0", progress: bool = True) -> Path:
    config = vehicle_preset("default", env_id=env_id, seed=seed)
    tr, unsafe = collect(config, steps=steps, behaviour=behaviour, epsilon=epsilon, seed=seed, progress=progress)
    meta = {"env_id": env_id, "observation": config.env_config["observation"], "behaviour": behaviour,
            "epsilon": epsilon, "seed": seed, "steps": steps, "episodes": int(tr.stay_id.max() + 1) if len(tr) else 0,
            "code_version": code_version()}
    return save_transitions(out, tr, meta, unsafe)


__all__ = ["collect", "collect_to_file", "idm_action", "load_transitions", "save_transitions", "shaped_rewards"]
