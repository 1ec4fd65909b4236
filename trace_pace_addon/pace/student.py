"""The PACER-observation student: a controller that sees the plan and the terrain, not the kinematic reference.

Step 3 of the CPU route in reference/PACER.md. The tracker (the teacher, `train.py`) plays a motion-matched
reference; the student gets PACER's own observation and is distilled from the teacher with DAgger-style
supervised updates, as PHC / PULSE do (far fewer samples than RL from scratch):

    python -m trace_pace_addon train pace-student --config configs/pace_student.json --run runs/pace_student

Observation (`student_observation`): the tracker's self state (pelvis height, rotation, velocities, hinge
angles and velocities, key bodies; heading frame), body shape and assist level; PACER's trajectory (the
plan's next 10 points 0.5 s apart in the heading frame, with their terrain height: `value.trajectory_observation`);
and a GRID x GRID height map over GRID_EXTENT metres, centred on the pelvis and heading-aligned, of the
terrain relative to the ground under the body. With the crowd map (PACER's crowd variant, `crowd_map`),
the humanoids it can meet are painted into that map as discs of AGENT_RADIUS at their height, and two more
GRID x GRID maps hold their planar velocity in the heading frame. Action: the 69 PD targets in radians.

Each epoch the bodies are driven by the student, or, with probability `beta` (1 at the start, down to 0
over `teacher_epochs`), by the teacher; the teacher labels every visited state with its PD targets, and
the student regresses them over a buffer of the most recent `buffer` labelled states. The run checkpoints
and resumes like the tracker's, and exports RUN/student.pt.
"""
from __future__ import annotations

import argparse
import csv
import json
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from torch import nn

from .env import ACTION_SCALE, EnvConfig, Tracker, TrackingEnv, heading_of_root
from .humanoid import NUM_HINGES
from .policy import RunningNorm, mlp
from .train import Processes
from .value import POINTS, trajectory_observation

SELF_SIZE = 1 + 6 + 6 + 2 * NUM_HINGES + 15  # the self-state block that starts Tracker.observe
SHAPE_AND_ASSIST = 11  # the block that ends it
GRID, GRID_EXTENT = 16, 3.2  # height map cells a side, metres a side
HEIGHT_CLIP = 1.0  # m: terrain further above or below the body's ground reads as this
OBS_SIZE = SELF_SIZE + SHAPE_AND_ASSIST + 3 * POINTS + GRID * GRID
CROWD_OBS_SIZE = OBS_SIZE + 2 * GRID * GRID  # with the crowd map's two velocity maps
AGENT_RADIUS = 0.3  # m: a humanoid's disc in the crowd map
_CELLS = (np.arange(GRID) + 0.5) / GRID * GRID_EXTENT - GRID_EXTENT / 2
GRID_POINTS = np.stack(np.meshgrid(_CELLS, _CELLS, indexing="ij"), -1).reshape(-1, 2)  # heading frame, x forward


def _grid_world(pos: np.ndarray, heading: np.ndarray) -> np.ndarray:
    """(N, GRID * GRID, 2) world points of each body's heading-aligned grid."""
    c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
    gx, gy = GRID_POINTS[None, :, 0], GRID_POINTS[None, :, 1]
    return pos[:, None, :2] + np.stack([c * gx - s * gy, s * gx + c * gy], -1)


