"""Command line entry: ``python -m pipelines.cli demo`` materializes the whole graph at demo scale.

Runs go through the persistent Dagster instance at ``$DAGSTER_HOME`` (default ``data/dagster_home``),
so every run, materialization and figure is visible afterwards in ``dagster dev -w workspace.yaml``.
Partitions run side by side, one run each, through the executor ``$FREE_COMPLIANCE_EXECUTOR`` names
(multiprocess by default, at most ``$FREE_COMPLIANCE_CONCURRENCY`` = the number of cores at once; see
``pipelines.executors``).
"""

import argparse
import contextlib
import dataclasses
import os
import sys
import time
from pathlib import Path
from typing import NamedTuple

from resources.storage import PROJECT_ROOT, default_data_dir

#: compliance.learning.training.OBSERVATIONS's names (not imported: it loads torch; a test keeps them equal).
OBSERVATION_CHOICES = ("paper", "x-eq-history")

# Progress bars speak on the console; Dagster's event log (in the UI) keeps every event.
QUIET = {"loggers": {"console": {"config": {"log_level": "ERROR"}}}}


#: The project's instance settings: an offline tool sends no telemetry.
INSTANCE_YAML = "telemetry:\n  enabled: false\n"


def ensure_dagster_home() -> Path:
    """``$DAGSTER_HOME`` (default ``data/dagster_home``) with a ``dagster.yaml`` that turns telemetry off;
    an existing file without a ``telemetry`` section gets one, any other setting in it is kept."""
    home = Path(os.environ.setdefault("DAGSTER_HOME", str(Path(default_data_dir()) / "dagster_home")))
    home.mkdir(parents=True, exist_ok=True)
    path = home / "dagster.yaml"
    text = path.read_text() if path.exists() else ""
    if not any(line.startswith("telemetry:") for line in text.splitlines()):
        path.write_text(text + ("" if not text or text.endswith("\n") else "\n") + INSTANCE_YAML)
    return home


@contextlib.contextmanager
def console_to_log(log_path: Path):
    """Route file descriptors 1 and 2 into ``log_path`` for the duration: what Python code, Python
    logging and C libraries (video encoders, tokenizers) print lands there. Yields a text stream to
    the real terminal for the progress bars and the summary."""
    log_path.parent.mkdir(parents=True, exist_ok=True)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = os.dup(1), os.dup(2)
    terminal = os.fdopen(os.dup(saved[1]), "w", buffering=1)
    with open(log_path, "a", buffering=1) as log:
        os.dup2(log.fileno(), 1)
        os.dup2(log.fileno(), 2)
        try:
            # Also the Python streams, in case they were replaced by objects that bypass the descriptors.
            with contextlib.redirect_stdout(log), contextlib.redirect_stderr(log):
                yield terminal
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
            for fd in saved:
                os.close(fd)
            terminal.close()


def _materialized_partitions(instance, asset_key) -> set[str]:
    return set(instance.get_materialized_partitions(asset_key))


class Stage(NamedTuple):
    """One or more Dagster runs: ``keys`` materialized together, once per partition key of
    ``partitions`` (None: one unpartitioned run), after the stages whose indices are in ``after``."""

    keys: list
    partitions: object
    after: frozenset


