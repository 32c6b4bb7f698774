"""Do the simulated demonstrations do the task? One campaign plan's demonstrations, recorded and scored.

Per demonstration: how the wiping ended (``clean`` or ``time_limit``), wiping and total duration (s),
ink-grid removal of the instructed and of the other mark, mean true normal force while wiping (N),
and the scene-camera pixel score between a board-only frame before and after the session (the
evaluation's :class:`SceneScorer`, >= 50 % pixel removal counts as success). Cameras are recorded
as the plan records them; ``--no-cameras`` skips them (faster, same physics).

    MUJOCO_GL=egl python benchmarks/bench_demonstrations.py [--plan demo] [--time-limit S] [--json out.json]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np  # noqa: E402

from compliance.session import Phase, SessionKind  # noqa: E402
from hardware.campaign import PLANS  # noqa: E402
from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig  # noqa: E402
from hardware.mujoco_fr3.evaluation.scoring import SceneScorer  # noqa: E402
from hardware.recording import demonstration_result, mcap_sink_factory, read_session  # noqa: E402
from hardware.rig import CameraConfig  # noqa: E402


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--plan", default="demo", choices=sorted(PLANS))
    ap.add_argument("--operators", default=None, help="comma-separated subset of the plan's operators")
    ap.add_argument("--no-cameras", action="store_true")
    ap.add_argument("--time-limit", type=float, default=None, help="override the plan's demonstration duration (s)")
    ap.add_argument("--json", default=None, help="write the rows here")
    args = ap.parse_args()
    plan = PLANS[args.plan]
    if args.time_limit is not None:
        plan = dataclasses.replace(plan, demonstration_duration_s=args.time_limit)
    ops = set(args.operators.split(",")) if args.operators else set(plan.operators)
    specs = [s for s in plan.sessions() if s.kind is SessionKind.DEMONSTRATION and s.operator in ops]
    if args.no_cameras:
        specs = [dataclasses.replace(s, cameras=False) for s in specs]
    px = plan.camera_px
    rig = MujocoRig(MujocoRigConfig(cameras=[CameraConfig("scene", px, px), CameraConfig("wrist", px, px)]))
    rig.connect()
    scorer = SceneScorer(rig)
    n_board = rig.scene.base_R_board[:, 2]
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        for spec in specs:
            for mark in rig.ink.names:
                rig.set_ink_cells(mark, 1.0)
            before = scorer.render()
            path = Path(tmp) / f"{spec.session_id}.mcap"
            wall = time.perf_counter()
            rig.record_session(spec, mcap_sink_factory(path))
            wall = time.perf_counter() - wall
            score = scorer.score(before, scorer.render(), spec.referent)
            rec = read_session(path)
            res = demonstration_result(rec)
            wiping = rec["phase"][:, 0] == Phase.WIPING
            fn = -(rec["truth.contact_wrench"][:, :3] @ n_board)
            row = {
                "session": spec.session_id, "seed": spec.seed, "ended_by": res["ended_by"],
                "wiping_s": res["wiping_s"], "duration_s": res["duration_s"], "time_limit_s": spec.duration_s,
                "instructed_removal": res["instructed_removal"], "other_removal": res["other_removal"],
                "mean_normal_force_n": float(fn[wiping].mean()), "pixel_removal": score.removal,
                "pixel_removal_other": score.removal_other, "pixel_success": bool(score.success), "wall_s": wall,
            }
            rows.append(row)
            print(f"{row['session']:30s} {row['ended_by']:10s} wiping {row['wiping_s']:5.2f} s of {row['duration_s']:5.2f} s "
                  f"(limit {spec.duration_s:.0f} s)  removal {row['instructed_removal']:.3f} (other {row['other_removal']:.3f})  "
                  f"F_n {row['mean_normal_force_n']:5.2f} N  pixel {row['pixel_removal']:.3f} (other "
                  f"{row['pixel_removal_other']:.3f})  wall {wall:.1f} s", flush=True)
    rig.disconnect()
    rem = np.array([r["instructed_removal"] for r in rows])
    print(f"{len(rows)} demonstrations: instructed removal min {rem.min():.3f}, other removal max "
          f"{max(r['other_removal'] for r in rows):.3f}, longest {max(r['duration_s'] for r in rows):.2f} s, "
          f"pixel success {sum(r['pixel_success'] for r in rows)}/{len(rows)}")
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