def _terrain_map(tracker: Tracker, pos: np.ndarray, world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The height map over the grid points `world` (N, G, 2), clipped, and the ground under each body (N,)."""
    hf = tracker.world.heightfield
    ground = hf.height_at(pos[:, :2])
    rel = hf.height_at(world.reshape(-1, 2)).reshape(len(pos), -1) - ground[:, None]
    return np.clip(rel, -HEIGHT_CLIP, HEIGHT_CLIP), ground


def height_map(tracker: Tracker) -> np.ndarray:
    """(N, GRID * GRID) terrain heights around each pelvis, relative to the ground under it."""
    pos, quat = tracker.state()[:2]
    return _terrain_map(tracker, pos, _grid_world(pos, heading_of_root(quat)))[0]


def crowd_map(tracker: Tracker) -> np.ndarray:
    """(N, 3 * GRID * GRID): the height map with the other humanoids painted in (a disc of AGENT_RADIUS round
    each pelvis, at the top of its head above the body's ground, clipped as the terrain is), then the
    painted humanoid's planar velocity in the body's heading frame (x, then y; 0 off the discs). Only
    humanoids the body can touch are painted: none in worlds that keep them apart."""
    pos, quat, _, vel = tracker.state()[:4]
    heading = heading_of_root(quat)
    world = _grid_world(pos, heading)  # (N, G, 2)
    heights, ground = _terrain_map(tracker, pos, world)
    n = len(heights)
    vel_maps = np.zeros((n, 2, GRID * GRID))
    if tracker.world.agents_collide and n > 1:
        dist = np.linalg.norm(world[:, :, None] - pos[None, None, :, :2], axis=-1)  # (N, G, N)
        dist[np.arange(n), :, np.arange(n)] = np.inf
        nearest = dist.argmin(-1)  # (N, G)
        on = np.take_along_axis(dist, nearest[..., None], -1)[..., 0] < AGENT_RADIUS
        tops = ground + np.array([shape.height for shape in tracker.shapes])  # (N,)
        rel_top = np.clip(tops[nearest] - ground[:, None], -HEIGHT_CLIP, HEIGHT_CLIP)
        heights = np.where(on, np.maximum(heights, rel_top), heights)
        c, s = np.cos(heading)[:, None], np.sin(heading)[:, None]
        v = vel[nearest, :2]  # (N, G, 2) world
        local = np.stack([c * v[..., 0] + s * v[..., 1], -s * v[..., 0] + c * v[..., 1]], 1)  # (N, 2, G)
        vel_maps = np.where(on[:, None], local, 0.0)
    return np.concatenate([heights, vel_maps.reshape(n, -1)], axis=1)


def student_observation(tracker: Tracker, teacher_obs: np.ndarray | None = None, crowd: bool = False) -> np.ndarray:
    """(N, OBS_SIZE) PACER's observation, (N, CROWD_OBS_SIZE) with `crowd` (the crowd map); `teacher_obs`
    (Tracker.observe) when already computed."""
    teacher_obs = tracker.observe() if teacher_obs is None else teacher_obs
    points, heights = trajectory_observation(tracker)
    around = crowd_map(tracker) if crowd else height_map(tracker)
    return np.concatenate([teacher_obs[:, :SELF_SIZE], teacher_obs[:, -SHAPE_AND_ASSIST:],
                           points.reshape(len(points), -1), heights, around], axis=1).astype(np.float32)


def observation_size(crowd_map: bool) -> int:
    return CROWD_OBS_SIZE if crowd_map else OBS_SIZE


class Student(nn.Module):
    """Observation -> PD targets (radians), with a running observation normaliser. `crowd_map`: it observes
    the crowd map (files from before the map have none)."""

    def __init__(self, obs_size: int = OBS_SIZE, act_size: int = NUM_HINGES, hidden=(512, 256),
                 crowd_map: bool = False):
        super().__init__()
        if obs_size != observation_size(crowd_map):
            raise ValueError(f"a student {'with' if crowd_map else 'without'} the crowd map observes "
                             f"{observation_size(crowd_map)} values, not {obs_size}")
        self.obs_size, self.act_size, self.hidden, self.crowd_map = obs_size, act_size, tuple(hidden), crowd_map
        self.norm = RunningNorm(obs_size)
        self.net = mlp([obs_size, *hidden, act_size])

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        return self.net(self.norm(obs))

    def config(self) -> dict:
        return {"obs_size": self.obs_size, "act_size": self.act_size, "hidden": list(self.hidden),
                "crowd_map": self.crowd_map}


def residual_actions(tracker: Tracker, targets: np.ndarray) -> np.ndarray:
    """PD targets as the tracker's residual actions (what `Tracker.advance` takes)."""
    return (targets - tracker.reference_targets()) / ACTION_SCALE


def teacher_targets(tracker: Tracker, teacher, teacher_obs: np.ndarray) -> np.ndarray:
    """The teacher's PD targets: the next reference pose plus its residual (clipped as `advance` does)."""
    with torch.no_grad():
        action = teacher.act(torch.from_numpy(teacher_obs), deterministic=True).numpy()
    return tracker.reference_targets() + ACTION_SCALE * np.clip(action, -4.0, 4.0)


@dataclass
class StudentConfig:
    teacher: str = "assets/pace/tracker.pt"
    workers: int = 2
    envs_per_worker: int = 32
    clips_per_body: int = 8
    max_speed: float = 2.0
    terrain_tiles: int = 6
    # the first `crowd_workers` workers distil on crowds of `crowd` colliding bodies on flat ground, as the
    # tracker's run trains (train.TrainConfig); `crowd_map`: the student sees them (PACER's crowd variant)
    crowd: int = 0
    crowd_workers: int = 0
    crowd_map: bool = False
    refresh_clips_every: int = 100  # epochs
    steps_per_epoch: int = 32
    teacher_epochs: int = 200  # beta falls from 1 to 0 over these epochs
    buffer: int = 200_000  # labelled states kept (the most recent)
    updates_per_epoch: int = 8
    batch: int = 2048
    learning_rate: float = 3e-4
    hidden: list = field(default_factory=lambda: [512, 256])
    total_samples: int = 20_000_000
    checkpoint_minutes: float = 5.0
    seed: int = 0

    @classmethod
    def load(cls, path) -> "StudentConfig":
        data = json.loads(Path(path).read_text())
        unknown = set(data) - {f.name for f in fields(cls)}
        if unknown:
            raise ValueError(f"{path}: unknown field(s) {', '.join(sorted(unknown))}")
        return cls(**data)


class StudentControl:
    """The student as a controller (follow.load_controller): PD targets as the tracker's residual actions."""

    def __init__(self, student: Student):
        self.student = student

    def __call__(self, tracker: Tracker) -> np.ndarray:
        with torch.no_grad():
            obs = student_observation(tracker, crowd=self.student.crowd_map)
            targets = self.student(torch.from_numpy(obs)).numpy()
        return residual_actions(tracker, targets)


def _teacher(path):
    from .follow import load_tracker
    from .train import assist_cap_scales
    policy, meta = load_tracker(path)
    return policy, float(meta.get("run_assist", meta.get("assist", 0.0))), assist_cap_scales(meta)


def _worker(conn, env_config: EnvConfig, teacher_path: str, crowd_map: bool) -> None:
    """A TrackingEnv whose states the teacher labels here, next to the physics (one message per step)."""
    torch.set_num_threads(1)
    teacher, assist, _ = _teacher(teacher_path)
    env = TrackingEnv(env_config)
    env.assist = assist

    def labelled():
        obs = env.observe()
        return student_observation(env, obs, crowd_map), teacher_targets(env, teacher, obs).astype(np.float32)

    while True:
        command, payload = conn.recv()
        if command == "reset":
            env.reset()
            conn.send(labelled())
        elif command == "step":
            _, _, term, _, info = env.step(residual_actions(env, payload))
            conn.send((*labelled(), term, info["assist_force"]))
        elif command == "refresh":
            env.refresh_clips()
            env.reset()
            conn.send(labelled())
        elif command == "close":
            conn.close()
            return


class _Pool(Processes):
    """The distillation's TrackingEnvs with their teachers, in processes; answers concatenated over them."""

    def __init__(self, config: StudentConfig, cap_scales: bool, seed: int):
        def env(w: int) -> EnvConfig:
            crowd = config.crowd if w < config.crowd_workers else 0
            return EnvConfig(num_envs=config.envs_per_worker, clips_per_body=config.clips_per_body,
                             max_speed=config.max_speed, terrain_tiles=0 if crowd else config.terrain_tiles,
                             assist_cap_scales=cap_scales, crowd=crowd, seed=seed * 1000 + w)
        super().__init__(_worker, [(env(w), config.teacher, config.crowd_map) for w in range(config.workers)])

    def _gather(self, command, payloads=None):
        parts = self._all(command, payloads)
        return [np.concatenate([p[i] for p in parts]) for i in range(len(parts[0]))]

    def reset(self):
        return self._gather("reset")

    def refresh(self):
        return self._gather("refresh")

    def step(self, targets: np.ndarray):
        return self._gather("step", np.split(targets, len(self.conns)))


class _Buffer:
    """The most recent `size` labelled states, in preallocated rings (an epoch adds to them in place)."""

    def __init__(self, size: int, obs_size: int = OBS_SIZE):
        self.obs, self.labels = torch.zeros((size, obs_size)), torch.zeros((size, NUM_HINGES))
        self.next, self.filled = 0, 0

    def add(self, obs: torch.Tensor, labels: torch.Tensor) -> None:
        size = len(self.obs)
        obs, labels = obs[-size:], labels[-size:]
        rows = (self.next + torch.arange(len(obs))) % size
        self.obs[rows], self.labels[rows] = obs, labels
        self.next = (self.next + len(obs)) % size
        self.filled = min(size, self.filled + len(obs))

    def sample(self, count: int) -> tuple[torch.Tensor, torch.Tensor]:
        rows = torch.randint(self.filled, (count,))
        return self.obs[rows], self.labels[rows]


LOG_COLUMNS = ["epoch", "samples", "hours", "beta", "loss", "falls_per_10s", "student_share", "assist_force_mean"]


def distil(config: StudentConfig, run_dir: Path, hours: float | None = None) -> dict:
    """Run (or resume) the distillation in `run_dir`; returns the last epoch's log row."""
    run_dir.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(config.seed)
    rng = np.random.default_rng(config.seed)
    student = Student(observation_size(config.crowd_map), hidden=config.hidden, crowd_map=config.crowd_map)
    optimizer = torch.optim.Adam(student.parameters(), lr=config.learning_rate)
    state = {"epoch": 0, "samples": 0, "seconds": 0.0, "restarts": 0}
    checkpoint = run_dir / "checkpoint.pt"
    if checkpoint.exists():
        saved = torch.load(checkpoint, map_location="cpu", weights_only=True)
        student.load_state_dict(saved["model"])
        optimizer.load_state_dict(saved["optimizer"])
        state = saved["state"]
        state["restarts"] += 1
        rng = np.random.default_rng([config.seed, state["restarts"]])
        print(f"resumed from {checkpoint}: epoch {state['epoch']}, {state['samples']:,} samples", flush=True)
    _, assist, cap_scales = _teacher(config.teacher)
    meta = {"assist": assist, "assist_cap_scales": cap_scales}
    (run_dir / "config.json").write_text(json.dumps(asdict(config), indent=2))
    pool = _Pool(config, cap_scales, seed=config.seed + 7919 * state["restarts"])
    obs, labels = pool.reset()
    new_log = not (run_dir / "progress.csv").exists()
    log_file = (run_dir / "progress.csv").open("a", newline="")
    log = csv.writer(log_file)
    if new_log:
        log.writerow(LOG_COLUMNS)
    buffer = _Buffer(config.buffer, student.obs_size)
    started = last_save = time.time()
    base_seconds = state["seconds"]
    row: dict = {}
    try:
        while state["samples"] < config.total_samples:
            if hours is not None and time.time() - started > hours * 3600:
                break
            beta = max(0.0, 1.0 - state["epoch"] / max(config.teacher_epochs, 1))
            falls, forces, driven, seen_obs, seen_lab = 0, [], 0, [], []
            for _ in range(config.steps_per_epoch):
                with torch.no_grad():
                    mine = student(torch.from_numpy(obs)).numpy()
                by_student = rng.random(len(obs)) >= beta
                driven += int(by_student.sum())
                seen_obs.append(obs)
                seen_lab.append(labels)
                obs, labels, term, force = pool.step(np.where(by_student[:, None], mine, labels))
                falls += int(term.sum())
                forces.append(force)
            new_obs = torch.from_numpy(np.concatenate(seen_obs))
            student.norm.update(new_obs)
            buffer.add(new_obs, torch.from_numpy(np.concatenate(seen_lab)))
            losses = []
            for _ in range(config.updates_per_epoch):
                batch_obs, batch_labels = buffer.sample(config.batch)
                loss = ((student(batch_obs) - batch_labels) ** 2).mean()
                optimizer.zero_grad()
                loss.backward()
                optimizer.step()
                losses.append(loss.item())
            samples = len(new_obs)
            state["epoch"] += 1
            state["samples"] += samples
            state["seconds"] = base_seconds + time.time() - started
            row = {"epoch": state["epoch"], "samples": state["samples"], "hours": round(state["seconds"] / 3600, 4),
                   "beta": round(beta, 3), "loss": round(float(np.mean(losses)), 5),
                   "falls_per_10s": round(falls / samples * 300.0, 3), "student_share": round(driven / samples, 3),
                   "assist_force_mean": round(float(np.concatenate(forces).mean()), 1)}
            log.writerow([row[c] for c in LOG_COLUMNS])
            log_file.flush()
            if state["epoch"] % 10 == 0:
                print(" ".join(f"{k} {v}" for k, v in row.items()), flush=True)
            if state["epoch"] % config.refresh_clips_every == 0:
                obs, labels = pool.refresh()
            if time.time() - last_save > config.checkpoint_minutes * 60:
                _save(student, optimizer, state, config, meta, run_dir)
                last_save = time.time()
    finally:
        _save(student, optimizer, state, config, meta, run_dir)
        log_file.close()
        pool.close()
    return row


def _save(student, optimizer, state, config, meta: dict, run_dir: Path) -> None:
    tmp = run_dir / "checkpoint.pt.part"
    torch.save({"model": student.state_dict(), "optimizer": optimizer.state_dict(), "state": state}, tmp)
    tmp.replace(run_dir / "checkpoint.pt")
    tmp = run_dir / "student.pt.part"
    torch.save({"model": student.state_dict(), "student": student.config(), **meta,
                "samples": int(state["samples"]), "hours": round(state["seconds"] / 3600, 3),
                "train_config": json.dumps(asdict(config))}, tmp)
    tmp.replace(run_dir / "student.pt")


def is_student_file(path) -> bool:
    """Whether a policy file holds a student (else a tracker); unreadable files are the loaders' to report."""
    from ..errors import UNREADABLE
    try:
        return "student" in torch.load(path, map_location="cpu", weights_only=True)
    except UNREADABLE:
        return False


def load_student(path) -> tuple[Student, dict]:
    from ..errors import UNREADABLE, unreadable_asset
    try:
        data = torch.load(path, map_location="cpu", weights_only=True)
        student = Student(**{k: v for k, v in data["student"].items()})
        student.load_state_dict(data["model"])
    except UNREADABLE as e:
        raise unreadable_asset("physics student", path, e, "train one with `train pace-student`") from None
    student.eval()
    return student, data


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m trace_pace_addon train pace-student",
                                description=__doc__.split("\n\n")[0])
    p.add_argument("--config", required=True, help="JSON config (configs/pace_student.json)")
    p.add_argument("--run", required=True, help="run folder: checkpoint, progress.csv, student.pt (resumed)")
    p.add_argument("--hours", type=float, default=None, help="stop after this many hours of wall time")
    args = p.parse_args(argv)
    torch.set_num_threads(1)
    print(json.dumps(distil(StudentConfig.load(args.config), Path(args.run), args.hours)))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
