"""Why a trained Go2 skill's episodes end in a fall: per world, the first episode's end (success, fall, time-out)
and, for a fall, which part of the `robot_falling` rule fired on that step (base contact, thigh contact, tilt
beyond 60 degrees), with the step, the base's height above the terrain and its nose-down pitch then; and the
nose-down pitch's quantiles over every control step of the first episodes (a gait's posture against a stumble).
`--nudge RAD` adds +-RAD to every joint target of the first control step only (a fixed sign pattern): how often a
world's end changes under a perturbation far below any physical effect measures how chaotic the episodes are, the
yardstick for a CPU/GPU comparison of the same starts (benchmarks/paired_ends.py).

    python benchmarks/fall_causes.py --task 1d-cube-rough --worlds 32 \
        --skill results/gpu/canonical14-conquer-s0/stages/01-1d-cube-rough/train/skill.safetensors \
        --backbone results/gpu/canonical14-conquer-s0/stages/base/backbone.safetensors --json OUT.json
"""

import argparse
import json
import time

import torch

from conquer_rl.train import card_name, load_policy
from conquer_sim import quiet_warp
from conquer_sim.env import PushEnv
from conquer_sim.mdp import terminations as term


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--task", default="1d-cube-rough")
    ap.add_argument("--worlds", type=int, default=32)
    ap.add_argument("--skill", required=True)
    ap.add_argument("--backbone", default=None, help="default: backbone.safetensors beside the skill")
    ap.add_argument("--seed", type=int, default=10_000, help="env seed (the stream's evaluation seed)")
    ap.add_argument("--device", default="cpu",
                    help="cpu or cuda (one seed draws other episodes on each: torch's CPU and CUDA generators differ)")
    ap.add_argument("--host-draws", action="store_true",
                    help="draw the episodes on the CPU generator, so cuda runs the CPU's episodes of --seed")
    ap.add_argument("--nudge", type=float, default=0.0, metavar="RAD",
                    help="add +-RAD (fixed signs) to every joint target of the first control step")
    ap.add_argument("--json", default=None)
    a = ap.parse_args()
    quiet_warp()
    env = PushEnv(a.task, num_envs=a.worlds, device=a.device, seed=a.seed, compile=False, host_draws=a.host_draws)
    policy = load_policy(a.skill, a.task, a.backbone, a.device).merged_net()
    E, n = env.num_envs, env.num_robots
    names = env.scene.body_names
    base = [names.index("base")]
    thighs = [i for i, b in enumerate(names) if b.endswith("_thigh")]
    first_end = [None] * E
    pitches = []  # nose-down pitch (deg) of every robot of every world still in its first episode, per step
    obs = env.reset()
    t0 = time.perf_counter()
    for step in range(1, env.max_episode_steps + 1):
        with torch.no_grad():
            actions = policy(obs["policy"].reshape(E * n, -1)).reshape(E, n, -1)
        if step == 1 and a.nudge:
            signs = torch.randn(actions.shape, generator=torch.Generator().manual_seed(0)).sign()
            actions = actions + a.nudge * signs.to(actions.device)
        env._actuate(actions)  # step() in its parts, to read the rule's inputs of this step
        tf = env.sim.terrain_forces().norm(dim=-1)  # (E, n, bodies) N
        st = env._gather()
        tilted = term.tilted(term.projected_gravity_z(st.base_quat)).any(-1)  # the parts of term.fallen
        base_touch = term.touching(tf[..., base]).any(-1)
        thigh_touch = term.touching(tf[..., thighs]).any(-1)
        height = (st.base_pos[..., 2] - env.scene.height_at(st.base_pos[..., :2])).min(-1).values
        x, y, z, w = st.base_quat.unbind(-1)  # xyzw; the body x axis' world z is 2 (xz - wy)
        pitch = torch.rad2deg(-torch.asin((2.0 * (x * z - w * y)).clamp(-1.0, 1.0))).max(-1).values
        running = torch.tensor([e is None for e in first_end], device=pitch.device)
        pitches.append(pitch[running])
        ends = env._evaluate_step()[3]
        info = env._record_episode_ends(*ends)
        done, success, fall = ends[:3]
        for w in torch.nonzero(done).flatten().tolist():
            if first_end[w] is None:
                end = "success" if success[w] else "fall" if fall[w] else "time_out"
                first_end[w] = {"end": end, "step": step}
                if end == "fall":
                    first_end[w].update(base_contact=bool(base_touch[w]), thigh_contact=bool(thigh_touch[w]),
                                        tilt=bool(tilted[w]), base_height_m=round(float(height[w]), 3),
                                        pitch_deg=round(float(pitch[w]), 1))
        env._reset_worlds(info["episode_done"])
        obs = env._observe_all()
        if all(e is not None for e in first_end):
            break
    falls = [e for e in first_end if e and e["end"] == "fall"]
    summary = {
        "task": a.task, "skill": a.skill, "worlds": E, "seed": a.seed, "host_draws": a.host_draws, "nudge_rad": a.nudge,
        "device": card_name(a.device),
        "wall_s": round(time.perf_counter() - t0, 1),
        "ends": {k: sum(1 for e in first_end if e and e["end"] == k) for k in ("success", "fall", "time_out")},
        "falls_with": {k: sum(e[k] for e in falls) for k in ("base_contact", "thigh_contact", "tilt")},
        "falls_by_thigh_contact_only": sum(e["thigh_contact"] and not e["base_contact"] and not e["tilt"] for e in falls),
        "fall_steps": sorted(e["step"] for e in falls),
        "pitch_deg_p10_p50_p90": [round(float(v), 1) for v in torch.quantile(
            torch.cat(pitches).cpu(), torch.tensor([0.1, 0.5, 0.9]))],
        "fall_pitch_deg": sorted(e["pitch_deg"] for e in falls),
        "worlds_detail": first_end,
    }
    print(json.dumps({k: v for k, v in summary.items() if k != "worlds_detail"}))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(summary, f, indent=1)


if __name__ == "__main__":
    main()
