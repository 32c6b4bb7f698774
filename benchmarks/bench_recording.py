"""Recording speed of the MuJoCo bilateral rig: one 20 s demonstration, cameras off and on.

Prints the speed as a multiple of real time and the ratio to bare ``mj_step`` of the same model
(the cost of the coupling, operator, sensing, ink and sample assembly on top of the physics).
Writes with ``hardware.recording``'s MCAP writer when it is importable, otherwise to a null sink.
The writer's own cost per 1 kHz cycle is then measured apart: the demonstration's samples are captured
once and replayed through the writer (chunk compression lz4, the default, and zstd as the reference
in the same run), so the figure does not depend on the load of the machine during the rig runs.

    MUJOCO_GL=egl python benchmarks/bench_recording.py [--duration 20] [--camera-hz 30]
"""

from __future__ import annotations

import argparse
import os
import tempfile
import time
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")

import mujoco  # noqa: E402
import numpy as np  # noqa: E402

from compliance.session import SessionSpec  # noqa: E402
from hardware.mujoco_fr3 import MujocoRig, MujocoRigConfig  # noqa: E402


class NullSink:
    def write_state(self, t, sample) -> None:
        pass

    def write_frame(self, camera, t, rgb) -> None:
        pass

    def write_event(self, t, name, payload) -> None:
        pass


def sink_factory(directory: Path, name: str):
    try:
        from hardware.recording import mcap_sink_factory
    except ImportError:
        return (lambda metadata, layout: NullSink()), "null sink (hardware.recording not importable)"
    return mcap_sink_factory(directory / f"{name}.mcap"), "hardware.recording MCAP writer"


class CaptureSink(NullSink):
    """Keeps the samples (and the metadata and layout) of one session in memory."""

    def __init__(self, metadata, layout) -> None:
        self.metadata, self.layout, self.t, self.rows = metadata, layout, [], []

    def write_state(self, t, sample) -> None:
        self.t.append(t)
        self.rows.append(np.array(sample, dtype=np.float64))


def writer_us_per_cycle(capture: CaptureSink, directory: Path, compression: str, repeats: int = 3) -> float:
    """Best-of-``repeats`` CPU time (us) of this thread per ``write_state`` of the captured samples,
    close included (CPU time: a shared machine's preemptions and the final fsync do not count)."""
    from hardware.recording import McapSessionWriter

    best = np.inf
    for i in range(repeats):
        path = directory / f"replay-{compression}-{i}.mcap"
        t0 = time.thread_time()
        w = McapSessionWriter.open(path, capture.metadata, capture.layout, compression=compression)
        for t, row in zip(capture.t, capture.rows):
            w.write_state(t, row)
        w.close()
        best = min(best, time.thread_time() - t0)
        path.unlink()
    return best / len(capture.t) * 1e6


def bare_step_us(rig: MujocoRig, n: int = 5000) -> float:
    m, d = rig.model, rig.data
    rig.reset_posture(rig.postures.start, rig.postures.start)
    best = np.inf
    for _ in range(3):
        t0 = time.perf_counter()
        for _ in range(n):
            mujoco.mj_step(m, d)
        best = min(best, (time.perf_counter() - t0) / n)
    return best * 1e6


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--duration", type=float, default=20.0, help="demonstration length (s)")
    ap.add_argument("--camera-hz", type=float, default=30.0)
    ap.add_argument("--no-cameras-only", action="store_true", help="skip the run with cameras")
    args = ap.parse_args()

    rig = MujocoRig(MujocoRigConfig())
    rig.connect()
    step_us = bare_step_us(rig)
    print(f"bare mj_step of the two-arm model: {step_us:.1f} us/step = {1000.0 / step_us:.1f}x real time")
    runs = [(False, False), (False, True)] if args.no_cameras_only else [(False, False), (False, True), (True, False)]
    with tempfile.TemporaryDirectory() as tmp:
        for cams, null in runs:
            spec = SessionSpec(
                f"bench-{'cam' if cams else 'nocam'}", "demonstration", seed=0, duration_s=args.duration,
                operator="op0", referent="left", manner="normally", cameras=cams, camera_hz=args.camera_hz,
            )
            if null:  # reference: the rig alone, without the writer's cost
                open_sink, kind = (lambda metadata, layout: NullSink()), "null sink (reference)"
            else:
                open_sink, kind = sink_factory(Path(tmp), spec.session_id)
            t0, c0 = time.perf_counter(), time.process_time()
            summary = rig.record_session(spec, open_sink)
            wall, cpu = time.perf_counter() - t0, time.process_time() - c0
            per_step = wall / summary["n_samples"] * 1e6
            label = f"cameras on ({args.camera_hz:g} Hz, {len(rig.config.cameras)} x 224x224)" if cams else "cameras off"
            print(
                f"{label:34s} [{kind}] {summary['duration_s']:.0f} s recorded in {wall:.2f} s wall "
                f"= {summary['duration_s'] / wall:.1f}x real time ({summary['duration_s'] / cpu:.1f}x per CPU second); {per_step:.1f} us/step "
                f"= {per_step / step_us:.1f}x bare mj_step; frames {summary['frames']}"
            )
        try:
            import hardware.recording  # noqa: F401
        except ImportError:
            return
        captured: list[CaptureSink] = []
        spec = SessionSpec(
            "bench-capture", "demonstration", seed=0, duration_s=args.duration,
            operator="op0", referent="left", manner="normally", cameras=False,
        )
        rig.record_session(spec, lambda metadata, layout: captured.append(CaptureSink(metadata, layout)) or captured[-1])
        cap = captured[0]
        costs = {c: writer_us_per_cycle(cap, Path(tmp), c) for c in ("lz4", "zstd")}
        print(
            f"MCAP writer alone, {len(cap.t)} captured cycles (width {cap.layout.width}): "
            f"{costs['lz4']:.1f} us/cycle with lz4 chunks (default), {costs['zstd']:.1f} us/cycle with zstd "
            f"(lz4/zstd {costs['lz4'] / costs['zstd']:.2f}); goal < 10 us/cycle"
        )


if __name__ == "__main__":
    main()
