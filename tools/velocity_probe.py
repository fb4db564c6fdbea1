"""Where does a model's latent space encode the pendulum's velocity? (diagnosis, ground truth)

For each model folder: the k-NN R^2 of (cos, sin, theta_dot) from the latent means of the
bag's rollouts, and per eighth of the circle (bin centres printed, 0 = upright) the latent
displacement per unit of velocity: the norm of the velocity coefficient of a local linear fit
latent ~ angle + velocity, times the velocity's spread in the bin, in units of the latent's own
spread (latents standardised first). A value far below the others marks velocity layers
squeezed together there. Uses the bag's joint_states, so it needs a simulator's recording; the
fitness verdict of `dlgpd train` does not use it.

usage: python tools/velocity_probe.py [--bag bags/pendulum_evidence] [--rollouts 100] MODEL...
"""

from __future__ import annotations

import argparse
import math

import numpy as np
import torch
from gp_dynamics.data import load_rollouts
from gp_dynamics.model import load_model
from gp_dynamics.training import state_decodability

BINS = 8


def velocity_spread_per_bin(latents: np.ndarray, angle: np.ndarray, velocity: np.ndarray):
    """Latent displacement per unit velocity in each of ``BINS`` angle bins (see module doc)."""
    z = (latents - latents.mean(0)) / latents.std(0)
    out = []
    for k in range(BINS):
        lo = -math.pi + 2 * math.pi * k / BINS
        inside = (angle >= lo) & (angle < lo + 2 * math.pi / BINS)
        if inside.sum() < 10:
            out.append(float("nan"))
            continue
        x = np.c_[np.ones(inside.sum()), angle[inside], velocity[inside]]
        coef, *_ = np.linalg.lstsq(x, z[inside], rcond=None)
        out.append(float(np.linalg.norm(coef[2]) * velocity[inside].std()))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("models", nargs="+")
    parser.add_argument("--bag", default="bags/pendulum_evidence")
    parser.add_argument("--rollouts", type=int, default=100)
    args = parser.parse_args()
    torch.set_num_threads(2)
    rollouts: dict[int, object] = {}
    centres = [-180 + 360 * (k + 0.5) / BINS for k in range(BINS)]
    print("bin centres (deg, 0 = upright):", " ".join(f"{c:6.1f}" for c in centres))
    for folder in args.models:
        model = load_model(folder).model
        res = model.network.resolution
        if res not in rollouts:
            rollouts[res] = load_rollouts([args.bag], res, args.rollouts)
        ro = rollouts[res]
        obs = ro.observations(slice(None))
        e, t1 = obs.shape[:2]
        with torch.no_grad():
            z = model.encode_mean(obs.reshape(e * t1, *obs.shape[2:])).reshape(e, t1, -1)
        states = ro.states[:, 1:].reshape(-1, 2).numpy()
        angle = np.mod(states[:, 0] + math.pi, 2 * math.pi) - math.pi
        spread = velocity_spread_per_bin(z.reshape(e * t1, -1).numpy(), angle, states[:, 1])
        r2 = state_decodability(z.double(), ro)
        print(
            f"{folder}: R2 cos {r2['cos']:.3f} sin {r2['sin']:.3f} "
            f"theta_dot {r2['theta_dot']:.3f}; velocity spread per bin "
            + " ".join(f"{x:.2f}" for x in spread)
            + f" (min {min(spread):.2f})",
            flush=True,
        )


if __name__ == "__main__":
    main()
