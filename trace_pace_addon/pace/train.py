"""PPO for the physics tracker, readable top to bottom (CleanRL's layout), over worker processes.

    python -m trace_pace_addon train pace --config configs/pace_tracker.json --run runs/pace_tracker

Why our own PPO and not rsl-rl-lib / skrl / stable-baselines3: the environment is CPU MuJoCo in numpy
worker processes, and what the run needs around PPO is ours anyway (the root-assist curriculum, bootstrap
on truncation, checkpoints that resume the curriculum, weights that load with weights_only=True). The
libraries expect GPU tensor environments (rsl-rl, skrl) or gym's per-env API and pickle their checkpoints
(stable-baselines3); the PPO update itself is 40 lines here.

Each worker process steps `envs_per_worker` humanoids in one MuJoCo model; the main process runs the
policy and the update. The run checkpoints every `checkpoint_minutes` to RUN/checkpoint.pt and resumes
from it, appends one line per epoch to RUN/progress.csv, and exports RUN/policy.pt (the weights a user
needs, with the observation normaliser) at every checkpoint.
"""
from __future__ import annotations

import argparse
import csv
import json
import multiprocessing as mp
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch

from .env import ACTION_SCALE, EnvConfig, TrackingEnv
from .amp import StyleReward
from .mirror import mirror_act, mirror_obs
from .policy import ActorCritic


@dataclass
class TrainConfig:
    workers: int = 2
    envs_per_worker: int = 32
    clips_per_body: int = 8
    max_speed: float = 2.0
    terrain_tiles: int = 0  # 0: flat; else tiles a side of procedural terrain (pace/terrains.py)
    # the first `crowd_workers` workers train crowds of `crowd` bodies on flat ground (env.EnvConfig.crowd),
    # the others alone on `terrain_tiles`
    crowd: int = 0
    crowd_workers: int = 0
    refresh_clips_every: int = 100  # epochs: new random paths so the tracker does not learn a fixed set
    steps_per_epoch: int = 32
    update_epochs: int = 5
    minibatches: int = 4
    learning_rate: float = 3e-4
    gamma: float = 0.99
    lam: float = 0.95
    clip: float = 0.2
    max_grad_norm: float = 1.0
    target_kl: float = 0.01
    # PACER's symmetry loss, 50 * mean((mirror(pi(o)) - pi(mirror(o)))^2) with actions of pi rad per unit,
    # is ~5 per rad^2 of mismatch; our actions are 0.3 rad per unit (env.ACTION_SCALE), so 0.5 matches it.
    symmetry_weight: float = 0.0
    # PACER's AMP style reward (amp.py), added to the tracking reward with this weight; 0 = off. Its reward
    # is ~1.4 where the discriminator cannot tell (D = 0.5), against ~0.6 per step of tracking reward.
    style_weight: float = 0.0
    hidden: list = field(default_factory=lambda: [512, 256])
    init_log_std: float = -1.0
    # Assist curriculum: falls per 10 s of simulated time (an EMA over epochs) decide the direction.
    assist_start: float = 1.0
    assist_step: float = 0.01
    assist_lower_below: float = 0.5
    assist_raise_above: float = 2.0
    assist_cap_scales: bool = False  # the assist's force cap shrinks with its level (env.Tracker)
    total_samples: int = 200_000_000
    checkpoint_minutes: float = 5.0
    seed: int = 0
    threads: int = 1  # torch threads in the main process; 2 spin against the workers and run 10x slower

    @classmethod
    def load(cls, path) -> "TrainConfig":
        data = json.loads(Path(path).read_text())
        known = {f.name for f in fields(cls)}
        unknown = set(data) - known
        if unknown:
            raise ValueError(f"{path}: unknown field(s) {', '.join(sorted(unknown))}")
        return cls(**data)


# ---------------------------------------------------------------- worker processes


