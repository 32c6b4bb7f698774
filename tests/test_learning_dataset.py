"""LeRobot v3 export: contract validation, round trip of arrays, deterministic rebuild, splits, stock ACT."""

import hashlib

import numpy as np
import pytest
import torch

from compliance.learning.dataset import (
    EPISODES_TABLE,
    chunk_delta_timestamps,
    export_lerobot_dataset,
    load_episode_meta,
    load_log_k_stats,
    open_dataset,
    split_episodes,
)
from compliance.learning.episode import EpisodeFrames, synthetic_episode

REPO = "local/compliance_test"


def make_episodes(n=3, frames=40, size=32, seed=0):
    rng = np.random.default_rng(seed)
    cells = [("normally", "left"), ("firmly", "right"), ("firmly", "left"), ("normally", "right")]
    return [
        synthetic_episode(rng, f"sess{i}", f"op{i % 2}", *cells[i % 4], num_frames=frames, image_size=size)
        for i in range(n)
    ]


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    eps = make_episodes()
    root = tmp_path_factory.mktemp("ds") / "compliance"
    summary = export_lerobot_dataset(eps, root, REPO)
    return eps, root, summary


def _tree_digest(root):
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def test_episode_contract_rejects_bad_inputs():
    ep = make_episodes(1)[0]
    fields = dict(
        session_id=ep.session_id, operator=ep.operator, manner=ep.manner, referent=ep.referent,
        timestamp=ep.timestamp, images=ep.images, state=ep.state, force_history=ep.force_history,
        x_eq=ep.x_eq, log_k=ep.log_k, log_k_mask=ep.log_k_mask,
    )
    assert EpisodeFrames(**fields).task == "wipe the left mark normally"
    with pytest.raises(ValueError, match=r"state: expected float32"):
        EpisodeFrames(**{**fields, "state": ep.state.astype(np.float64)})
    with pytest.raises(ValueError, match=r"force_history: expected shape \(40, 20, 6\)"):
        EpisodeFrames(**{**fields, "force_history": ep.force_history[:, :10]})
    bad = ep.x_eq.copy()
    bad[3, 2] = np.nan
    with pytest.raises(ValueError, match=r"x_eq: expected finite values, found nan at \(3, 2\)"):
        EpisodeFrames(**{**fields, "x_eq": bad})
    with pytest.raises(ValueError, match=r"log_k_mask: expected bool"):
        EpisodeFrames(**{**fields, "log_k_mask": ep.log_k_mask.astype(np.float32)})
    with pytest.raises(ValueError, match=r"manner: expected one of"):
        EpisodeFrames(**{**fields, "manner": "gently"})
    with pytest.raises(ValueError, match=r"task: expected 'wipe the left mark normally'"):
        EpisodeFrames(**{**fields, "task": "wipe the right mark normally"})
    with pytest.raises(ValueError, match=r"timestamp: expected spacing"):
        EpisodeFrames(**{**fields, "timestamp": ep.timestamp * 1.1})
    with pytest.raises(ValueError, match=r"images\['wrist'\]: expected shape \(40, H, W, 3\)"):
        EpisodeFrames(**{**fields, "images": {**ep.images, "wrist": ep.images["wrist"][:5]}})


def test_export_round_trips_arrays_and_metadata(exported):
    eps, root, summary = exported
    assert summary.num_episodes == 3 and summary.num_frames == 120
    assert summary.minutes == pytest.approx(120 / 30 / 60)
    assert summary.size_bytes > 0 and np.isfinite(summary.mb_per_minute)
    ds = open_dataset(root, REPO)
    assert ds.meta.fps == 30 and ds.num_episodes == 3 and len(ds) == 120
    assert ds.meta.features["action.log_k_mask"]["dtype"] == "bool"
    # Frame 45 = episode 1, frame 5; its chunk covers frames 5..36 of that episode.
    item = ds[45]
    ep = eps[1]
    assert int(item["episode_index"]) == 1 and int(item["frame_index"]) == 5
    np.testing.assert_array_equal(item["observation.state"].numpy(), ep.state[5])
    np.testing.assert_array_equal(item["observation.force_history"].numpy(), ep.force_history[5])
    np.testing.assert_array_equal(item["action"].numpy(), ep.action[5:37])
    assert item["action.log_k_mask"].dtype == torch.bool
    np.testing.assert_array_equal(item["action.log_k_mask"].numpy(), ep.log_k_mask[5:37])
    assert not item["action_is_pad"].any()
    assert item["task"] == "wipe the right mark firmly"
    assert item["observation.images.scene"].shape == (3, 32, 32)
    # Video is lossy; the bright mark column must survive decoding.
    img = (item["observation.images.scene"].permute(1, 2, 0).numpy() * 255)
    assert np.abs(img[:, :, 0].mean() - ep.images["scene"][5][:, :, 0].mean()) < 6.0
    # Near the episode end the chunk is padded with the last frame and flagged.
    last = ds[39]
    assert last["action_is_pad"].sum() == 31
    np.testing.assert_array_equal(last["action"][1:].numpy(), np.repeat(eps[0].action[39:40], 31, axis=0))
    meta = load_episode_meta(root)
    assert list(meta["session_id"]) == ["sess0", "sess1", "sess2"]
    assert list(meta["manner"]) == ["normally", "firmly", "firmly"]
    assert (root / EPISODES_TABLE).is_file()


