"""How well does a model's decoder redraw the observations it encodes? (diagnosis, ground truth)

For each model folder: the reconstruction cross-entropy per frame of the two-frame observation
(summed over pixels and channels, as the training term), over all observations of the bag's
first rollouts and separately for the fastest fifth (by true angular velocity) and the rest,
and a PNG of the four fastest observations - true frames beside the decoder's images of the
encoder mean - one pair of rows per model. A model stuck on the partial reconstruction plateau
draws a fan of poles where the pendulum moves fast: its latent does not tell those angles apart.

usage: python tools/recon_probe.py OUT.png [--bag bags/pendulum_evidence] [--rollouts 40] MODEL...
"""

from __future__ import annotations

import argparse

import numpy as np
import torch
from gp_dynamics.data import load_rollouts
from gp_dynamics.model import load_model
from torch.nn import functional as F

SHOWN = 4  # fastest observations drawn per model


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("png")
    parser.add_argument("models", nargs="+")
    parser.add_argument("--bag", default="bags/pendulum_evidence")
    parser.add_argument("--rollouts", type=int, default=40)
    args = parser.parse_args()
    torch.set_num_threads(2)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(
        2 * len(args.models), 2 * SHOWN, figsize=(2 * SHOWN, 2.1 * 2 * len(args.models))
    )
    axes = np.asarray(axes).reshape(2 * len(args.models), -1)
    for row, folder in enumerate(args.models):
        model = load_model(folder).model
        rollouts = load_rollouts([args.bag], model.network.resolution, args.rollouts)
        obs = rollouts.observations(slice(None))
        flat = obs.reshape(-1, *obs.shape[2:])
        with torch.no_grad():
            logits = model.decoder(model.denormalise(model.encode_mean(flat)))
        bce = F.binary_cross_entropy_with_logits(logits, flat, reduction="none")
        per_frame = torch.stack([bce[:, :3].sum((1, 2, 3)), bce[:, 3:].sum((1, 2, 3))], 1)
        speed = rollouts.states[:, 1:].reshape(-1, 2)[:, 1].abs().numpy()
        fast = speed > np.quantile(speed, 0.8)
        print(
            f"{folder}: reconstruction per frame (previous / current) {per_frame[:, 0].mean():.1f}"
            f" / {per_frame[:, 1].mean():.1f}; fastest fifth {per_frame[fast, 0].mean():.1f} / "
            f"{per_frame[fast, 1].mean():.1f}; the rest {per_frame[~fast, 0].mean():.1f} / "
            f"{per_frame[~fast, 1].mean():.1f}",
            flush=True,
        )
        images = torch.sigmoid(logits)
        for j, k in enumerate(np.argsort(-speed)[:SHOWN]):
            for f in range(2):  # previous and current frame of the observation
                ax = axes[2 * row + f]
                for c, (pic, what) in enumerate(((flat[k], "true"), (images[k], "decoded"))):
                    a = ax[2 * j + c]
                    a.imshow(pic[3 * f : 3 * f + 3].permute(1, 2, 0).numpy())
                    name = folder.rstrip("/").split("/")[-1] + "\n" if j == c == 0 else ""
                    a.set_title(f"{name}{what} f{f + 1}", fontsize=7)
                    a.axis("off")
    fig.tight_layout()
    fig.savefig(args.png, dpi=90)
    print(f"wrote {args.png}")


if __name__ == "__main__":
    main()
