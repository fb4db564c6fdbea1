"""Does a success model rank pendulum states the way the task does? (diagnosis, ground truth)

Renders the pendulum at angles 0 (upright) to 180 deg in 20-deg steps and a few velocities,
encodes each two-frame observation with the model (as the live encoder does), and prints the
success model's planning reward log p(solved | s, a = 0) beside the simulator's dense reward.
A planner climbs log p, so it must fall from upright all the way down: the row "worst angle"
says where it is lowest, and if that is not 180 deg the hanging pendulum is a local optimum the
planner is unlikely to leave (the labels say where success is, not how failure ranks far from
it). Needs a simulator; `dlgpd train-reward`'s held-out AUC does not see this.

With ``--swingup EVIDENCE_BAG`` it also flies one swing-up with the dense-reward controller
(the live CEM+iLQR at full iterations, 50 evidence rollouts, start seed 0) and compares the
success model's log p summed over the planning horizon along it with hanging still for as
long: if hanging scores higher, the planning objective itself prefers hanging.

usage: python tools/success_probe.py MODEL SUCCESS_JSON [--velocities 0 2 -4]
       [--swingup bags/pendulum_evidence]
"""

from __future__ import annotations

import argparse
import json
import math

import numpy as np
import torch
from gp_dynamics.model import load_model
from gp_dynamics.success import SuccessModel
from latent_encoder.preprocess import frames_to_tensor, stack_pairs

from sim_bridge.config import SimConfig
from sim_bridge.env import PendulumEnv
from sim_bridge.pendulum import DT, reward

ANGLES_DEG = range(0, 181, 20)


def probe(model, success: SuccessModel, velocities) -> dict:
    """{velocity: [(angle_deg, dense reward, log p), ...]} for ``ANGLES_DEG``."""
    env = PendulumEnv(image_size=SimConfig().image_size)
    action = np.zeros((1, success.action_dim))
    table = {}
    for velocity in velocities:
        rows = []
        for deg in ANGLES_DEG:
            theta = math.radians(deg)
            frames = []
            for angle in (theta - velocity * DT, theta):  # the previous frame one step back
                env.set_state(angle, velocity)
                frames.append(env.render())
            pair = frames_to_tensor(np.stack(frames), model.network.resolution)
            latent = model.encode_mean(stack_pairs(pair)).double().numpy()
            rows.append(
                (
                    deg,
                    reward(theta, velocity, 0.0),
                    float(success.log_probability(latent, action)[0]),
                )
            )
        table[velocity] = rows
    return table


def swingup_windows(loaded, success: SuccessModel, evidence: str) -> tuple[float, list]:
    """(hanging still, [swing-up windows]): log p summed over horizon-long windows."""
    from gp_dynamics.data import load_rollouts, select_rollouts
    from gp_dynamics.evidence import build_evidence
    from gp_dynamics.model import mean_snapshots
    from gp_dynamics.posterior import FusedMean

    from dlgpd_bringup.evaluate_cmd import CEM_PRESETS
    from dlgpd_bringup.evaluation import run_trial

    model = loaded.model
    pool = load_rollouts([evidence], model.network.resolution)
    chosen = select_rollouts(pool, 50, 0)
    dynamics = FusedMean(
        *mean_snapshots(model, build_evidence(model, chosen, checkpoint_id=loaded.checkpoint_id))
    )
    frames = []
    cem = CEM_PRESETS["fast"]
    run_trial(
        loaded,
        dynamics,
        cem,
        "standard",
        0,
        method="cem_ilqr",
        on_frame=lambda latent, action, *_: frames.append((latent, action)),
    )
    latents = np.stack([f[0] for f in frames])
    actions = np.stack([f[1] for f in frames])
    logp = success.log_probability(latents, actions)
    h = cem.horizon
    hanging = success.log_probability(
        np.repeat(latents[:1], h, 0), np.zeros((h, success.action_dim))
    )
    windows = [float(logp[k : k + h].sum()) for k in range(0, len(logp) - h + 1, h)]
    return float(hanging.sum()), windows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model")
    parser.add_argument("success")
    parser.add_argument("--velocities", type=float, nargs="+", default=[0.0, 2.0, -4.0])
    parser.add_argument("--swingup", default=None, metavar="EVIDENCE_BAG")
    args = parser.parse_args()
    torch.set_num_threads(1)
    loaded = load_model(args.model)
    model = loaded.model
    record = json.loads(open(args.success).read())
    success = SuccessModel.from_dict(record["success_model"])
    for velocity, rows in probe(model, success, args.velocities).items():
        print(f"velocity {velocity:+.1f} rad/s:  angle deg  dense reward  log p")
        for deg, dense, logp in rows:
            print(f"  {deg:26d}  {dense:12.2f}  {logp:6.2f}")
        worst = min(rows, key=lambda r: r[2])[0]
        verdict = "falls all the way down" if worst == 180 else "hanging is a local optimum"
        print(f"  worst angle {worst} deg: log p {verdict}")
    if args.swingup:
        hanging, windows = swingup_windows(loaded, success, args.swingup)
        print(
            f"log p over the planning horizon: hanging still {hanging:.1f}; the dense "
            f"controller's swing-up, window by window: {', '.join(f'{w:.1f}' for w in windows)}"
            + (" - the objective prefers hanging" if hanging > windows[0] else "")
        )


if __name__ == "__main__":
    main()