def materialization_stages(defs, exclude=frozenset()) -> list[Stage]:
    """Assets in dependency order, grouped into stages (a run orders its own steps).

    An asset joins an earlier stage of its partitions definition when that adds no dependency on
    another stage; an asset that no other member of its stage needs, and that some dependent stage
    does not need either, gets a stage of its own so that it does not hold that stage back. Stages
    whose ``after`` sets allow it run side by side; the list is in a valid sequential order.
    """
    from graphlib import TopologicalSorter

    graph = defs.resolve_asset_graph()
    keys = [k for k in graph.get_all_asset_keys() if k not in exclude and graph.get(k).is_materializable]
    parents = {k: {p for p in graph.get(k).parent_keys if p in keys} for k in keys}
    children = {k: {c for c in keys if k in parents[c]} for k in keys}

    def descendants(k) -> set:
        out, todo = set(), [k]
        while todo:
            for c in children[todo.pop()]:
                if c not in out:
                    out.add(c)
                    todo.append(c)
        return out

    groups: list[tuple[list, object]] = []

    def deps(i: int) -> set[int]:
        mine = set(groups[i][0])
        return {j for j, (g, _) in enumerate(groups) if j != i and any(parents[k] & set(g) for k in mine)}

    def upstream(i: int) -> set[int]:
        seen, todo = set(), [i]
        while todo:
            for j in deps(todo.pop()):
                if j not in seen:
                    seen.add(j)
                    todo.append(j)
        return seen

    order = TopologicalSorter({k: sorted(parents[k], key=str) for k in keys})
    order.prepare()
    while order.is_active():
        ready = sorted(order.get_ready(), key=lambda k: k.to_user_string())
        for k in ready:
            part = graph.get(k).partitions_def
            need = {i for i, (g, _) in enumerate(groups) if parents[k] & set(g)}
            home = next((i for i in reversed(range(len(groups)))
                         if groups[i][1] == part and need <= {i} | upstream(i)), None)
            if home is None:
                groups.append(([k], part))
            else:
                groups[home][0].append(k)
        order.done(*ready)

    split = True
    while split:
        split = False
        for i, (g, part) in enumerate(groups):
            dependents = [j for j in range(len(groups)) if i in deps(j)]
            for k in g:
                if len(g) > 1 and not children[k] & set(g) and any(
                        not descendants(k) & set(groups[j][0]) for j in dependents):
                    g.remove(k)
                    groups.insert(i + 1, ([k], part))
                    split = True
                    break
            if split:
                break
    return [Stage(g, part, frozenset(deps(i))) for i, (g, part) in enumerate(groups)]


def campaign_started(instance, session_ids) -> float | None:
    """Unix time of the first recording of ``session_ids`` in ``instance`` (its materialization);
    None if none is recorded."""
    import dagster as dg

    recs = instance.fetch_materializations(dg.AssetKey("recorded_session"), limit=10_000).records
    ts = [r.timestamp for r in recs if r.partition_key in set(session_ids)]
    return min(ts) if ts else None


def source_commit() -> str | None:
    """The checkout's short commit (``-dirty`` with uncommitted changes to tracked files), None
    outside a git checkout."""
    import subprocess

    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=PROJECT_ROOT, capture_output=True,
                                text=True, check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no"], cwd=PROJECT_ROOT,
                               capture_output=True, text=True, check=True).stdout.strip()
    except (OSError, subprocess.CalledProcessError):
        return None
    return commit + ("-dirty" if dirty else "")


def write_report(storage, report_dir: Path, plan_name: str, wall_s: float, campaign_wall_s: float | None = None,
                 commit: str | None = None, sessions_recorded: int | None = None) -> Path:
    """Copy the evaluation's tables, figures and summary.json into ``report_dir`` (e.g.
    ``docs/results/repro``), with the plan, commit, machine and wall time that made them:
    ``wall_s`` of this command and ``campaign_wall_s`` since the campaign's first recording (they
    differ when an earlier command recorded the sessions). ``commit``: the one the command started
    at (its child processes import the code once, at the start); a checkout that moved while the
    command ran is named beside it. ``sessions_recorded``: how many sessions this command recorded
    (0: all came from an earlier command, which the README then says)."""
    import json
    import platform
    import shutil

    src = storage.artifact_path("evaluation_tables", "summary.json")
    if not src.exists():
        raise FileNotFoundError(f"{src}: no evaluation summary to report (did evaluation_tables materialize?)")
    now = source_commit()
    commit = now if commit is None else commit
    moved = f" (the checkout was at `{now}` when the report was written)" if now not in (None, commit) else ""
    machine = f"{platform.machine()}, {os.cpu_count()} CPU cores, {platform.system()} (no GPU)"
    try:
        import torch

        if torch.cuda.is_available():
            machine = f"{platform.machine()}, {os.cpu_count()} CPU cores, {torch.cuda.get_device_name(0)}"
    except ImportError:
        pass
    summary = json.loads(Path(src).read_text())
    campaign_wall_s = wall_s if campaign_wall_s is None else max(wall_s, campaign_wall_s)
    summary.update({"plan": plan_name, "commit": commit, "wall_s": round(campaign_wall_s, 1),
                    "command_wall_s": round(wall_s, 1), "machine": machine})
    report_dir.mkdir(parents=True, exist_ok=True)
    art = Path(str(src)).parent
    for f in sorted(art.iterdir()):
        if f.suffix in (".md", ".png"):
            shutil.copyfile(f, report_dir / f.name)
    tmp = report_dir / "summary.json.tmp"
    tmp.write_text(json.dumps(summary, indent=2) + "\n")
    tmp.replace(report_dir / "summary.json")
    labels = write_label_report(storage, report_dir)
    cmd = f"python -m pipelines.cli demo --plan {plan_name} --report {report_dir}"
    (report_dir / "README.md").write_text(
        f"# Evaluation report: plan `{plan_name}`\n\nMade by `{cmd}` at commit `{commit}`{moved} on {machine}, "
        f"{campaign_wall_s / 60:.1f} min wall from the first recording to the report "
        f"({wall_s / 60:.1f} min in the last command)."
        + (" The sessions were all recorded by an earlier command on the same instance, so that span also "
           "counts the time between the two commands; the last one re-materialized everything after recording."
           if sessions_recorded == 0 else "")
        + "\n\n- [tables](tables.md)\n- [summary.json](summary.json)\n"
        + ("- [the labels against the simulated operator](labels.md)\n" if labels else "")
        + "".join(f"- ![{f.stem}]({f.name})\n" for f in sorted(report_dir.glob("*.png"))))
    return report_dir