def _worker(conn, env_config: EnvConfig) -> None:
    torch.set_num_threads(1)
    env = TrackingEnv(env_config)
    while True:
        command, payload = conn.recv()
        if command == "reset":
            conn.send(env.reset())
        elif command == "step":
            obs, reward, term, trunc, info = env.step(payload)
            conn.send((obs, reward, term, trunc, info))
        elif command == "assist":
            env.assist = payload
        elif command == "refresh":
            env.refresh_clips()
            conn.send(True)
        elif command == "pose_features":
            conn.send(env.pose_features())
        elif command == "close":
            conn.close()
            return


class Processes:
    """Spawned worker processes, one pipe each: a command goes to all of them, their answers come back in order."""

    def __init__(self, target, worker_args: list[tuple]):
        ctx = mp.get_context("spawn")
        self.conns, self.procs = [], []
        for args in worker_args:
            parent, child = ctx.Pipe()
            proc = ctx.Process(target=target, args=(child, *args), daemon=True)
            proc.start()
            self.conns.append(parent)
            self.procs.append(proc)

    def _all(self, command, payloads=None) -> list:
        for i, c in enumerate(self.conns):
            c.send((command, None if payloads is None else payloads[i]))
        return [c.recv() for c in self.conns]

    def close(self) -> None:
        for c in self.conns:
            c.send(("close", None))
        for p in self.procs:
            p.join(timeout=5)


def worker_env(config: TrainConfig, worker: int, seed: int) -> EnvConfig:
    """Worker `worker`'s environment: a crowd on flat ground for the first `crowd_workers`, else alone."""
    crowd = config.crowd if worker < config.crowd_workers else 0
    env = EnvConfig(num_envs=config.envs_per_worker, clips_per_body=config.clips_per_body, max_speed=config.max_speed,
                    terrain_tiles=0 if crowd else config.terrain_tiles, assist_cap_scales=config.assist_cap_scales,
                    style_features=config.style_weight > 0, crowd=crowd, seed=seed * 1000 + worker)
    env.check()
    return env


class WorkerPool(Processes):
    """Several TrackingEnvs in processes, seen as one batch."""

    def __init__(self, config: TrainConfig, seed: int):
        super().__init__(_worker, [(worker_env(config, w, seed),) for w in range(config.workers)])

    def reset(self) -> np.ndarray:
        return np.concatenate(self._all("reset"))

    def step(self, actions: np.ndarray):
        parts = self._all("step", np.split(actions, len(self.conns)))
        obs, reward, term, trunc = (np.concatenate([p[i] for p in parts]) for i in range(4))
        final = [p[4].get("final_obs", np.zeros((0, obs.shape[1]), np.float32)) for p in parts]
        assist = np.concatenate([p[4]["assist_force"] for p in parts])
        hits = np.concatenate([p[4]["hit_agent"] for p in parts])
        style = None
        if "style_frame" in parts[0][4]:  # each body's new frame, and the first frames of restarted ones
            style = (np.concatenate([p[4]["style_frame"] for p in parts]),
                     np.concatenate([p[4].get("style_restart", np.zeros((0, p[4]["style_frame"].shape[1]),
                                                                          np.float32)) for p in parts]))
        return obs, reward, term, trunc, np.concatenate(final), assist, style, hits

    def pose_features(self) -> np.ndarray:
        return np.concatenate(self._all("pose_features"))

    def set_assist(self, value: float) -> None:
        for c in self.conns:
            c.send(("assist", value))

    def refresh(self) -> None:
        self._all("refresh")


# ---------------------------------------------------------------- PPO


def gae(rewards, values, dones, last_value, gamma, lam):
    """Advantages and returns; `dones` end the episode after that step (no bootstrap across it)."""
    steps = len(rewards)
    adv = torch.zeros_like(rewards)
    running = torch.zeros_like(last_value)
    for t in reversed(range(steps)):
        next_value = last_value if t == steps - 1 else values[t + 1]
        alive = 1.0 - dones[t]
        delta = rewards[t] + gamma * next_value * alive - values[t]
        running = delta + gamma * lam * alive * running
        adv[t] = running
    return adv, adv + values


