"""train_policy: logging, checkpoints, loss curve, exact resume, and inference from the checkpoint."""

from pathlib import Path

import numpy as np
import pytest
import torch

from compliance.learning.dataset import export_lerobot_dataset, open_dataset
from compliance.learning.episode import synthetic_episode
from compliance.learning.inference import ChunkPredictor
from compliance.learning.training import (
    TrainConfig,
    TrainProfile,
    resolve_policy_name,
    train_policy,
)

REPO = "local/compliance_training"
TINY = TrainProfile(steps=6, batch_size=4, save_every=3, log_every=2, config_overrides={"num_steps": 2})


def train(policy, root, out, profile, log_fn=None, **kwargs):
    return train_policy(TrainConfig(policy, root, REPO, out, profile, progress=False, **kwargs), log_fn=log_fn)


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    rng = np.random.default_rng(2)
    eps = [
        synthetic_episode(rng, f"s{i}", f"op{i}", m, r, num_frames=40, image_size=32)
        for i, (m, r) in enumerate([("normally", "left"), ("firmly", "right"), ("firmly", "left")])
    ]
    root = tmp_path_factory.mktemp("ds") / "training"
    export_lerobot_dataset(eps, root, REPO)
    return eps, root


def test_policy_names():
    assert resolve_policy_name("fixed_k") == ("compliance_pose_only", {"stiffness_source": "fixed"})
    assert resolve_policy_name("compliance_hybrid") == ("compliance_hybrid", {})
    with pytest.raises(ValueError, match="policy_name: expected one of"):
        resolve_policy_name("act")