def write_label_report(storage, report_dir: Path) -> Path | None:
    """``labels.md`` (and its figure) in ``report_dir``: ``label_validation``'s comparison of the
    labels with the operator's hand, the coupling and the two in series (simulator truth); None
    where the instance has none (a real arm's campaign)."""
    import shutil

    import pandas as pd

    src = Path(str(storage.artifact_path("label_validation", "labels_vs_operator.parquet")))
    if not src.exists():
        return None
    df = pd.read_parquet(src)
    cols = [c for c in ("axis", "n", "label", "hand", "coupling", "series", "ratio_hand", "ratio_coupling",
                        "ratio_series", "corr_hand", "corr_series") if c in df.columns]
    out = report_dir / "labels.md"
    tmp = out.with_name(out.name + ".tmp")
    tmp.write_text(
        "# The labels against the simulated operator\n\n"
        "Per contact-frame axis over the demonstrations: geometric means of the per-episode labels and of the "
        "stiffness the simulator knows at the same label times (N/m, N m/rad): the operator's hand, the "
        "coupling's Cartesian stiffness at the follower, the two in series (what the operator's intended pose "
        "sees); `ratio_*` the geometric mean over episodes of label / source, `corr_*` the correlation over "
        "episodes of the log values (`label_validation`'s `labels_vs_operator`).\n\n"
        + df[cols].to_markdown(index=False, floatfmt=".3g") + "\n")
    tmp.replace(out)
    png = Path(str(storage.artifact_path("label_validation", "labels_vs_operator.png")))
    if png.exists():
        shutil.copyfile(png, report_dir / png.name)
    return out


def missing_assets(instance, asset_keys, partition_key) -> list:
    """Those of ``asset_keys`` with no materialization for ``partition_key`` (None: unpartitioned)."""
    if partition_key is None:
        return [k for k in asset_keys if instance.get_latest_materialization_event(k) is None]
    return [k for k in asset_keys if str(partition_key) not in instance.get_materialized_partitions(k)]


def partition_cost(key) -> int:
    """Relative work of one partition: a policy's rollouts count twice where the evaluation
    profile also runs them with a frozen force history; everything else once."""
    from compliance.evaluation.profiles import PROFILES

    dims = getattr(key, "keys_by_dimension", None) or {}
    profile = PROFILES.get(os.environ.get("FREE_COMPLIANCE_PROFILE", "demo"))
    return 2 if profile is not None and dims.get("policy") in profile.frozen_policies else 1


def longest_first(keys: list) -> list:
    """``keys`` with the costliest partitions first (stable), so that the longest job does not start
    last with the other cores idle (on the demo plan: Ours' 8 rollouts against 4 for the others)."""
    return sorted(keys, key=lambda k: -partition_cost(k))