def symmetry_error(policy, obs: torch.Tensor) -> torch.Tensor:
    """Mean squared gap between the mirrored action of a state and the action of the mirrored state."""
    mean = policy.actor(policy.norm(obs))
    mirrored = policy.actor(policy.norm(mirror_obs(obs)))
    return ((mirror_act(mean) - mirrored) ** 2).mean()


def ppo_update(policy, optimizer, batch, config: TrainConfig) -> dict:
    obs, actions, old_logp, adv, returns = batch
    n = len(obs)
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    size = n // config.minibatches
    kls, sym = [], []
    for _ in range(config.update_epochs):
        order = torch.randperm(n)
        for start in range(0, n, size):
            idx = order[start:start + size]
            dist = policy.distribution(obs[idx])
            logp = dist.log_prob(actions[idx]).sum(-1)
            log_ratio = logp - old_logp[idx]
            ratio = log_ratio.exp()
            pg = -torch.min(ratio * adv[idx], ratio.clamp(1 - config.clip, 1 + config.clip) * adv[idx]).mean()
            v_loss = 0.5 * ((policy.value(obs[idx]) - returns[idx]) ** 2).mean()
            loss = pg + v_loss
            if config.symmetry_weight > 0:
                sym_loss = symmetry_error(policy, obs[idx])
                loss = loss + config.symmetry_weight * sym_loss
                sym.append(sym_loss.item())
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(policy.parameters(), config.max_grad_norm)
            optimizer.step()
            with torch.no_grad():
                kls.append(((ratio - 1) - log_ratio).mean().item())
    kl = float(np.mean(kls))
    # Adaptive step size on the measured KL (as rsl-rl does): keeps updates stable without tuning the rate.
    for group in optimizer.param_groups:
        if kl > 2.0 * config.target_kl:
            group["lr"] = max(group["lr"] / 1.5, 1e-5)
        elif kl < 0.5 * config.target_kl:
            group["lr"] = min(group["lr"] * 1.5, 1e-3)
    return {"kl": kl, "lr": optimizer.param_groups[0]["lr"], "value_loss": v_loss.item(),
            "symmetry": float(np.mean(sym)) if sym else 0.0}


# ---------------------------------------------------------------- the run


def export_policy(policy: ActorCritic, path: Path, extra: dict) -> None:
    tmp = path.with_name(path.name + ".part")
    torch.save({"model": policy.state_dict(), "policy": policy.config(), **extra}, tmp)
    tmp.replace(path)


def load_policy(path) -> tuple[ActorCritic, dict]:
    from ..pipeline import UNREADABLE, unreadable_asset
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        cfg = data["policy"]
        policy = ActorCritic(cfg["obs_size"], cfg["act_size"], cfg["hidden"])
        policy.load_state_dict(data["model"])
    except UNREADABLE as e:
        raise unreadable_asset("physics policy", path, e, "restore it (git checkout assets/pace) or pass --policy "
                               "FILE") from None
    policy.eval()
    return policy, data


def assist_cap_scales(meta: dict) -> bool:
    """Whether a policy file was trained with the level-scaled assist cap (older files: the fixed cap); a
    student file says so itself (its teacher's setting)."""
    if "assist_cap_scales" in meta:
        return bool(meta["assist_cap_scales"])
    return bool(json.loads(str(meta.get("train_config", "{}"))).get("assist_cap_scales", False))


