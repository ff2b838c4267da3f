"""Training in the vehicle domain: online (epsilon-greedy, PER, soft targets) with the
shared ``cds.rl.learner.Learner``, or offline on logged transitions with ``cds.rl.loop.train_offline``.

The online loop, top to bottom, once per environment step t:

    eps_t = eps_start + min(1, t / (eps_fraction * steps)) (eps_end - eps_start)
    a_t   = uniform random action with probability eps_t, else argmax_a Q(s_t, a)
           (with the safety shield: over the actions its rules allow in s_t)
    store (s_t, a_t, r_t, s_t+1, terminal = crashed) in the replay (ring buffer; PER
           priority = running max for the new transition)
    after ``learning_starts`` steps, every ``train_every`` steps: sample a batch,
           ``Learner.update`` (double target for hybrid/ddqn, PER weights for hybrid,
           soft target update tau), new priorities |delta| + eps

Shielding with punishment (``unsafe_penalty`` p > 0, on in the hybrid's presets): the learner
first proposes an action over all five (uniform with probability eps_t, else argmax Q).
A proposal the shield's rules forbid is stored as its own transition (s_t, proposal,
-p, s_t, terminal), so that the value of an unsafe action is learned (it converges to
-p, below every safe action's, as the rewards are >= 0) instead of never being trained;
the shield's choice is then executed as above. A safe proposal is executed as proposed.
Without punishment the network's first choice in a state near traffic stays untrained
and is unsafe on most steps (benchmarks/RESULTS.md).

Safety cost (``safety_cost`` c > 0, 0.5 in the hybrid's presets): the stored reward of a step is r_t - c when the step
ends in a crash or with a time headway < 1 s or a time to collision < 3 s to the vehicle
ahead (the true state, the SS thresholds of ``cds.vehicle.evaluate``).

Pretraining on logged driving (``pretrain_steps`` k > 0, ``train_run(pretrain=DATA)``): before
the first environment step, the logged transitions (``cds vehicle collect``, IDM + MOBIL by
default) fill the replay with their rewards shaped by the same safety cost (``collect``
records which steps end unsafe) and, under punishment, one punished transition (s, a, -p,
s, terminal) for every action the shield forbids in each logged state; then k gradient
steps on that replay, and the online loop above (the logged rows age out of the ring buffer).

An episode ends on a crash (terminal: no bootstrap) or at the time limit (truncated: the
next state is bootstrapped). The run directory has the clinical layout: config.json,
model.safetensors, history.json, metrics.json, rules.json, reports/ and manifest.json
(written last), and ``run: <path>`` is the last stdout line of ``cds vehicle train``.
"""

from __future__ import annotations

import dataclasses
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from safetensors import safe_open
from safetensors.numpy import save_file

from ..errors import CdsInputError
from ..explain.rules import fidelity, fit_rules
from ..io import atomic_path, write_json
from ..rl.learner import Learner
from ..rl.loop import train_offline
from ..rl.model_io import save_model
from ..rl.replay import PrioritizedReplay, UniformReplay
from ..rl.transitions import Transitions
from ..progress import StepProgress, log
from ..progress import progress as progress_bar
from ..runs import code_version, finish_run, unique_run_dir
from ..threads import single_thread
from . import safety
from .config import PRETRAIN_EPS_START, PRETRAIN_STEPS, VehicleConfig, vehicle_preset
from .env import (
    RULE_FEATURES,
    RULE_UNITS,
    SafetyThresholds,
    drive_ego_by_idm,
    input_feature_names,
    make_env,
    rule_features,
    safety_measures,
)
from .policies import RunPolicy, load_run_policy
from .spec import ACTION_LABELS, KINEMATIC_FEATURES

DATA_FORMAT = "cds-vehicle-transitions"
ERR_DATA = "{path}: not a cds vehicle transitions file ({reason})"
ERR_DATA_ENV = "{path}: the transitions were logged with observation {got}, this config observes {want}"
ERR_DATA_SAFETY = ("{path}: the file records no safe/unsafe flag per step, which the safety cost {cost:g} needs; "
                   "log it again with `cds vehicle collect`")
ERR_BEHAVIOUR = "--behaviour {value!r}: expected `idm`, `random` or a vehicle run directory"
SAFE = SafetyThresholds()  # the safety cost's thresholds: those of the SS metric
RULE_STATES = 5_000  # states (the latest in the replay) the rule tree is distilled on


@dataclass
class Episode:
    ret: float
    length: int
    crashed: bool