def run_stages(stages: list[Stage], instance, seeds: list[str], term, log_path: Path, resume: bool = False) -> bool:
    """Materialize ``stages``, each as soon as the stages it comes after have succeeded (stages
    without a mutual dependency run side by side, each with its own progress bar). Returns False
    after printing the errors of the first failed run; stages not yet started are then skipped.
    ``resume``: only the assets and partitions without a materialization (after a stopped or failed
    command); the others are kept as they are."""
    import threading
    from concurrent.futures import FIRST_COMPLETED, ThreadPoolExecutor, wait

    import dagster as dg
    from tqdm import tqdm

    from pipelines.executors import run_partitions, shared_log_handlers

    print_lock = threading.Lock()

    def one(i: int, stage: Stage) -> bool:
        part = stage.partitions
        keys = part.get_partition_keys(dynamic_partitions_store=instance) if part else [None]
        if isinstance(part, dg.MultiPartitionsDefinition) and "seed" in part.partition_dimension_names:
            keys = [k for k in keys if k.keys_by_dimension["seed"] in seeds]
        keys = longest_first(keys)
        names = ", ".join(k.to_user_string() for k in stage.keys)
        todo: dict[tuple, list] = {(*stage.keys,): keys}
        if resume:
            todo = {}
            for key in keys:
                miss = missing_assets(instance, stage.keys, key)
                if miss:
                    todo.setdefault(tuple(miss), []).append(key)
        runs = []
        with tqdm(total=sum(map(len, todo.values())), desc=names[:60], unit="partition" if part else "run",
                  leave=True, file=term) as bar:
            for asset_keys, part_keys in todo.items():
                runs += run_partitions(list(asset_keys), part_keys, instance, run_config=QUIET,
                                       on_done=lambda r: bar.update())
        failed = [r for r in runs if not r.success]
        with print_lock:
            for r in failed[:1]:
                print(f"materializing {names} ({r.partition_key or 'unpartitioned'}) failed (run {r.run_id}; "
                      f"{log_path} has the console):", *r.errors, sep="\n", file=term)
        return not failed

    done: set[int] = set()
    ok = True
    with shared_log_handlers(instance), ThreadPoolExecutor(max_workers=len(stages) or 1,
                                                           thread_name_prefix="stage") as pool:
        running: dict = {}
        while True:
            if ok:
                for i, st in enumerate(stages):
                    if i not in done and i not in running.values() and st.after <= done:
                        running[pool.submit(one, i, st)] = i
            if not running:
                break
            finished, _ = wait(running, return_when=FIRST_COMPLETED)
            for fut in finished:
                i = running.pop(fut)
                if fut.result():
                    done.add(i)
                else:
                    ok = False
    return ok and len(done) == len(stages)