def train(config: TrainConfig, run_dir: Path, hours: float | None = None, init: Path | None = None) -> None:
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.set_num_threads(config.threads)
    torch.manual_seed(config.seed)
    policy = ActorCritic(TrackingEnv.OBS_SIZE, TrackingEnv.ACT_SIZE, config.hidden, config.init_log_std)
    optimizer = torch.optim.Adam(policy.parameters(), lr=config.learning_rate)
    state = {"epoch": 0, "samples": 0, "seconds": 0.0, "assist": config.assist_start, "fall_rate": 10.0,
             "restarts": 0}
    num_envs = config.workers * config.envs_per_worker
    style = None
    if config.style_weight > 0:
        from .style import mocap_windows
        style = StyleReward(mocap_windows(), num_envs)
    checkpoint = run_dir / "checkpoint.pt"
    if checkpoint.exists():
        saved = torch.load(checkpoint, map_location="cpu", weights_only=True)
        policy.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        if style is not None and "style" in saved:  # else the discriminator starts afresh (style just turned on)
            style.load_state_dict(saved["style"])
        state = saved["state"]
        state["restarts"] += 1
        print(f"resumed from {checkpoint}: epoch {state['epoch']}, {state['samples']:,} samples, "
              f"assist {state['assist']:.3f}", flush=True)
    elif init is not None:  # a fresh machine: go on from the bundled policy (its optimiser state is not kept)
        from ..assets_check import verify_asset
        verify_asset(init)  # --init assets/pace/tracker.pt: a damaged bundle must not seed a run
        policy.load_state_dict(load_policy(init)[0].state_dict())
        saved = torch.load(init, map_location="cpu", weights_only=True)
        state.update(samples=int(saved["samples"]), seconds=float(saved["hours"]) * 3600, assist=float(saved["assist"]),
                     fall_rate=config.assist_lower_below)
        print(f"initialised from {init}: {state['samples']:,} samples, assist {state['assist']:.3f}", flush=True)
    (run_dir / "config.json").write_text(json.dumps(asdict(config), indent=2))
    pool = WorkerPool(config, seed=config.seed + 7919 * state["restarts"])
    pool.set_assist(state["assist"])
    obs = torch.from_numpy(pool.reset())
    if style is not None:
        style.restart(pool.pose_features(), np.arange(num_envs))
    log_file = _open_log(run_dir / "progress.csv")
    log = csv.writer(log_file)
    started = time.time()
    last_save = started
    base_seconds = state["seconds"]
    try:
        while state["samples"] < config.total_samples:
            if hours is not None and time.time() - started > hours * 3600:
                break
            epoch_start = time.time()
            buf_obs, buf_act, buf_logp, buf_rew, buf_done, buf_val = [], [], [], [], [], []
            falls = hits = 0
            forces, style_rewards = [], []
            for _ in range(config.steps_per_epoch):
                with torch.no_grad():
                    dist = policy.distribution(obs)
                    action = dist.sample()
                    buf_logp.append(dist.log_prob(action).sum(-1))
                    buf_val.append(policy.value(obs))
                next_obs, reward, term, trunc, final_obs, assist_force, frames, hit = pool.step(action.numpy())
                if style is not None:
                    r_style = style.step(frames[0])
                    style.restart(frames[1], np.flatnonzero(term | trunc))
                    style_rewards.append(r_style)
                    reward = reward + np.float32(config.style_weight) * r_style.astype(np.float32)
                reward = torch.from_numpy(reward)
                if trunc.any():  # a time limit is not a failure: bootstrap from where the episode was cut
                    done_rows = np.flatnonzero(term | trunc)
                    cut = torch.from_numpy(trunc[done_rows])
                    with torch.no_grad():
                        v_final = policy.value(torch.from_numpy(final_obs))
                    reward[torch.from_numpy(done_rows[cut.numpy()])] += config.gamma * v_final[cut]
                buf_obs.append(obs)
                buf_act.append(action)
                buf_rew.append(reward)
                buf_done.append(torch.from_numpy((term | trunc).astype(np.float32)))
                falls += int(term.sum())
                hits += int(hit.sum())
                forces.append(assist_force)
                obs = torch.from_numpy(next_obs)
            with torch.no_grad():
                last_value = policy.value(obs)
            values = torch.stack(buf_val)
            adv, returns = gae(torch.stack(buf_rew), values, torch.stack(buf_done), last_value, config.gamma,
                               config.lam)
            flat = lambda x: x.reshape((-1,) + x.shape[2:])  # noqa: E731
            all_obs = flat(torch.stack(buf_obs))
            stats = ppo_update(policy, optimizer, (all_obs, flat(torch.stack(buf_act)), flat(torch.stack(buf_logp)),
                                                   flat(adv), flat(returns)), config)
            policy.norm.update(all_obs)
            judged = round(style.update()["policy_judged_mocap"], 3) if style is not None else ""

            samples = config.steps_per_epoch * num_envs
            crowd_samples = config.steps_per_epoch * config.envs_per_worker * min(config.crowd_workers, config.workers) \
                if config.crowd else 0
            state["epoch"] += 1
            state["samples"] += samples
            state["seconds"] = base_seconds + time.time() - started
            fall_rate = falls / samples * 300.0
            state["fall_rate"] = 0.9 * state["fall_rate"] + 0.1 * fall_rate
            if state["fall_rate"] < config.assist_lower_below and state["assist"] > 0:
                state["assist"] = max(0.0, state["assist"] - config.assist_step)
            elif state["fall_rate"] > config.assist_raise_above and state["assist"] < 1:
                state["assist"] = min(1.0, state["assist"] + config.assist_step)
            pool.set_assist(state["assist"])
            forces = np.concatenate(forces)
            log.writerow([state["epoch"], state["samples"], round(state["seconds"] / 3600, 4),
                          round(float(torch.stack(buf_rew).mean()), 4), round(fall_rate, 3), round(state["assist"], 3),
                          round(float(forces.mean()), 1), round(float(forces.max()), 1), round(stats["kl"], 5),
                          f"{stats['lr']:.2e}", round(stats["value_loss"], 4),
                          round(samples / (time.time() - epoch_start)), round(stats["symmetry"], 5),
                          round(float(np.mean(style_rewards)), 4) if style_rewards else "", judged,
                          round(hits / crowd_samples * 300.0, 3) if crowd_samples else ""])
            log_file.flush()
            if state["epoch"] % 10 == 0:
                print(f"epoch {state['epoch']} samples {state['samples']:,} reward {torch.stack(buf_rew).mean():.3f} "
                      f"falls/10s {fall_rate:.2f} assist {state['assist']:.3f} force {forces.mean():.0f} N "
                      f"symmetry {stats['symmetry']:.4f}"
                      + (f" body contacts/10s {hits / crowd_samples * 300:.2f}" if crowd_samples else ""), flush=True)
            if state["epoch"] % config.refresh_clips_every == 0:
                pool.refresh()
                obs = torch.from_numpy(pool.reset())
                if style is not None:
                    style.restart(pool.pose_features(), np.arange(num_envs))
            if time.time() - last_save > config.checkpoint_minutes * 60:
                _save(policy, optimizer, state, config, run_dir, style)
                last_save = time.time()
    finally:
        _save(policy, optimizer, state, config, run_dir, style)
        log_file.close()
        pool.close()