# ----------------------------------------------------------------------------- online
def train_online(config: VehicleConfig, *, progress: bool = True, log_every: int = 1_000,
                 pretrain: tuple[Transitions, np.ndarray] | None = None):
    """Train ``config.learner`` online for ``config.steps`` environment steps, after
    ``config.pretrain_steps`` gradient steps on ``pretrain`` = (logged transitions, their
    rewards with the safety cost applied: ``shaped_rewards``) when given.

    Returns (learner, history, info): history has one record per ``log_every`` steps
    (step, episodes, mean return and crash share of the episodes finished in the window,
    epsilon, mean loss, env steps/s); info holds the replay's states (for the rules) and
    the totals.
    """
    lc = config.learner
    n_features, n_actions = config.n_features, len(ACTION_LABELS)
    learner = Learner(lc, n_features, n_actions)
    punish = config.unsafe_penalty > 0
    rules = config.shield_rules
    obs_config = config.env_config["observation"]
    logged = _logged_rows(pretrain, rules, obs_config, config.unsafe_penalty) if pretrain is not None else None
    if config.pretrain_steps > 0 and logged is None:
        raise ValueError("VehicleConfig.pretrain_steps > 0 needs logged transitions to pretrain on")
    # with punishment a step can store two transitions (the unsafe first choice and the executed one)
    cap = min(lc.replay_capacity, config.steps * (2 if punish else 1) + (0 if logged is None else len(logged[1])))
    sampler = PrioritizedReplay if lc.prioritized else UniformReplay
    replay = sampler(max(cap, 1), **_replay_kwargs(lc), size=0, rng=np.random.default_rng(lc.seed))
    obs_buf = np.zeros((cap, n_features), dtype=np.float32)
    next_buf = np.zeros_like(obs_buf)
    act_buf = np.zeros(cap, dtype=np.int64)
    rew_buf = np.zeros(cap, dtype=np.float32)
    term_buf = np.zeros(cap, dtype=np.float32)
    pun_buf = np.zeros(cap, dtype=bool)  # a punished unsafe first choice (not executed)
    grad_steps = 0
    losses: list[float] = []

    def gradient_step() -> None:
        nonlocal grad_steps
        idx, w = replay.sample(lc.batch_size)
        out = learner.update(obs_buf[idx], act_buf[idx], rew_buf[idx], next_buf[idx], term_buf[idx], w)
        replay.update_priorities(idx, out["td_abs"])
        losses.append(out["loss"])
        grad_steps += 1
        if grad_steps % lc.steps_per_epoch == 0:
            learner.scheduler.step()

    pre_info = None
    if logged is not None:
        t_pre = time.perf_counter()
        cols = logged
        i = replay.add(len(cols[1]))
        obs_buf[i], act_buf[i], rew_buf[i], next_buf[i], term_buf[i], pun_buf[i] = cols
        with single_thread():
            for _ in range(config.pretrain_steps):
                gradient_step()
        pre_info = {"transitions": int((~cols[5]).sum()), "punished": int(cols[5].sum()),
                    "gradient_steps": config.pretrain_steps,
                    "loss": float(np.mean(losses[-100:])) if losses else None,
                    "wall_s": time.perf_counter() - t_pre}
        losses.clear()
    rng = np.random.default_rng(config.seed)
    env = make_env(config)
    obs, _ = env.reset(seed=config.seed)
    obs = obs.reshape(-1)
    episodes: list[Episode] = []
    ep_ret, ep_len = 0.0, 0
    history: list[dict] = []
    t0 = t_win = time.perf_counter()
    cpu0 = time.process_time()
    ep_win = 0
    masked_steps = unsafe_choices = win_unsafe = 0
    first_choice = np.zeros(1, dtype=np.int64)
    bar = progress_bar(total=config.steps, desc=f"training {lc.algo} online", unit="steps", enabled=progress)
    with single_thread():
        try:
            for t in range(config.steps):
                bar.update(1)
                eps = config.epsilon(t)
                allowed = None
                if rules is not None:  # shielded exploration and control: unsafe actions are never taken
                    allowed = ~safety.unsafe_mask(obs.reshape(1, -1, len(KINEMATIC_FEATURES)), rules, obs_config)[0]
                    masked_steps += int(not allowed.all())
                explore = rng.random() < eps
                if punish:  # the learner proposes over all actions; an unsafe proposal is stored, punished
                    first_choice[0] = int(rng.integers(n_actions)) if explore else int(learner.greedy(obs[None])[0])
                    if not allowed[first_choice[0]]:
                        i = int(replay.add(1)[0])
                        obs_buf[i], next_buf[i], act_buf[i] = obs, obs, first_choice[0]
                        rew_buf[i], term_buf[i], pun_buf[i] = -config.unsafe_penalty, 1.0, True
                        unsafe_choices += 1
                        win_unsafe += 1
                if explore:
                    a = int(rng.integers(n_actions)) if allowed is None else int(rng.choice(np.flatnonzero(allowed)))
                else:
                    a = int(learner.greedy(obs[None], None if allowed is None else allowed[None])[0])
                if punish and allowed[first_choice[0]]:
                    a = int(first_choice[0])  # a safe proposal is executed as proposed
                nxt, r, terminated, truncated, _ = env.step(a)
                nxt = nxt.reshape(-1)
                if config.safety_cost > 0:
                    _, thw, ttc = safety_measures(env)
                    r = float(r) - config.safety_cost * float(terminated or thw < SAFE.thw_s or ttc < SAFE.ttc_s)
                i = int(replay.add(1)[0])
                obs_buf[i], next_buf[i], act_buf[i], rew_buf[i] = obs, nxt, a, r
                term_buf[i], pun_buf[i] = float(terminated), False
                ep_ret += float(r)
                ep_len += 1
                if terminated or truncated:
                    episodes.append(Episode(ep_ret, ep_len, bool(terminated)))
                    ep_ret, ep_len = 0.0, 0
                    obs, _ = env.reset()
                    obs = obs.reshape(-1)
                else:
                    obs = nxt
                if t >= config.learning_starts and (t - config.learning_starts) % config.train_every == 0:
                    gradient_step()
                if (t + 1) % log_every == 0 or t + 1 == config.steps:
                    now = time.perf_counter()
                    win = episodes[ep_win:]
                    rec = {
                        "step": t + 1,
                        "episodes": len(episodes),
                        "mean_return": float(np.mean([e.ret for e in win])) if win else None,
                        "crash_share": float(np.mean([e.crashed for e in win])) if win else None,
                        "epsilon": eps,
                        "loss": float(np.mean(losses)) if losses else None,
                        "gradient_steps": grad_steps,
                        "unsafe_first_choices": win_unsafe / log_every if (t + 1) % log_every == 0 else None,
                        "steps_per_s": log_every / max(now - t_win, 1e-9) if (t + 1) % log_every == 0 else None,
                        "elapsed_s": now - t0,
                    }
                    history.append(rec)
                    losses, t_win, ep_win, win_unsafe = [], now, len(episodes), 0
                    bar.set_postfix({"episodes": len(episodes), "return": _fmt(rec["mean_return"]),
                                     "crashes": _fmt(rec["crash_share"]), "eps": f"{eps:.3f}",
                                     "loss": _fmt(rec["loss"])}, refresh=False)
        finally:
            bar.close()
            env.close()
    filled = replay.size
    info = {
        "states": obs_buf[:filled],
        "actions": act_buf[:filled],
        "next_states": next_buf[:filled],
        "rewards": rew_buf[:filled],
        "terminal": term_buf[:filled],
        "punished": pun_buf[:filled],
        "env_steps": config.steps,
        "gradient_steps": grad_steps,  # the pretraining steps included
        "pretrain": pre_info,
        "episodes": len(episodes),
        "crashes": int(sum(e.crashed for e in episodes)),
        "shield_masked_steps": masked_steps,
        "unsafe_first_choices": unsafe_choices,  # punished proposals (stored with -unsafe_penalty)
        "wall_s": time.perf_counter() - t0,
        "cpu_s": time.process_time() - cpu0,  # this process's CPU time: the wall time on an idle core
    }
    return learner, history, info