def test_masked_log_k_stats_ignore_filler(exported):
    eps, root, _ = exported
    stats = load_log_k_stats(root)
    lk = np.concatenate([e.log_k for e in eps]).astype(np.float64)
    m = np.concatenate([e.log_k_mask for e in eps])
    for axis in range(6):
        vals = lk[m[:, axis], axis]
        assert stats["count"][axis] == vals.size
        if vals.size:
            assert stats["mean"][axis] == pytest.approx(vals.mean(), rel=1e-9)
            assert stats["std"][axis] == pytest.approx(vals.std(), rel=1e-9, abs=1e-12)
    assert stats["count"][3] == 0  # rotational labels all masked in the synthetic data


def test_rebuild_is_byte_identical(exported, tmp_path):
    eps, root, _ = exported
    before = _tree_digest(root)
    export_lerobot_dataset(eps, root, REPO)  # in-place rebuild (staged, then renamed)
    assert _tree_digest(root) == before
    assert not [p for p in root.parent.iterdir() if p.name.startswith(".")]  # no staging left behind


def test_chunk_delta_timestamps():
    d = chunk_delta_timestamps(32)
    assert d["action"] == pytest.approx([i / 30 for i in range(32)])
    assert d["action.log_k_mask"] == d["action"]
    with pytest.raises(ValueError, match="chunk_size"):
        chunk_delta_timestamps(0)


def test_split_by_session_and_operator_never_mixes_groups():
    import pandas as pd

    rows = [
        {"episode_index": i, "session_id": f"s{i // 2}", "operator": f"op{i % 3}"} for i in range(20)
    ]
    meta = pd.DataFrame(rows)
    sp = split_episodes(meta, by="session", val_fraction=0.2, test_fraction=0.2, seed=3)
    assert sorted(sp["train"] + sp["val"] + sp["test"]) == list(range(20))
    sessions = {k: {f"s{i // 2}" for i in v} for k, v in sp.items()}
    assert not (sessions["train"] & sessions["val"]) and not (sessions["train"] & sessions["test"])
    assert len(sessions["val"]) == 2 and len(sessions["test"]) == 2
    assert split_episodes(meta, by="session", val_fraction=0.2, test_fraction=0.2, seed=3) == sp
    assert split_episodes(meta, by="session", val_fraction=0.2, test_fraction=0.2, seed=4) != sp
    op = split_episodes(meta, by="operator", val_fraction=0.3, test_fraction=0.3, seed=0)
    ops = {k: {f"op{i % 3}" for i in v} for k, v in op.items()}
    assert all(len(v) == 1 for v in ops.values()) and len(set.union(*ops.values())) == 3
    with pytest.raises(ValueError, match="cannot give non-empty train"):
        split_episodes(meta[meta["operator"] != "op2"], by="operator", val_fraction=0.3, test_fraction=0.3)
    with pytest.raises(ValueError, match="by: expected 'session' or 'operator'"):
        split_episodes(meta, by="frame")


@pytest.mark.slow
def test_stock_act_trains_on_the_dataset(exported):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata
    from lerobot.policies.act.configuration_act import ACTConfig
    from lerobot.policies.factory import make_policy, make_pre_post_processors

    _, root, _ = exported
    torch.manual_seed(0)
    meta = LeRobotDatasetMetadata(REPO, root=root)
    cfg = ACTConfig(
        pretrained_backbone_weights=None, dim_model=32, n_heads=2, dim_feedforward=64,
        n_encoder_layers=1, n_decoder_layers=1, chunk_size=32, n_action_steps=32, use_vae=False,
        device="cpu",
    )
    policy = make_policy(cfg, ds_meta=meta)
    pre, _ = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    ds = open_dataset(root, REPO, chunk_size=32)
    loader = torch.utils.data.DataLoader(ds, batch_size=8, shuffle=True, generator=torch.Generator().manual_seed(0))
    opt = cfg.get_optimizer_preset().build(policy.get_optim_params())
    batch = pre(next(iter(loader)))
    policy.train()
    losses = []
    for _ in range(8):
        loss, _ = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss.detach()))
    assert all(np.isfinite(losses))
    assert losses[-1] < losses[0]