LOG_COLUMNS = ["epoch", "samples", "hours", "reward", "falls_per_10s", "assist", "assist_force_mean", "assist_force_max",
               "kl", "lr", "value_loss", "samples_per_s", "symmetry", "style_reward", "policy_judged_mocap",
               "body_contacts_per_10s"]  # > 50 N contacts with another body, per 10 s of the crowd workers' bodies


def _open_log(path: Path):
    """progress.csv for appending; a log from before a column was added gets it (empty on its old rows)."""
    if path.exists():
        with path.open(newline="") as f:
            rows = list(csv.reader(f))
        if rows and rows[0] != LOG_COLUMNS:
            missing = len(LOG_COLUMNS) - len(rows[0])
            if rows[0] != LOG_COLUMNS[:len(rows[0])] or missing <= 0:
                raise ValueError(f"{path}: unknown columns {rows[0]} (expected {LOG_COLUMNS})")
            tmp = path.with_name(path.name + ".part")
            with tmp.open("w", newline="") as f:
                csv.writer(f).writerows([LOG_COLUMNS] + [r + [""] * missing for r in rows[1:]])
            tmp.replace(path)
        return path.open("a", newline="")
    log_file = path.open("w", newline="")
    csv.writer(log_file).writerow(LOG_COLUMNS)
    return log_file