def _logged_rows(pretrain: tuple[Transitions, np.ndarray], rules, obs_config: dict, penalty: float) -> tuple:
    """Replay rows (obs, action, reward, next_obs, terminal, punished) of the logged
    transitions with their shaped rewards (a timeout bootstraps, a crash does not), then,
    with ``rules`` and a ``penalty`` > 0, one punished row (s, a, -penalty, s, terminal) per
    action the shield forbids in each logged state."""
    tr, rewards = pretrain
    obs = np.asarray(tr.obs, dtype=np.float32)
    cols = [obs, np.asarray(tr.action, dtype=np.int64), np.asarray(rewards, dtype=np.float32),
            np.asarray(tr.next_obs, dtype=np.float32), np.asarray(tr.terminal, dtype=np.float32),
            np.zeros(len(tr), dtype=bool)]
    if rules is not None and penalty > 0:
        forbidden = safety.unsafe_mask(obs.reshape(len(obs), -1, len(KINEMATIC_FEATURES)), rules, obs_config)
        rows, acts = np.nonzero(forbidden)
        extra = [obs[rows], acts.astype(np.int64), np.full(len(rows), -penalty, dtype=np.float32), obs[rows],
                 np.ones(len(rows), dtype=np.float32), np.ones(len(rows), dtype=bool)]
        cols = [np.concatenate([c, e]) for c, e in zip(cols, extra)]
    return tuple(cols)


