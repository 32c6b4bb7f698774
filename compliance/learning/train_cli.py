"""Train one policy from the command line; multi-GPU through ``accelerate launch``.

    python -m compliance.learning.train_cli --policy ours --dataset DATASET_ROOT --out OUT_DIR
    accelerate launch --multi_gpu --num_processes 4 -m compliance.learning.train_cli \\
        --policy ours --dataset DATASET_ROOT --out OUT_DIR --profile full --seed 0

The dataset is the ``lerobot_dataset`` asset's root (``data/datasets/...``). Each process takes
its share of every batch; the main process logs and writes the checkpoints.
"""

import argparse
import json
import sys

from compliance.learning.training import PROFILES, TrainConfig, train_policy


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m compliance.learning.train_cli", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--policy", required=True, help="ours | hybrid | force_in | fixed_k | fitted_k")
    p.add_argument("--dataset", required=True, help="LeRobot dataset root")
    p.add_argument("--repo-id", default="free-compliance/wipe-whiteboard")
    p.add_argument("--out", required=True, help="output directory (checkpoints, loss curve)")
    p.add_argument("--profile", default="demo", choices=sorted(PROFILES))
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--fitted-stiffness", default=None, help="6 comma-separated constants for fitted_k")
    p.add_argument("--action-frame", default=None, choices=("absolute", "relative"),
                   help="x_eq positions in the base frame (default) or relative to the TCP at the query")
    p.add_argument("--state-in-suffix", action="store_true",
                   help="also give the action expert a state token of its own (beside the VLM prefix's)")
    p.add_argument("--no-state-velocity", action="store_true",
                   help="hide the joint velocities dq from the policy (their training mean in their place)")
    p.add_argument("--no-state", action="store_true",
                   help="hide the whole state [q, dq, x_f] (images, force history and instruction only)")
    p.add_argument("--unlabelled-log-k-weight", type=float, default=None,
                   help="loss weight of the masked-out log K entries toward their fill (default 0)")
    p.add_argument("--unlabelled-log-k-fill", default=None, choices=("masked_mean", "nearest"),
                   help="the fill: the masked mean (default) or the episode's nearest masked-in label in time")
    p.add_argument("--x-eq-history", default=None,
                   help="comma-separated past action steps whose x_eq positions the policy reads (e.g. 1,4)")
    p.add_argument("--steps", type=int, default=None, help="override the profile's step count")
    p.add_argument("--episodes", default=None, help="comma-separated training episode indices (default all)")
    p.add_argument("--val-episodes", default=None, help="comma-separated held-out episodes for the validation loss")
    p.add_argument("--no-feature-cache", action="store_true", help="decode and embed the images at every step")
    p.add_argument("--no-resume", action="store_true")
    args = p.parse_args(argv)
    overrides = None
    if args.fitted_stiffness:
        overrides = {"fitted_stiffness": [float(v) for v in args.fitted_stiffness.split(",")]}
    if args.action_frame:
        overrides = {**(overrides or {}), "action_frame": args.action_frame}
    if args.state_in_suffix:
        overrides = {**(overrides or {}), "state_in_suffix": True}
    if args.x_eq_history:
        overrides = {**(overrides or {}), "x_eq_history": [int(v) for v in args.x_eq_history.split(",")]}
    if args.no_state_velocity:
        overrides = {**(overrides or {}), "state_velocity": False}
    if args.unlabelled_log_k_weight is not None:
        overrides = {**(overrides or {}), "unlabelled_log_k_weight": args.unlabelled_log_k_weight}
    if args.unlabelled_log_k_fill is not None:
        overrides = {**(overrides or {}), "unlabelled_log_k_fill": args.unlabelled_log_k_fill}
    if args.no_state:
        overrides = {**(overrides or {}), "state_proprio": False}

    def indices(text):
        return None if not text else tuple(int(v) for v in text.split(","))

    config = TrainConfig(args.policy, args.dataset, args.repo_id, args.out, args.profile, seed=args.seed,
                         resume=not args.no_resume, config_overrides=overrides, steps=args.steps,
                         episodes=indices(args.episodes), val_episodes=indices(args.val_episodes),
                         feature_cache=not args.no_feature_cache)
    result = train_policy(config, log_fn=print)
    print(json.dumps({"checkpoint": str(result.checkpoint_dir), "steps": result.steps,
                      "final_loss": result.final_loss, "final_val_loss": result.final_val_loss if result.val_losses else None,
                      "steps_per_s": result.steps_per_s}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
