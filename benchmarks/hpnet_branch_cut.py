"""What HPNet's `angle_cut_eps` option does: rotation invariance with the official branch cut (0) and with the
named option (geometry.STABLE_ANGLE_CUT_EPS), side by side on the same weights and scenes.

    python benchmarks/hpnet_branch_cut.py [--data synthetic:tiny] [--scenes 8] [--model hpnet-small]
    python benchmarks/hpnet_branch_cut.py --trained OFFICIAL.pt STABLE.pt   # `fltp train-central` checkpoints
                                                                            # of hpnet-small / hpnet-small-stable

For each scene and each angle, the scene (tracks and lanes) is rotated about its agent and shifted; a model whose
outputs depend only on the scene's geometry gives the same refined trajectories (in each agent's frame) and
mode probabilities. Prints, per setting, the median and largest |Δ| over scenes × angles. Same seeded weights
for both settings (the option changes no parameter), or with `--trained` each setting's own trained weights.
"""

from __future__ import annotations

import argparse
import math
from pathlib import Path

import numpy as np
import torch

from fltp_flower.central import load_checkpoint
from fltp_flower.corpus import open_corpus
from fltp_flower.data.dataset import read_scene
from fltp_flower.data.scene import LaneMap, Scene
from fltp_flower.models.hpnet.features import collate_hpnet, hpnet_sample
from fltp_flower.models.hpnet.geometry import STABLE_ANGLE_CUT_EPS
from fltp_flower.models.hpnet.model import HPNet
from fltp_flower.models.registry import model_family

ANGLES = (0.5, 1.3, 2.1, 3.0)


def transformed(scene: Scene, angle: float, shift: np.ndarray) -> Scene:
    """`scene` rotated by `angle` about the origin and shifted (valid positions and lane centerlines)."""
    rot = np.array([[math.cos(angle), -math.sin(angle)], [math.sin(angle), math.cos(angle)]])
    pos = np.where(scene.valid[..., None], scene.positions @ rot.T + shift, 0.0)
    lanes = LaneMap(**{**scene.lanes.__dict__,
                       "centerlines": tuple(c @ rot.T + shift for c in scene.lanes.centerlines)})
    return Scene(**{**scene.__dict__, "positions": pos, "lanes": lanes})


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--data", default="synthetic:tiny")
    parser.add_argument("--scenes", type=int, default=8)
    parser.add_argument("--model", default="hpnet-small", choices=["hpnet-small", "hpnet"])
    parser.add_argument("--trained", nargs=2, type=Path, default=None, metavar=("OFFICIAL", "STABLE"),
                        help="checkpoints trained with angle_cut_eps 0 and the option (fltp train-central best.pt)")
    args = parser.parse_args()
    torch.set_num_threads(1)
    corpus = open_corpus(args.data)
    md = None if corpus.map_dir is None else str(corpus.map_dir)
    scenes = [read_scene(p, md) for p in corpus.split_files("val")[: args.scenes]]
    results = {}
    for eps in (0.0, STABLE_ANGLE_CUT_EPS):
        model = HPNet.from_preset(args.model, dropout=0.0, angle_cut_eps=eps).eval()
        if args.trained is not None:
            _, trained = load_checkpoint(args.trained[0 if eps == 0 else 1], model_family)
            model.load_state_dict(trained.state_dict())
        traj, prob = [], []
        with torch.no_grad():
            for scene in scenes:
                base = model.predict_target(collate_hpnet([hpnet_sample(scene)]))
                for angle in ANGLES:
                    moved = transformed(scene, angle, np.array([-350.0, 80.0]))
                    out = model.predict_target(collate_hpnet([hpnet_sample(moved)]))
                    traj.append(float((base[0] - out[0]).abs().max()))
                    prob.append(float((base[2] - out[2]).abs().max()))
        results[eps] = (np.array(traj), np.array(prob))
    weights = "each setting's trained weights" if args.trained else "same seeded weights"
    print(f"{args.model}, {len(scenes)} scenes of {args.data} x {len(ANGLES)} rotations ({weights})")
    for eps, (traj, prob) in results.items():
        label = "official (angle_cut_eps=0)" if eps == 0 else f"option angle_cut_eps={eps:g}"
        print(f"  {label:32s} refined trajectory |Δ| median {np.median(traj):.2e} m, max {traj.max():.2e} m; "
              f"mode probability |Δ| median {np.median(prob):.2e}, max {prob.max():.2e}")


if __name__ == "__main__":
    main()