@pytest.mark.slow
def test_train_checkpoint_resume_and_predict(dataset, tmp_path):
    eps, root = dataset
    lines = []
    full = train("ours", root, tmp_path / "full", TINY, seed=0, log_fn=lines.append)
    assert full.steps == 6 and [s for s, _ in full.losses] == list(range(1, 7))
    assert all(np.isfinite(v) for _, v in full.losses)
    step_lines = [ln for ln in lines if " step " in ln]
    assert len(step_lines) == 3 and all("steps/s" in ln and "ETA" in ln and "loss" in ln for ln in step_lines)
    assert any(ln.startswith("ours: feature cache of 120 frames") for ln in lines)
    assert full.loss_curve_png.is_file() and full.loss_curve_png.stat().st_size > 1000
    assert (tmp_path / "full" / "checkpoints" / "000003" / "training_state.pt").is_file()
    assert full.checkpoint_dir == tmp_path / "full" / "checkpoints" / "000006" / "pretrained_model"

    # Interrupted after 3 steps, then resumed: the same losses as the uninterrupted run.
    part = train("ours", root, tmp_path / "resumed", TINY, seed=0, steps=3)
    assert part.steps == 3
    rest = train("ours", root, tmp_path / "resumed", TINY, seed=0)
    assert rest.resumed_from == 3 and rest.steps == 6
    np.testing.assert_allclose([v for _, v in rest.losses], [v for _, v in full.losses], rtol=1e-5)
    # Nothing left to do: returns the existing final checkpoint.
    again = train("ours", root, tmp_path / "resumed", TINY, seed=0)
    assert again.resumed_from == 6 and again.checkpoint_dir == rest.checkpoint_dir

    # Inference from raw observations equals the policy on the same preprocessed batch: feed the
    # predictor the dataset's own (decoded) frame as uint8, so both paths see identical inputs.
    predictor = ChunkPredictor(full.checkpoint_dir, device="cpu")
    _ep, f = eps[1], 7
    item = open_dataset(root, REPO)[40 + f]
    images = {cam: np.rint(item[f"observation.images.{cam}"].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
              for cam in ("scene", "wrist")}
    state, force = item["observation.state"].numpy(), item["observation.force_history"].numpy()
    noise = torch.randn(1, 32, predictor.config.max_action_dim, generator=torch.Generator().manual_seed(0))
    a = predictor.predict(images, state, force, item["task"], noise=noise)
    b = predictor.predict(images, state, force, item["task"], noise=noise)
    assert a["x_eq"].shape == (32, 6) and a["log_k"].shape == (32, 6)
    np.testing.assert_array_equal(a["x_eq"], b["x_eq"])
    batch = {k: v for k, v in item.items() if k.startswith("observation.")}
    batch["observation.force_history"] = batch["observation.force_history"][None]
    batch["task"] = item["task"]
    direct = predictor.policy.predict_chunk(predictor.preprocessor(batch), noise=noise)
    for key in ("x_eq", "log_k"):
        np.testing.assert_allclose(a[key], direct[key][0].numpy(), rtol=1e-5, atol=1e-6)
    # A different force history changes the Ours chunk (the force token is live).
    other = predictor.predict(images, state, force + 5.0, item["task"], noise=noise)
    assert np.abs(other["log_k"] - a["log_k"]).max() > 1e-6


@pytest.mark.slow
def test_pose_only_and_fitted_k_train(dataset, tmp_path):
    _, root = dataset
    prof = TrainProfile(steps=2, batch_size=4, save_every=2, log_every=1, config_overrides={"num_steps": 2})
    res = train("fixed_k", root, tmp_path / "fixed", prof, seed=1)
    assert res.policy_type == "compliance_pose_only" and res.steps == 2
    with pytest.raises(ValueError, match="fitted_stiffness"):
        train("fitted_k", root, tmp_path / "fitted", prof)
    fitted = [141.1, 149.5, 158.4, 5.0, 5.0, 5.0]
    res = train("fitted_k", root, tmp_path / "fitted", prof, config_overrides={"fitted_stiffness": fitted})
    pred = ChunkPredictor(res.checkpoint_dir, device="cpu")
    assert pred.config.stiffness_source == "fitted" and pred.config.fitted_stiffness == fitted


def test_accelerate_path_matches_the_plain_loop(dataset, tmp_path):
    """One process through accelerate.Accelerator trains exactly as the plain loop (the multi-GPU path)."""
    _, root = dataset
    prof = TrainProfile(steps=3, batch_size=4, save_every=3, log_every=1, config_overrides={"num_steps": 2})
    plain = train("hybrid", root, tmp_path / "plain", prof, seed=1, accelerate=False)
    accel = train("hybrid", root, tmp_path / "accel", prof, seed=1, accelerate=True)
    np.testing.assert_allclose([v for _, v in accel.losses], [v for _, v in plain.losses], rtol=1e-5)
    assert (accel.checkpoint_dir / "model.safetensors").is_file()


def test_feature_cache_trains_exactly_like_decoding_every_step(dataset, tmp_path):
    """Same seed, same batches: the per-frame cache of the frozen VLM features changes no loss."""
    _, root = dataset
    prof = TrainProfile(steps=3, batch_size=4, save_every=3, log_every=3, val_every=2, val_frames=12,
                        config_overrides={"num_steps": 2})
    runs = {
        cached: train("ours", root, tmp_path / f"cache{cached}", prof, seed=3, episodes=[0, 1], val_episodes=[2],
                      feature_cache=cached)
        for cached in (False, True)
    }
    plain, cached = runs[False], runs[True]
    np.testing.assert_allclose([v for _, v in cached.losses], [v for _, v in plain.losses], rtol=1e-5)
    assert [s for s, _ in cached.val_losses] == [0, 2, 3] == [s for s, _ in plain.val_losses]
    np.testing.assert_allclose([v for _, v in cached.val_losses], [v for _, v in plain.val_losses], rtol=1e-5)


def test_cache_batch_equals_the_preprocessed_dataset_items(dataset):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    from compliance.learning.dataset import chunk_delta_timestamps
    from compliance.learning.frame_cache import (
        FeatureCacheUnavailable,
        FrameFeatureCache,
    )
    from compliance.learning.training import build_policy, prepare_batch, training_stats

    _, root = dataset
    meta = LeRobotDatasetMetadata(REPO, root=root)
    torch.manual_seed(0)
    _, policy, pre, _ = build_policy("compliance_hybrid", meta, training_stats(meta, root), "cpu", {})
    ds = LeRobotDataset(REPO, root=root, episodes=[0, 2], delta_timestamps=chunk_delta_timestamps(32))
    cache = FrameFeatureCache(ds, policy, pre, 32, "cpu", decode_batch=16)
    rows = [0, 39, 40, 63, 79]  # first, last of episode 0; first, middle, last of episode 2
    got = cache.batch(rows)
    ref = prepare_batch(next(iter(torch.utils.data.DataLoader(ds, batch_sampler=[rows]))), pre, "cpu")
    for key in ("observation.state", "observation.force_history", "action", "action.log_k_mask", "action_is_pad"):
        assert torch.equal(got[key], ref[key]), key
    assert got["action_is_pad"][1].sum() == 31 and got["action_is_pad"][4].sum() == 31
    for a, b in zip(policy.embed_prefix(got), policy.embed_prefix(ref), strict=True):
        torch.testing.assert_close(a, b, rtol=1e-6, atol=1e-6)
    with pytest.raises(IndexError, match=r"rows: expected indices in \[0, 80\)"):
        cache.batch([80])
    policy.model.vlm_with_expert.get_vlm_model().connector.requires_grad_(True)
    with pytest.raises(FeatureCacheUnavailable, match="feature_cache: the VLM's connector has trainable parameters"):
        FrameFeatureCache(ds, policy, pre, 32, "cpu")
    policy.model.vlm_with_expert.get_vlm_model().connector.requires_grad_(False)
    with pytest.raises(FeatureCacheUnavailable, match=r"feature_cache: 80 frames x \(8, 32\) image tokens need"):
        FrameFeatureCache(ds, policy, pre, 32, "cpu", max_bytes=1000)


def test_validation_loss_is_logged_written_and_plotted(dataset, tmp_path):
    import csv

    _, root = dataset
    prof = TrainProfile(steps=4, batch_size=4, save_every=4, log_every=4, val_every=2, val_frames=8,
                        config_overrides={"num_steps": 2}, cpu_threads=1)
    lines, threads = [], []
    before = torch.get_num_threads()

    def log(line):
        lines.append(line)
        threads.append(torch.get_num_threads())

    res = train("fixed_k", root, tmp_path / "val", prof, seed=0, episodes=[0, 1], val_episodes=[2], log_fn=log,
                device="cpu")
    assert set(threads) == {1} and torch.get_num_threads() == before  # the profile's threads, then restored
    assert [s for s, _ in res.val_losses] == [0, 2, 4] and all(np.isfinite(v) for _, v in res.val_losses)
    assert res.final_val_loss == res.val_losses[-1][1]
    assert sum("validation loss" in ln and "8 held-out frames" in ln for ln in lines) == 3
    with open(res.losses_csv) as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["1", "2", "3", "4"]
    assert [r["val_loss"] != "" for r in rows] == [False, True, False, True]
    assert float(rows[3]["val_loss"]) == pytest.approx(res.final_val_loss)
    assert res.loss_curve_png.stat().st_size > 1000


def test_train_config_rejects_bad_settings(tmp_path):
    with pytest.raises(ValueError, match=r"TrainConfig.val_episodes: expected episodes disjoint .* \[1\]"):
        TrainConfig("ours", tmp_path, REPO, tmp_path, episodes=[0, 1], val_episodes=[1, 2])
    with pytest.raises(ValueError, match="TrainConfig.profile: expected one of"):
        TrainConfig("ours", tmp_path, REPO, tmp_path, profile="huge")
    with pytest.raises(ValueError, match="TrainConfig.steps: expected >= 1, found 0"):
        TrainConfig("ours", tmp_path, REPO, tmp_path, steps=0)
    with pytest.raises(TypeError, match="config: expected a TrainConfig"):
        train_policy("ours")
    cfg = TrainConfig("ours", tmp_path, REPO, tmp_path, episodes=np.array([3, 1]), steps=7)
    assert cfg.episodes == (3, 1) and cfg.resolved_profile().steps == 7


def test_feature_cache_falls_back_when_the_vlm_is_trained(dataset, tmp_path):
    _, root = dataset
    prof = TrainProfile(steps=2, batch_size=4, save_every=2, log_every=2,
                        config_overrides={"num_steps": 2, "train_expert_only": False, "freeze_vision_encoder": False})
    lines = []
    res = train("force_in", root, tmp_path / "auto", prof, log_fn=lines.append)
    assert res.steps == 2 and any("decoding images at every step" in ln and "vision_model" in ln for ln in lines)
    with pytest.raises(ValueError, match="vision_model has trainable parameters"):
        train("force_in", root, tmp_path / "forced", prof, feature_cache=True)


def test_training_stops_on_a_validation_plateau_and_hands_on_the_best_checkpoint(dataset, tmp_path, monkeypatch):
    """Scripted validation losses: the best is at step 4, nothing improves by 1 % for the 4 steps of
    patience after it, so training stops at step 8 and hands on step 4's checkpoint; a resume does
    not train past the plateau."""
    import compliance.learning.training as tr

    _, root = dataset
    script = {0: 1.0, 2: 0.8, 4: 0.5, 6: 0.498, 8: 0.52, 10: 0.3}
    seen = []

    def scripted(policy, batches, rows, noise, time, batch_size):
        step = len(seen) * 2
        seen.append(step)
        return script[step]

    monkeypatch.setattr(tr, "_validation_loss", scripted)
    prof = TrainProfile(steps=20, batch_size=4, save_every=10, log_every=10, val_every=2, val_frames=8,
                        config_overrides={"num_steps": 2}, cpu_threads=1, select="best_val", patience_steps=4)
    lines = []
    res = train("fixed_k", root, tmp_path / "plateau", prof, seed=0, episodes=[0, 1], val_episodes=[2],
                log_fn=lines.append, device="cpu")
    assert res.stopped_early and res.steps == 8 and seen == [0, 2, 4, 6, 8]
    assert res.selected_step == 6  # lowest value (0.498), though not 1 % below step 4's
    assert res.checkpoint_dir == tmp_path / "plateau" / "checkpoints" / "000006" / "pretrained_model"
    assert (tmp_path / "plateau" / "checkpoints" / "last").read_text() == "000008"
    assert any("stopping at step 8" in ln for ln in lines)
    a = ChunkPredictor(res.checkpoint_dir, device="cpu").policy.state_dict()
    b = ChunkPredictor(tmp_path / "plateau" / "checkpoints" / "000008" / "pretrained_model", device="cpu").policy.state_dict()
    assert any(not torch.equal(a[k], b[k]) for k in a)  # the handed-on weights are step 6's, not the last

    again = train("fixed_k", root, tmp_path / "plateau", prof, seed=0, episodes=[0, 1], val_episodes=[2],
                  resume=True, log_fn=lines.append, device="cpu")
    assert again.steps == 8 and again.stopped_early and again.selected_step == 6 and seen == [0, 2, 4, 6, 8]


def test_profile_rejects_bad_selection_settings():
    with pytest.raises(ValueError, match="select: expected 'last' or 'best_val'"):
        TrainProfile(steps=2, batch_size=2, select="best")
    with pytest.raises(ValueError, match=r"patience_steps: expected >= val_every \(50\)"):
        TrainProfile(steps=2, batch_size=2, patience_steps=10)


def test_x_eq_history_gathers_past_leader_positions_and_reaches_inference(dataset, tmp_path):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from compliance.learning.frame_cache import FrameFeatureCache
    from compliance.learning.training import build_policy, training_stats

    eps, root = dataset
    meta = LeRobotDatasetMetadata(REPO, root=root)
    _, policy, pre, _ = build_policy("compliance_smolvla", meta, training_stats(meta, root), "cpu", {"x_eq_history": [1, 4]})
    ds = open_dataset(root, REPO, episodes=[0, 2])
    cache = FrameFeatureCache(ds, policy, pre, 32, "cpu", decode_batch=16)
    rows = [0, 2, 10, 40, 43, 79]  # episode 0 frames 0, 2, 10; episode 2 frames 0, 3, 39
    frames = [(0, 0), (0, 2), (0, 10), (2, 0), (2, 3), (2, 39)]
    want = torch.tensor(np.stack([
        [eps[e].action[max(f - o, 0), :3] for o in (1, 4)] for e, f in frames]), dtype=torch.float32)
    torch.testing.assert_close(cache.batch(rows)["observation.x_eq_history"], want, rtol=0, atol=0)

    res = train("ours", root, tmp_path / "hist", TrainProfile(steps=2, batch_size=4, save_every=2, log_every=2,
                config_overrides={"num_steps": 2, "x_eq_history": [1, 4]}), seed=0)
    pred = ChunkPredictor(res.checkpoint_dir, device="cpu")
    assert pred.history_offsets == (1, 4)
    item = open_dataset(root, REPO, episodes=[1])[5]
    images = {c: (item[f"observation.images.{c}"].permute(1, 2, 0).numpy() * 255).round().astype(np.uint8)
              for c in ("scene", "wrist")}
    args = (images, item["observation.state"].numpy(), item["observation.force_history"].numpy(), item["task"])
    noise = torch.randn(1, pred.chunk_size, int(pred.config.max_action_dim), generator=torch.Generator().manual_seed(0))
    with pytest.raises(ValueError, match=r"x_eq_history: this policy reads the x_eq of \[1, 4\] steps"):
        pred.predict(*args, noise=noise)
    a = pred.predict(*args, noise=noise, x_eq_history=np.zeros((2, 3)))["x_eq"]
    b = pred.predict(*args, noise=noise, x_eq_history=np.full((2, 3), 0.3))["x_eq"]
    assert np.isfinite(a).all() and not np.array_equal(a, b)  # the history is read
    with pytest.raises(ValueError, match=r"expected shape \(B, 2, 3\)"):
        pred.predict(*args, noise=noise, x_eq_history=np.zeros((3, 3)))
    # The same folder with the paper's observation must not resume the history run's checkpoint.
    with pytest.raises(ValueError, match=r"resuming a run trained with x_eq_history=\[1, 4\], asked for \[\]"):
        train("ours", root, tmp_path / "hist", TrainProfile(steps=4, batch_size=4, save_every=2, log_every=2,
              config_overrides={"num_steps": 2}), seed=0)


def test_observation_sets_are_named_and_the_cli_offers_exactly_them():
    from compliance.learning.training import OBSERVATIONS, observation_overrides
    from pipelines.cli import OBSERVATION_CHOICES, main

    assert observation_overrides("paper") == {}
    hist = observation_overrides("x-eq-history")
    assert hist == {"x_eq_history": [3, 10, 30], "state_velocity": False}
    hist["x_eq_history"].append(99)  # a copy: the named set is unchanged
    assert OBSERVATIONS["x-eq-history"]["x_eq_history"] == [3, 10, 30]
    with pytest.raises(ValueError, match=r"observation: expected one of \['paper', 'x-eq-history'\], found 'dq'"):
        observation_overrides("dq")
    with pytest.raises(SystemExit):
        main(["demo", "--observation", "dq"])
    assert sorted(OBSERVATIONS) == sorted(OBSERVATION_CHOICES)


def _nearest_fill_by_search(log_k, mask, episode):
    """Brute force: for each row and axis, scan its episode for the closest masked-in row."""
    out = np.zeros_like(log_k)
    for i in range(len(log_k)):
        same = np.flatnonzero(episode == episode[i])
        for a in range(log_k.shape[1]):
            cand = [j for j in same if mask[j, a]]
            if cand:
                j = min(cand, key=lambda j: (abs(j - i), j))  # the earlier of two equally near
                out[i, a] = log_k[j, a]
    return out


def test_nearest_label_fill_matches_a_brute_force_search():
    from compliance.learning.frame_cache import nearest_label_fill

    rng = np.random.default_rng(0)
    episode = np.repeat([0, 1, 2], [40, 25, 31])
    log_k = rng.normal(size=(96, 6)).astype(np.float32)
    mask = rng.random((96, 6)) < 0.3
    mask[40:65, 4] = False  # an axis episode 1 never identifies: the masked mean, 0
    mask[[10, 12], 1] = True  # a row exactly between two labels takes the earlier one
    mask[11, 1] = False
    got = nearest_label_fill(log_k, mask, episode)
    np.testing.assert_array_equal(got, _nearest_fill_by_search(log_k, mask, episode))
    assert np.all(got[40:65, 4] == 0.0)
    np.testing.assert_array_equal(got[mask], log_k[mask])  # labelled entries are their own fill
    with pytest.raises(ValueError, match=r"expected log_k \(N, A\)"):
        nearest_label_fill(log_k, mask[:5], episode)


def test_nearest_fill_reaches_the_cache_batches_and_the_flow_targets(dataset):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    from compliance.learning.frame_cache import FrameFeatureCache, nearest_label_fill
    from compliance.learning.policies.modeling_compliance_smolvla import LOG_K_FILL_KEY
    from compliance.learning.training import build_policy, training_stats

    eps, root = dataset
    meta = LeRobotDatasetMetadata(REPO, root=root)
    over = {"unlabelled_log_k_weight": 0.5, "unlabelled_log_k_fill": "nearest"}
    _, policy, pre, _ = build_policy("compliance_smolvla", meta, training_stats(meta, root), "cpu", over)
    ds = open_dataset(root, REPO, episodes=[0, 2])
    cache = FrameFeatureCache(ds, policy, pre, 32, "cpu", decode_batch=16)
    rows = [0, 10, 40, 79]
    batch = cache.batch(rows)
    ep = torch.cat([torch.full((len(eps[0].action),), 0), torch.full((len(eps[2].action),), 2)]).numpy()
    fill = nearest_label_fill(cache.action[:, 6:12].numpy(), cache.mask.numpy(), ep)
    chunk = torch.tensor([[min(r + j, (39 if r < 40 else 79)) for j in range(32)] for r in rows])
    torch.testing.assert_close(batch[LOG_K_FILL_KEY], torch.from_numpy(fill)[chunk], rtol=0, atol=0)
    target = policy._flow_targets(batch)[..., 6:12]
    mask = batch["action.log_k_mask"].bool()
    torch.testing.assert_close(target[mask], batch["action"][..., 6:12][mask])
    torch.testing.assert_close(target[~mask], batch[LOG_K_FILL_KEY][~mask])
    assert (~mask).any() and not torch.all(target[~mask] == 0)
    del batch[LOG_K_FILL_KEY]
    with pytest.raises(KeyError, match="needs the fill targets"):
        policy._flow_targets(batch)
    with pytest.raises(ValueError, match="needs unlabelled_log_k_weight > 0"):
        build_policy("compliance_smolvla", meta, training_stats(meta, root), "cpu", {"unlabelled_log_k_fill": "nearest"})


def test_trained_policies_asset_trains_the_resource_observation_into_its_own_folder(dataset, tmp_path, monkeypatch):
    import json

    import dagster as dg

    import compliance.learning.training as training
    from assets.learning import TrainingConfig, trained_policies
    from resources.storage import ProjectStorage

    monkeypatch.setitem(training.PROFILES, "demo", TINY)
    _, root = dataset
    data = {"root": str(root), "repo_id": REPO, "split": {"train": [0, 1], "val": [2]}}
    storage = ProjectStorage(base_dir=str(tmp_path))
    seen = {}
    key = dg.MultiPartitionKey({"policy": "ours", "seed": "0"})
    for observation in ("paper", "x-eq-history"):
        with dg.build_asset_context(partition_key=key) as ctx:
            out = trained_policies(ctx, data, np.full(6, 100.0), TrainingConfig(profile="demo", device="cpu",
                                                                                 observation=observation), storage)
        saved = json.loads((Path(out["checkpoint"]) / "config.json").read_text())
        seen[observation] = (Path(out["checkpoint"]).relative_to(tmp_path).parts[:2], saved["x_eq_history"],
                             saved["state_velocity"])
    assert seen == {"paper": (("policies", "ours-seed0"), [], True),
                    "x-eq-history": (("policies", "ours-seed0-x-eq-history"), [3, 10, 30], False)}
    with dg.build_asset_context(partition_key=key) as ctx, \
            pytest.raises(dg.Failure, match=r"training resource: observation: expected one of"):
        trained_policies(ctx, data, np.full(6, 100.0), TrainingConfig(profile="demo", observation="dq"), storage)