def run_demo(plan_name: str, force: bool, seeds: list[str], report: Path | None = None, resume: bool = False,
             holdbacks_per_s: float | None = None, observation: str | None = None,
             replan_every: int | None = None) -> int:
    """Record ``plan_name``'s campaign and materialize every asset; ``holdbacks_per_s`` replaces the
    plan's follower hold-back rate (its sessions then get their own fingerprints and recordings);
    ``observation`` names the policies' observation set (``compliance.learning.training.OBSERVATIONS``;
    its runs train into their own folders; None: ``$FREE_COMPLIANCE_OBSERVATION``, default "paper");
    ``replan_every``: action steps between the rollouts' chunk queries (None: ``$FREE_COMPLIANCE_REPLAN_EVERY``,
    default the paper's 3)."""
    from compliance.evaluation.profiles import REPLAN_EVERY_PAPER

    home = ensure_dagster_home()
    if observation is not None:
        os.environ["FREE_COMPLIANCE_OBSERVATION"] = observation
    observation = os.environ.setdefault("FREE_COMPLIANCE_OBSERVATION", "paper")
    if replan_every is not None:
        os.environ["FREE_COMPLIANCE_REPLAN_EVERY"] = str(replan_every)
    replan_every = int(os.environ.setdefault("FREE_COMPLIANCE_REPLAN_EVERY", str(REPLAN_EVERY_PAPER)))
    os.environ.setdefault("MUJOCO_GL", "egl")
    os.environ.setdefault("HF_HUB_OFFLINE", "1")
    os.environ.setdefault("FREE_COMPLIANCE_PROFILE", plan_name)
    os.environ.setdefault("SVT_LOG", "1")  # the AV1 video encoder's banner on every episode: errors only
    os.environ.setdefault("HF_DATASETS_DISABLE_PROGRESS_BARS", "1")  # datasets' `Map:` bars per episode
    os.environ.setdefault("TRANSFORMERS_VERBOSITY", "error")
    import dagster as dg
    from tqdm import tqdm

    from hardware.campaign import PLANS
    from pipelines.campaign import register_plan
    from pipelines.definitions import defs
    from pipelines.executors import run_partitions
    from resources.compute import default_concurrency
    from resources.storage import ProjectStorage

    commit = source_commit()
    instance = dg.DagsterInstance.get()
    storage = ProjectStorage(base_dir=default_data_dir())
    plan = PLANS[plan_name]
    if holdbacks_per_s is not None:
        plan = dataclasses.replace(plan, holdbacks_per_s=holdbacks_per_s)
    ids = register_plan(plan, storage, instance)
    session_key = dg.AssetKey("recorded_session")
    done = set() if force else _materialized_partitions(instance, session_key)
    todo = [i for i in ids if i not in done]
    print(f"campaign '{plan_name}': {len(ids)} sessions, {len(todo)} to record "
          f"(rig: {os.environ.get('FREE_COMPLIANCE_RIG', 'mujoco')}; executor: "
          f"{os.environ.get('FREE_COMPLIANCE_EXECUTOR', 'multiprocess')}, {default_concurrency()} partitions at once)",
          flush=True)
    log_path = home / "logs" / "demo-console.log"
    print(f"  library output goes to {log_path}", flush=True)
    started = time.perf_counter()
    with console_to_log(log_path) as term:
        # Partitions run side by side, one Dagster run each, steps in child processes (or on Dask
        # workers): FREE_COMPLIANCE_EXECUTOR and FREE_COMPLIANCE_CONCURRENCY (pipelines.executors).
        with tqdm(total=len(todo), desc="recording sessions", unit="session", file=term) as bar:
            runs = run_partitions([session_key], todo, instance, run_config=QUIET, on_done=lambda r: bar.update())
        for r in runs:
            if not r.success:
                print(f"recording {r.partition_key} failed (run {r.run_id}; `dagster dev -w workspace.yaml` shows it, "
                      f"{log_path} has the console):", *r.errors, sep="\n", file=term)
                return 1
        if not run_stages(materialization_stages(defs, exclude={session_key}), instance, seeds, term, log_path,
                          resume=resume):
            return 1
    tables = storage.artifact_path("evaluation_tables", "tables.md")
    if tables.exists():
        print("\n" + tables.read_text())
    wall = time.perf_counter() - started
    if report is not None:
        first = campaign_started(instance, ids)
        span = None if first is None else time.time() - first
        label = plan_name if holdbacks_per_s is None else f"{plan_name} --holdbacks-per-s {holdbacks_per_s:g}"
        if observation != "paper":
            label += f" --observation {observation}"
        if replan_every != REPLAN_EVERY_PAPER:
            label += f" --replan-every {replan_every}"
        print(f"  report:                              {write_report(storage, report, label, wall, span, commit, len(todo))}")
    print(f"\ndone in {wall:.0f} s")
    print(f"  recordings (MCAP, open in Foxglove): {storage.root / 'sessions'}")
    print(f"  figures and tables:                  {storage.root / 'artifacts'}")
    print(f"  Dagster instance:                    {home}")
    print(f"  browse runs and assets:              .venv/bin/dagster dev -w {PROJECT_ROOT / 'workspace.yaml'}")
    return 0