def shaped_rewards(tr: Transitions, unsafe: np.ndarray | None, safety_cost: float, path) -> np.ndarray:
    """The logged rewards with the safety cost: r - c on the steps that ended unsafe (a crash,
    THW < 1 s or TTC < 3 s, as ``collect`` recorded them)."""
    if safety_cost <= 0:
        return np.asarray(tr.reward, dtype=np.float32)
    if unsafe is None:
        raise CdsInputError(ERR_DATA_SAFETY.format(path=path, cost=safety_cost))
    return (np.asarray(tr.reward, dtype=np.float32) - np.float32(safety_cost) * unsafe.astype(np.float32))


def _replay_kwargs(lc) -> dict:
    return dict(alpha=lc.per_alpha, beta0=lc.per_beta0, beta_steps=lc.max_steps, eps=lc.per_eps,
                capacity=lc.replay_capacity) if lc.prioritized else dict(capacity=lc.replay_capacity)


def _fmt(v) -> str:
    return "-" if v is None or (isinstance(v, float) and math.isnan(v)) else f"{v:.3g}"


# ----------------------------------------------------------------------------- behaviour / offline data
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


# ----------------------------------------------------------------------------- the run
def distill_rules(learner, states: np.ndarray, *, seed: int = 0, shield=None, obs_config: dict | None = None):
    """The CART tree fitted to the policy's actions on ``states`` (rule features): the
    greedy actions, or with ``shield`` (``ShieldSettings``) the shielded ones, as recommended."""
    states = states[-RULE_STATES:]
    actions, _ = RunPolicy("rules", learner, shield=shield, obs_config=obs_config).act_batch(states)
    X = rule_features(states.reshape(len(states), -1, len(KINEMATIC_FEATURES)))
    rules = fit_rules(X, actions, feature_names=RULE_FEATURES, units=RULE_UNITS, action_labels=ACTION_LABELS,
                      seed=seed)
    fid = fidelity(rules.predict(X), actions)
    return rules, {"fidelity_train_states": float(fid["overall"]), "n_states": int(len(states)),
                   "n_leaves": int(rules.n_leaves)}


