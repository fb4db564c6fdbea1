"""What is a pendulum state worth to the terminal value? (diagnosis, ground-truth states)

Conditions the model's GPs on one evidence draw as gp_dynamics does (sparse posterior), fits
the terminal value with the given settings, and prints V and the averager's kernel mass (how
well the support states cover it; below about 0.3 the value leans on its neighbours and the
prior) at rendered pendulum states: angle (0 = upright) / velocity. The README's "Terminal
value" numbers (upright at rest -107 with 1-step backups, -9 with 3) come from it.

usage: python tools/value_probe.py MODEL [SETTING ...] [--bag B] [--variant V] [--draw D]
                                   [--success-model S] [--states A:W,A:W,...]
  --success-model: the value of planning on labels (reward log p(solved), gp_dynamics
  ``reward: labels``) instead of the reward GP
  SETTING: ValueConfig fields, e.g. hold=1 or gamma=0.98,hold=3 (one fit per setting;
  none: the defaults)
  --states: the states to probe, angle:velocity pairs (rad, rad/s); default: hanging to
  upright, as below. The heavy pole's catch (docs/NOTEBOOK.md, "What fails on the heavy pole's
  new pools") used 0:0,0.1:0,0.2:0,0.25:0,0.3:0,0.35:0,0.4:0,0.3:-1,0.5:-1.5,0.5:0
"""

from __future__ import annotations

import argparse
import dataclasses

import numpy as np
import torch
from gp_dynamics.data import load_rollouts, select_rollouts
from gp_dynamics.evidence import build_evidence
from gp_dynamics.labelled import LabelledMean
from gp_dynamics.model import load_model, mean_snapshots
from gp_dynamics.posterior import FusedMean
from gp_dynamics.success import load_success_record
from gp_dynamics.value import ValueConfig, fit_value
from latent_encoder.preprocess import FrameStacker

from sim_bridge.pendulum import DT
from sim_bridge.tasks import TaskEnv

STATES = [(0.0, 0.0), (0.5, -2.0), (1.0, -3.0), (1.5, 0.0), (2.0, -3.0), (2.5, -5.0)]
STATES += [(2.5, 0.0), (3.0, -6.0), (3.0, -1.0), (3.14, 0.0)]


def parse_setting(text: str) -> ValueConfig:
    kinds = {f.name: f.type for f in dataclasses.fields(ValueConfig)}
    values = {}
    for item in filter(None, text.split(",")):
        name, _, raw = item.partition("=")
        if name not in kinds:
            raise SystemExit(f"unknown ValueConfig field {name!r}; fields: {sorted(kinds)}")
        values[name] = float(raw) if kinds[name] in (float, "float") else int(raw)
    return ValueConfig(**values)


def parse_states(text: str) -> list[tuple[float, float]]:
    try:
        pairs = [item.split(":") for item in filter(None, text.split(","))]
        states = [(float(a), float(w)) for a, w in pairs]
    except ValueError:
        raise SystemExit(
            f"--states wants angle:velocity pairs, e.g. 0:0,0.3:-1; got {text!r}"
        ) from None
    if not states:
        raise SystemExit("--states: no state given")
    return states


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("model")
    parser.add_argument("settings", nargs="*", default=[""])
    parser.add_argument("--bag", default="bags/pendulum_evidence")
    parser.add_argument("--variant", default="standard")
    parser.add_argument("--draw", type=int, default=0, help="evidence draw (--evidence-seed)")
    parser.add_argument("--rollouts", type=int, default=50)
    parser.add_argument("--success-model", help="success.json: plan on labels (log p)")
    parser.add_argument("--states", type=parse_states, default=STATES, help="A:W,A:W,...")
    args = parser.parse_args()
    torch.set_num_threads(1)
    loaded = load_model(args.model)
    model = loaded.model
    pool = load_rollouts([args.bag], model.network.resolution, task="pendulum")
    evidence = build_evidence(
        model, select_rollouts(pool, args.rollouts, args.draw), checkpoint_id=loaded.checkpoint_id
    )
    snapshots = mean_snapshots(model, evidence, "sparse", 384)
    if args.success_model:
        success, _ = load_success_record(args.success_model, loaded.checkpoint_id)
        fused = LabelledMean(*snapshots, success)
    else:
        fused = FusedMean(*snapshots)
    env = TaskEnv("pendulum", args.variant, image_size=64, seed=0)
    latents = []
    for angle, velocity in args.states:
        stack = FrameStacker(model.network.resolution)
        for shown in (angle - velocity * DT, angle):  # the previous frame one step back
            env.reset((np.array([shown]), np.array([velocity])))
            obs = stack.push(env.render())
        with torch.no_grad():
            latents.append(model.encode_mean(obs[None])[0])
    z = torch.stack(latents).double()
    actions = evidence.actions.double()
    low, high = actions.min(0).values.numpy(), actions.max(0).values.numpy()
    print(f"{evidence.states.shape[0]} evidence states, {args.variant}, draw {args.draw}")
    for text in args.settings:
        config = parse_setting(text)
        value = fit_value(fused, evidence.states, actions.shape[1], low, high, config)
        mass = (-0.5 * torch.cdist(z * value._inv_t, value._points_t).pow(2)).exp().sum(1)
        factors = [p["lengthscale_factor"] for p in value.info["passes"]]
        print(
            f"{text or 'defaults'}: fit {value.info['seconds']:.1f} s, lengthscale factors "
            f"{factors}, worst value {value.constant:.0f}"
        )
        for (angle, velocity), v, k in zip(
            args.states, value(z).numpy(), mass.numpy(), strict=True
        ):
            print(f"  {angle:4.2f} rad {velocity:+4.1f} rad/s: V {v:7.1f}  kernel mass {k:.2f}")


if __name__ == "__main__":
    main()