def _save(policy, optimizer, state, config, run_dir: Path, style: StyleReward | None = None) -> None:
    tmp = run_dir / "checkpoint.pt.part"
    saved = {"model": policy.state_dict(), "optimizer": optimizer.state_dict(), "state": state}
    if style is not None:
        saved["style"] = style.state_dict()
    torch.save(saved, tmp)
    tmp.replace(run_dir / "checkpoint.pt")
    export_policy(policy, run_dir / "policy.pt", {
        "env": {"action_scale": ACTION_SCALE},
        "assist": float(state["assist"]), "samples": int(state["samples"]),
        "hours": round(state["seconds"] / 3600, 3), "train_config": json.dumps(asdict(config))})


ASSIST_LEVELS = (0.0, 0.05, 0.1, 0.15, 0.2, 0.25, 0.3, 0.4, 0.5, 0.6, 0.75, 1.0)
# falls per 10 s of simulated time the run-time assist level must stay under, on 64 bodies for 20 s each
# ground. The bundled 41.74 M tracker fell 0.17 / 0.03 / 0.00 times on flat ground and 0.38 / 0.21 / 0.03
# on terrain at levels 0.5 / 0.6 / 0.75; in the terrain evaluation (ORCA plans, 30 bodies) 3 fell at 0.6
# and none at 0.75. (At 0.1 on 32 bodies for 10 s, one terrain draw, it had passed at 0.6.)
CALIBRATION_FALLS = 0.05
CALIBRATION_TERRAIN_TILES = 6  # the training terrain's size (configs/pace_tracker.json)


def calibrate_assist(policy: ActorCritic, trained: float, envs: int = 64, steps: int = 600, seed: int = 12345,
                     cap_scales: bool = False) -> dict:
    """The lowest assist level (not below the trained one) at which the policy falls less than
    CALIBRATION_FALLS times per 10 s on fresh random paths and bodies, both on flat ground and on the
    procedural training terrain (flat alone let the 45.81 M policy through at level 0.50, which then fell
    on half the terrain evaluation's bodies); per level tried, the falls per 10 s on each ground (the worse
    one decides; a level stops being tried once its falls can no longer pass, "stopped" then says after
    how many seconds) and the mean force."""
    grounds = {"flat": 0, "terrain": CALIBRATION_TERRAIN_TILES}
    worlds = {name: TrackingEnv(EnvConfig(num_envs=envs, clips_per_body=2, terrain_tiles=tiles,
                                          assist_cap_scales=cap_scales, seed=seed))
              for name, tiles in grounds.items()}
    allowed = CALIBRATION_FALLS * envs * steps / 300  # falls a level may have over the whole rollout
    tried = {}
    for level in [round(trained, 3)] + [a for a in ASSIST_LEVELS if a > trained + 1e-9]:
        row, force, worst = {}, [], 0.0
        for name, env in worlds.items():
            falls, ran = _rollout_falls(policy, env, level, steps, allowed, force, seed)
            row[f"falls_per_10s_{name}"] = rate = round(falls / (envs * ran) * 300, 3)
            worst = max(worst, rate)
            if falls >= allowed:
                row["stopped"] = round(ran / 30.0, 2)
                break
        row["falls_per_10s"] = worst
        row["force_mean"] = round(float(np.mean(force)), 1)
        tried[level] = row
        if "stopped" not in row:
            return {"level": level, "tried": tried}
    return {"level": 1.0, "tried": tried}


def _rollout_falls(policy: ActorCritic, env: TrackingEnv, level: float, steps: int, allowed: float,
                   force: list, seed: int) -> tuple[int, int]:
    """Falls of the policy over up to `steps` control steps at assist `level` (stopping once they reach
    `allowed`) and the steps run; each step's mean assist force is appended to `force`. Every level starts
    from the same clips and frames (the env's draws re-seeded), so that levels differ by the assist alone."""
    env.assist = level
    env.rng = np.random.default_rng(seed)
    obs, falls = env.reset(), 0
    for step in range(1, steps + 1):
        with torch.no_grad():
            action = policy.act(torch.from_numpy(obs), deterministic=True).numpy()
        obs, _, term, _, info = env.step(action)
        falls += int(term.sum())
        force.append(info["assist_force"].mean())
        if falls >= allowed:
            break
    return falls, step