def _replan_every_arg(text: str) -> int:
    """``demo --replan-every``: an integer in [1, H] (H = 32, the policies' chunk length)."""
    from compliance.evaluation.profiles import check_replan_every

    try:
        return check_replan_every(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None


def _six(text: str | None, option: str) -> list[float] | None:
    """A comma-separated option of 6 numbers, or None."""
    if text is None:
        return None
    try:
        vals = [float(v) for v in text.split(",")]
    except ValueError:
        raise SystemExit(f"{option}: expected 6 comma-separated numbers (x y z rx ry rz), found {text!r}") from None
    if len(vals) != 6:
        raise SystemExit(f"{option}: expected 6 comma-separated numbers (x y z rx ry rz), found {len(vals)}: {text!r}")
    return vals


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m pipelines.cli", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("init-instance", help="create $DAGSTER_HOME/dagster.yaml (telemetry off) and print the folder")
    demo = sub.add_parser("demo", help="record a campaign and materialize every asset")
    demo.add_argument("--plan", default="demo", choices=["demo", "repro", "full"],
                      help="demo: minutes on a laptop; repro: the paper's chain on 2 CPU cores (about 3 h); "
                           "full: the paper's scale (GPU)")
    demo.add_argument("--report", type=Path, default=None,
                      help="also write the tables, figures and summary.json into this folder (e.g. docs/results/repro)")
    demo.add_argument("--force", action="store_true", help="re-record sessions already recorded")
    demo.add_argument("--resume", action="store_true",
                      help="after a stopped or failed command: materialize only what has no materialization yet "
                           "(sessions already recorded are always kept unless --force)")
    demo.add_argument("--holdbacks-per-s", type=float, default=None,
                      help="follower hold-backs per second of wiping in the demonstrations (DART-style disturbance "
                           "injection; default: the plan's, 0)")
    demo.add_argument("--observation", default=None, choices=OBSERVATION_CHOICES,
                      help="what every policy observes: paper (images, instruction, state, force history) or "
                           "x-eq-history (beyond the paper: the executed x_eq 3, 10, 30 steps back instead of dq); "
                           "default: $FREE_COMPLIANCE_OBSERVATION, else paper")
    demo.add_argument("--replan-every", type=_replan_every_arg, default=None,
                      help="action steps (30 Hz) between the rollouts' chunk queries, for every policy: 3 (the "
                           "paper's, about 10 Hz) up to 32 (each chunk executed whole, LeRobot's default for "
                           "SmolVLA); default: $FREE_COMPLIANCE_REPLAN_EVERY, else 3")
    demo.add_argument("--seeds", default=None, help="training/evaluation seeds, comma separated "
                      "(default: 0 for the demo and repro plans, 0,1,2 for the full plan)")
    ol = sub.add_parser("open-loop", help="a trained policy's strokes on held-out demonstrations, chunk by chunk "
                                         "and temporally ensembled, against the demonstrated ones")
    ol.add_argument("--policy", default="ours")
    ol.add_argument("--seed", type=int, default=0)
    ol.add_argument("--episodes", type=int, default=None, help="at most this many held-out episodes")
    ol.add_argument("--probe-velocity", action="store_true",
                    help="also the policy's lead with the state's dq zeroed and reversed (moving frames)")
    ro = sub.add_parser("rollout", help="one closed-loop rollout of a checkpoint on the simulated rig, with the "
                        "instance's estimator and protocol: task and pose figures (stalls, lead, strokes)")
    ro.add_argument("--checkpoint", required=True, type=Path,
                    help="a pretrained_model folder, or a training run's folder (data/policies/ours-seed0: its best checkpoint)")
    ro.add_argument("--cell", default="left-firmly",
                    help="referent-manner (left|right)-(firmly|normally), or all: the evaluation's cells and seeds")
    ro.add_argument("--seed", type=int, default=100)
    ro.add_argument("--ensemble-m", type=float, default=0.05, help="temporal ensembling weight decay m")
    ro.add_argument("--weighting", default="newest", choices=("newest", "act"))
    ro.add_argument("--replan-every", type=int, default=3, help="query a chunk every this many executed steps")
    ro.add_argument("--fixed-noise", action="store_true",
                    help="one flow-matching start noise for the whole rollout (default: a fresh draw per query)")
    ro.add_argument("--out", type=Path, default=None,
                    help="keep the rollout's MCAP here (with --cell all: a folder, one MCAP per rollout)")
    ro.add_argument("--repeats", type=int, default=4, help="with --cell all: rollouts per cell")
    ro.add_argument("--csv", type=Path, default=None, help="with --cell all: write every rollout's figures here")
    ro.add_argument("--stiffness-scale", default=None,
                    help="6 comma-separated factors on the policy's K per contact-frame axis (a diagnostic; "
                         "default: the policy's K)")
    ro.add_argument("--stiffness-floor", default=None,
                    help="6 comma-separated lower bounds on the policy's K, N/m x3, N m/rad x3 (0: none; a diagnostic)")
    args = parser.parse_args(argv)
    if args.command == "rollout":
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        ensure_dagster_home()  # the instance the demo wrote, without an exported $DAGSTER_HOME
        from pipelines.try_rollout import evaluation_seeds, manner_summary, run_checkpoint_rollouts

        adjust = {"stiffness_scale": _six(args.stiffness_scale, "--stiffness-scale"),
                  "stiffness_floor": _six(args.stiffness_floor, "--stiffness-floor")}
        if args.cell != "all":
            fig = run_checkpoint_rollouts(args.checkpoint, [(args.cell, args.seed)], args.ensemble_m, args.weighting,
                                          args.out, replan_every=args.replan_every, fixed_noise=args.fixed_noise,
                                          **adjust)[0]
            print("\n".join(f"{k:22s} {v:.4g}" for k, v in fig.items()))
            return 0
        rows: list[dict] = []
        cells = evaluation_seeds(args.repeats)

        def report(i, cell, seed, fig):
            rows.append({"cell": cell, "seed": seed, **fig})
            print(f"[{i + 1}/{len(cells)}] {cell} seed {seed}: success {fig['success']:.0f}, removal "
                  f"{fig['removal']:.2f} (grid: cells clean {fig['grid_removal']:.2f}, mean {fig['grid_mean_removal']:.2f}), stalled {fig.get('stalled_frac', nan):.2f}, "
                  f"K_x at the board {fig.get('board_k_x', nan):.0f} N/m, RMS force {fig['rms_est']:.2f} N", flush=True)
            if args.csv is not None:
                import pandas as pd

                args.csv.parent.mkdir(parents=True, exist_ok=True)
                tmp = args.csv.with_name(args.csv.name + ".tmp")
                pd.DataFrame(rows).to_csv(tmp, index=False)
                tmp.replace(args.csv)

        nan = float("nan")
        run_checkpoint_rollouts(args.checkpoint, cells, args.ensemble_m, args.weighting, args.out,
                                replan_every=args.replan_every, fixed_noise=args.fixed_noise, on_result=report,
                                **adjust)
        s = manner_summary(rows)
        print(f"\nsuccess {s['success']}/{s['n']}, removal {s['removal']:.3f} (grid: cells clean "
              f"{s['grid_removal']:.3f}, mean {s['grid_mean_removal']:.3f}), "
              f"stalled {s['stalled_frac']:.3f}, K_x at the board {s['board_k_x']:.1f} N/m")
        for name in ("realized_force", "commanded_kx"):
            c = s[name]
            print(f"{name}: firmly {c['firmly']:.4g}, normally {c['normally']:.4g} (n {c['n_firmly']}, {c['n_normally']}), "
                  f"d {c['d']:.3g}, p {c['p']:.3g}")
        return 0
    if args.command == "open-loop":
        os.environ.setdefault("HF_HUB_OFFLINE", "1")
        from pipelines.open_loop import run_open_loop

        df = run_open_loop(args.policy, args.seed, args.episodes, probe_velocity=args.probe_velocity)
        print(df.to_markdown(index=False, floatfmt=".4f"))
        cols = ["ensembled_over_demonstrated", "newest_over_demonstrated", "chunk_over_demonstrated_span"]
        print("\nmean ratios to the demonstration: " + ", ".join(f"{c} {df[c].mean():.2f}" for c in cols))
        if args.probe_velocity:
            leads = ["lead_demonstrated_m", "lead_predicted_m", "lead_dq_zero_m", "lead_dq_reversed_m"]
            print("mean leads along the stroke (cm): " + ", ".join(f"{c[5:-2]} {100 * df[c].mean():.2f}" for c in leads))
        if "k_x_label" in df:
            from pipelines.open_loop import stiffness_by_manner

            print("\nstiffness by manner over the episodes (first chunk step's K against the label, N/m):")
            print(stiffness_by_manner(df).to_markdown(index=False, floatfmt=".3g"))
        return 0
    if args.command == "init-instance":
        print(ensure_dagster_home())
        return 0
    if args.command == "demo":
        seeds = (args.seeds or ("0,1,2" if args.plan == "full" else "0")).split(",")
        return run_demo(args.plan, args.force, [s.strip() for s in seeds], args.report, resume=args.resume,
                        holdbacks_per_s=args.holdbacks_per_s, observation=args.observation,
                        replan_every=args.replan_every)
    return 2


if __name__ == "__main__":
    sys.exit(main())
