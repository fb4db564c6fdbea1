"""Does a success model rank pendulum states the way the task does? (diagnosis, ground truth)

Renders the pendulum at angles 0 (upright) to 180 deg in 20-deg steps and a few velocities,
encodes each two-frame observation with the model (as the live encoder does), and prints the
success model's planning reward log p(solved | s, a = 0) beside the simulator's dense reward.
A planner climbs log p, so it must fall from upright all the way down: the row "worst angle"
says where it is lowest, and if that is not 180 deg the hanging pendulum is a local optimum the
planner is unlikely to leave (the labels say where success is, not how failure ranks far from
it). Needs a simulator; `dlgpd train-reward`'s held-out AUC does not see this.

usage: python tools/success_probe.py MODEL SUCCESS_JSON [--velocities 0 2 -4]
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


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model")
    parser.add_argument("success")
    parser.add_argument("--velocities", type=float, nargs="+", default=[0.0, 2.0, -4.0])
    args = parser.parse_args()
    torch.set_num_threads(1)
    model = load_model(args.model).model
    record = json.loads(open(args.success).read())
    success = SuccessModel.from_dict(record["success_model"])
    for velocity, rows in probe(model, success, args.velocities).items():
        print(f"velocity {velocity:+.1f} rad/s:  angle deg  dense reward  log p")
        for deg, dense, logp in rows:
            print(f"  {deg:26d}  {dense:12.2f}  {logp:6.2f}")
        worst = min(rows, key=lambda r: r[2])[0]
        verdict = "falls all the way down" if worst == 180 else "hanging is a local optimum"
        print(f"  worst angle {worst} deg: log p {verdict}")


if __name__ == "__main__":
    main()