def bundle(run_dir: Path, assets: Path) -> dict:
    """Copy the run's exported policy into `assets` with its config, its log up to that policy, and a summary.

    The bundle's run-time assist is calibrated (`calibrate_assist`): the trained level is where the policy
    still falls now and then, which a rollout would show as falling characters."""
    data = torch.load(run_dir / "policy.pt", map_location="cpu", weights_only=True)
    policy = load_policy(run_dir / "policy.pt")[0]
    calibration = calibrate_assist(policy, float(data["assist"]), cap_scales=assist_cap_scales(data))
    assets.mkdir(parents=True, exist_ok=True)
    with (run_dir / "progress.csv").open() as f:
        rows = list(csv.reader(f))
    kept = [rows[0]] + [r for r in rows[1:] if int(r[1]) <= data["samples"]]
    with (assets / "train_log.csv").open("w", newline="") as f:
        csv.writer(f).writerows(kept)
    last = dict(zip(rows[0], kept[-1]))
    summary = {"samples": data["samples"], "hours": data["hours"], "trained_assist": round(data["assist"], 3),
               "run_assist": calibration["level"], "calibration": calibration["tried"],
               "epochs": int(last["epoch"]), "assist_force_mean_newtons": float(last["assist_force_mean"]),
               "falls_per_10s_last_epoch": float(last["falls_per_10s"])}
    (assets / "config.json").write_text(json.dumps(json.loads(data["train_config"]), indent=2) + "\n")
    (assets / "bundled.json").write_text(json.dumps(summary, indent=2) + "\n")
    export_policy(policy, assets / "tracker.pt", {**{k: v for k, v in data.items() if k not in ("model", "policy")},
                                                  "run_assist": float(calibration["level"])})
    plot_progress(assets / "train_log.csv", assets / "training_curves.png")
    from ..assets_check import update_checksums
    update_checksums(assets)  # the new tracker.pt and config.json pass verify_asset on load
    return summary


def plot_progress(log_csv: Path, out_png: Path) -> Path:
    """Reward, falls per 10 s, assist level and assist force against samples, from a progress.csv."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    with Path(log_csv).open() as f:
        rows = list(csv.DictReader(f))
    samples = np.array([float(r["samples"]) for r in rows]) / 1e6
    fig, axes = plt.subplots(1, 4, figsize=(16, 3.2), dpi=100)
    for ax, key, label in zip(axes, ("reward", "falls_per_10s", "assist", "assist_force_mean"),
                              ("reward per step", "falls per 10 s", "assist level", "assist force (N)")):
        values = np.array([float(r[key]) for r in rows])
        ax.plot(samples, values, lw=0.6, alpha=0.4)
        k = max(1, len(values) // 50)
        ax.plot(samples[k - 1:], np.convolve(values, np.ones(k) / k, mode="valid"), lw=1.5)
        ax.set_xlabel("samples (M)")
        ax.set_title(label)
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(out_png)
    plt.close(fig)
    return out_png


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m trace_pace_addon train pace", description=__doc__.split("\n\n")[0])
    p.add_argument("--config", help="JSON training config (configs/pace_tracker.json)")
    p.add_argument("--run", required=True, help="run folder: checkpoint, progress.csv, policy.pt (resumed)")
    p.add_argument("--hours", type=float, default=None, help="stop after this many hours of wall time")
    p.add_argument("--bundle", metavar="ASSETS", help="instead of training, copy the run's policy to ASSETS")
    p.add_argument("--init", help="with no checkpoint in --run, start from this policy file (e.g. the bundled "
                                  "assets/pace/tracker.pt) and its sample count and assist level")
    args = p.parse_args(argv)
    if args.bundle:
        print(json.dumps(bundle(Path(args.run), Path(args.bundle))))
        return 0
    if not args.config:
        p.error("--config is required for training")
    train(TrainConfig.load(args.config), Path(args.run), args.hours, Path(args.init) if args.init else None)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