def train_run(*, preset: str = "default", algo: str = "hybrid", steps: int | None = None, seed: int = 42,
              env_id: str = "highway-fast-v0", out: str | Path = "runs", offline: str | Path | None = None,
              offline_steps: int | None = None, shield: bool | None = None, unsafe_penalty: float | None = None,
              safety_cost: float | None = None, pretrain: str | Path | None = None,
              pretrain_steps: int | None = None, progress: bool = True) -> Path:
    """Train and write a run directory; returns its path (manifest.json written last).
    ``shield``: None = the preset's (on for the hybrid), True/False to force it;
    ``unsafe_penalty`` and ``safety_cost`` as in ``VehicleConfig`` (None: the preset's);
    ``pretrain``: logged transitions to pretrain on for ``pretrain_steps`` gradient steps
    (None: ``PRETRAIN_STEPS``) before online fine-tuning from epsilon ``PRETRAIN_EPS_START``."""
    t0 = time.perf_counter()
    config = vehicle_preset(preset, algo=algo, seed=seed, steps=steps, env_id=env_id, shield=shield,
                            unsafe_penalty=unsafe_penalty, safety_cost=safety_cost)
    if offline is not None and pretrain is not None:
        raise CdsInputError("--pretrain: pretraining precedes online training; with --offline train on the data itself")
    data_meta = None
    data = offline if offline is not None else pretrain
    if data is not None:
        tr, data_meta, unsafe = load_transitions(data)
        want = config.env_config["observation"]
        if data_meta.get("observation") != want:
            raise CdsInputError(ERR_DATA_ENV.format(path=data, got=data_meta.get("observation"), want=want))
        tr = dataclasses.replace(tr, reward=shaped_rewards(tr, unsafe, config.safety_cost, data))
    if pretrain is not None:
        config = config.replace(pretrain_steps=PRETRAIN_STEPS if pretrain_steps is None else pretrain_steps,
                                eps_start=min(config.eps_start, PRETRAIN_EPS_START), learning_starts=0)
    if offline is not None:
        grad = offline_steps or config.learner.max_steps
        config = config.replace(learner=config.learner.replace(max_steps=grad, replay_capacity=max(len(tr), 1),
                                                               early_stop_patience=0))
    run_dir = unique_run_dir(Path(out), f"{time.strftime('%Y%m%d-%H%M%S')}-{config.env_id}-{algo}")
    run_dir.mkdir(parents=True)
    env_for_cfg = make_env(config, fast=False)
    full_env_config = json.loads(json.dumps(env_for_cfg.unwrapped.config, default=str))
    env_for_cfg.close()
    mode = "offline" if offline is not None else "pretrained + online" if pretrain is not None else "online"
    cfg_doc = {"vehicle": config.to_dict(), "env_config_resolved": full_env_config, "mode": mode}
    write_json(run_dir / "config.json", cfg_doc)
    timings = {}
    t = time.perf_counter()
    if offline is None:
        log(f"training {algo} online on {config.env_id} for {config.steps} environment steps")
        learner, history, info = train_online(config, progress=progress,
                                              pretrain=None if pretrain is None else (tr, tr.reward))
        states = info.pop("states")
        for key in ("actions", "next_states", "rewards", "terminal", "punished"):
            info.pop(key)
        train_metrics = {k: v for k, v in info.items()}
        if pretrain is not None:
            train_metrics["pretrain"].update(data=str(pretrain), data_meta=data_meta)
    else:
        log(f"training {algo} offline on {len(tr)} logged transitions ({config.learner.max_steps} gradient steps)")
        with single_thread():
            bar = StepProgress(desc=f"training {algo} offline", enabled=progress)
            try:
                learner, history = train_offline(tr, config.learner, n_actions=len(ACTION_LABELS), progress=bar)
            finally:
                bar.close()
        states = tr.obs
        train_metrics = {"transitions": len(tr), "gradient_steps": int(history[-1]["step"]) if history else 0,
                         "data": str(offline), "data_meta": data_meta}
    timings["train_s"] = time.perf_counter() - t
    train_metrics["wall_s"] = timings["train_s"]
    names = list(input_feature_names(config.env_config["observation"]["vehicles_count"]))
    save_model(run_dir, learner, {"domain": "vehicle", "env_id": config.env_id, "features": names,
                                  "action_labels": list(ACTION_LABELS)})
    write_json(run_dir / "history.json", history)
    t = time.perf_counter()
    rules, rule_metrics = distill_rules(learner, states, seed=seed, shield=config.shield_rules,
                                        obs_config=config.env_config["observation"])
    rules.save(run_dir / "rules.json", run_dir / "rules.txt")
    timings["rules_s"] = time.perf_counter() - t
    metrics = {"train": train_metrics, "rules": rule_metrics}
    write_json(run_dir / "metrics.json", metrics)
    (run_dir / "reports").mkdir(exist_ok=True)
    timings["total_s"] = time.perf_counter() - t0
    finish_run(run_dir, domain="vehicle", env={"id": config.env_id, "config": full_env_config}, seed=seed,
               config={"vehicle": config.to_dict(), "preset": preset, "mode": cfg_doc["mode"]}, timings=timings,
               artifacts={"config": "config.json", "model": "model.safetensors", "history": "history.json",
                          "metrics": "metrics.json", "rules": "rules.json", "rules_text": "rules.txt",
                          "reports_dir": "reports"})
    return run_dir


def collect_to_file(*, out: str | Path, steps: int, behaviour: str = "idm", epsilon: float = 0.1, seed: int = 0,
                    env_id: str = "highway-fast-v0", progress: bool = True) -> Path:
    config = vehicle_preset("default", env_id=env_id, seed=seed)
    tr, unsafe = collect(config, steps=steps, behaviour=behaviour, epsilon=epsilon, seed=seed, progress=progress)
    meta = {"env_id": env_id, "observation": config.env_config["observation"], "behaviour": behaviour,
            "epsilon": epsilon, "seed": seed, "steps": steps, "episodes": int(tr.stay_id.max() + 1) if len(tr) else 0,
            "code_version": code_version()}
    return save_transitions(out, tr, meta, unsafe)


__all__ = ["collect", "collect_to_file", "distill_rules", "drive_ego_by_idm", "idm_action", "load_transitions",
           "save_transitions", "shaped_rewards", "train_online", "train_run"]
