"""Compliance policies: force token, losses and masking, chunk shapes, save/load, optimisation."""

import math

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from compliance.learning.backbone import TinySmolVLMSpec, find_smolvlm2_in_cache, resolve_backbone
from compliance.learning.dataset import export_lerobot_dataset, open_dataset
from compliance.learning.episode import synthetic_episode
from compliance.learning.force_encoder import ForceHistoryEncoder, augment_force_history
from compliance.learning.policies import FIXED_STIFFNESS, POLICY_TYPES
from compliance.learning.policies.modeling_compliance_smolvla import masked_huber
from compliance.learning.training import build_policy, prepare_batch, training_stats

REPO = "local/compliance_policies"


@pytest.fixture(scope="module")
def data(tmp_path_factory):
    from lerobot.datasets.dataset_metadata import LeRobotDatasetMetadata

    rng = np.random.default_rng(1)
    eps = [
        synthetic_episode(rng, f"s{i}", "op0", m, r, num_frames=40, image_size=32)
        for i, (m, r) in enumerate([("normally", "left"), ("firmly", "right"), ("firmly", "left")])
    ]
    root = tmp_path_factory.mktemp("ds") / "policies"
    export_lerobot_dataset(eps, root, REPO)
    meta = LeRobotDatasetMetadata(REPO, root=root)
    stats = training_stats(meta, root)
    ds = open_dataset(root, REPO)
    raw = next(iter(torch.utils.data.DataLoader(ds, batch_size=6, shuffle=True, generator=torch.Generator().manual_seed(0))))
    return meta, stats, raw, root


def make(data, policy_type, **overrides):
    meta, stats, raw, _ = data
    torch.manual_seed(0)
    cfg, policy, pre, post = build_policy(policy_type, meta, stats, "cpu", {"num_steps": 3, **overrides})
    return cfg, policy, pre, post, prepare_batch(raw, pre, "cpu")


def test_force_encoder_architecture():
    enc = ForceHistoryEncoder(48)
    convs = [m for m in enc.conv if isinstance(m, torch.nn.Conv1d)]
    assert [(c.in_channels, c.out_channels, c.kernel_size[0]) for c in convs] == [(6, 32, 5), (32, 64, 5)]
    assert (enc.proj.in_features, enc.proj.out_features) == (64, 48)
    x = torch.randn(3, 20, 6)
    y = enc(x)
    assert y.shape == (3, 48)
    # Reference: the same layers applied by hand.
    h = F.relu(convs[1](F.relu(convs[0](x.transpose(1, 2))))).mean(2)
    torch.testing.assert_close(y, enc.proj(h))
    with pytest.raises(ValueError, match=r"force: expected shape \(B, T, 6\)"):
        enc(torch.randn(3, 20, 5))


def test_force_augmentation_statistics():
    torch.manual_seed(0)
    n = 40000
    force = torch.zeros(n, 20, 6)
    biased, keep = augment_force_history(force, dropout_p=0.15, bias_max=1.0)
    drop_rate = 1 - keep.float().mean().item()
    assert abs(drop_rate - 0.15) < 4 * math.sqrt(0.15 * 0.85 / n)
    bias = biased[:, 0, :]
    assert torch.equal(biased, bias[:, None, :].expand_as(biased))  # constant over the window
    assert bias.abs().max() <= 1.0
    assert abs(bias.mean().item()) < 0.01
    assert abs(bias.var().item() - 1.0 / 3.0) < 0.01  # U(-1, 1)
    _, none = augment_force_history(force[:100], dropout_p=0.0, bias_max=1.0)
    _, all_ = augment_force_history(force[:100], dropout_p=1.0, bias_max=1.0)
    assert none.all() and not all_.any()


def test_force_token_is_zero_exactly_when_dropped(data):
    _, policy, _, _, batch = make(data, "compliance_smolvla")
    big = {"observation.force_history": batch["observation.force_history"].repeat(500, 1, 1)}
    torch.manual_seed(1)
    token = policy.force_token(big, train=True)
    zero = (token == 0).all(dim=1)
    assert abs(zero.float().mean().item() - 0.15) < 0.03
    assert (token[~zero].abs().sum(dim=1) > 0).all()
    assert not (policy.force_token(big, train=False) == 0).all(dim=1).any()


def test_force_token_is_first_in_the_suffix(data):
    cfg, policy, _, _, _ = make(data, "compliance_smolvla")
    model = policy.model
    x_t = torch.randn(2, cfg.chunk_size, cfg.max_action_dim)
    t = torch.tensor([0.3, 0.7])
    token = torch.randn(2, model.vlm_with_expert.expert_hidden_size)
    embs, pad, att = model.embed_suffix(x_t, t, token)
    plain, _, _ = model.embed_suffix(x_t, t)
    assert embs.shape[1] == cfg.chunk_size + 1
    torch.testing.assert_close(embs[:, 0], token)
    torch.testing.assert_close(embs[:, 1:], plain)
    assert pad.all() and att[:, 0].all()


def test_state_token_follows_the_force_token_in_the_suffix(data):
    cfg, policy, _, _, batch = make(data, "compliance_smolvla", state_in_suffix=True)
    policy.eval()
    ctx = policy.suffix_context(batch, train=False)
    assert ctx.shape == (6, 2, policy.model.vlm_with_expert.expert_hidden_size)
    torch.testing.assert_close(ctx[:, 0], policy.force_token(batch, train=False))
    torch.testing.assert_close(ctx[:, 1], policy.model.state_encoder(policy.prepare_state(batch)))
    x_t = torch.randn(6, cfg.chunk_size, cfg.max_action_dim)
    embs, pad, att = policy.model.embed_suffix(x_t, torch.full((6,), 0.5), ctx)
    assert embs.shape[1] == cfg.chunk_size + 2 and att[:, :2].all()
    loss, _ = policy.forward(batch)
    loss.backward()
    assert policy.model.state_encoder[0].weight.grad.abs().sum() > 0  # the loss reaches the state token
    _, plain, _, _, _ = make(data, "compliance_smolvla")
    assert plain.model.state_encoder is None and plain.suffix_context(batch, train=False).shape[1] == 1


@pytest.mark.parametrize("state_velocity", [True, False])
def test_state_velocity_off_hides_dq_and_keeps_q(data, state_velocity):
    cfg, policy, _, _, batch = make(data, "compliance_smolvla", state_velocity=state_velocity)
    noise = torch.randn(6, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(4))
    base = policy.predict_chunk(batch, noise=noise)["x_eq"]

    def moved(sl, delta):
        b = dict(batch)
        b["observation.state"] = batch["observation.state"].clone()
        b["observation.state"][..., sl] += delta
        return policy.predict_chunk(b, noise=noise)["x_eq"]

    dq_moved, q_moved = moved(slice(7, 14), 3.0), moved(slice(0, 7), 3.0)
    assert not torch.equal(q_moved, base)  # q is read either way
    if state_velocity:
        assert not torch.equal(dq_moved, base)
    else:
        torch.testing.assert_close(dq_moved, base, rtol=0, atol=0)
        assert (policy.prepare_state(batch)[:, 7:14] == 0).all()
        loss, _ = policy.forward(batch)
        assert torch.isfinite(loss)


def test_state_proprio_off_hides_the_whole_state(data):
    cfg, policy, _, _, batch = make(data, "compliance_smolvla", state_proprio=False)
    noise = torch.randn(6, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(4))
    base = policy.predict_chunk(batch, noise=noise)["x_eq"]
    b = dict(batch)
    b["observation.state"] = batch["observation.state"] + 3.0
    torch.testing.assert_close(policy.predict_chunk(b, noise=noise)["x_eq"], base, rtol=0, atol=0)
    assert (policy.prepare_state(batch) == 0).all()
    loss, _ = policy.forward(batch)
    assert torch.isfinite(loss)


def test_masked_huber_all_false_is_exactly_zero():
    pred = torch.randn(4, 32, 6, requires_grad=True)
    target = torch.randn(4, 32, 6)
    loss = masked_huber(pred, target, torch.zeros(4, 32, 6, dtype=torch.bool), 1.0)
    assert loss.item() == 0.0
    loss.backward()
    assert torch.equal(pred.grad, torch.zeros_like(pred))
    mask = torch.rand(4, 32, 6) > 0.5
    ref = sum(
        (0.5 * d**2 if abs(d) <= 1 else abs(d) - 0.5)
        for d in (pred - target)[mask].detach().tolist()
    ) / mask.sum().item()
    assert masked_huber(pred, target, mask, 1.0).item() == pytest.approx(ref, rel=1e-5)


def _reference_prefix(policy, batch):
    """The prefix embedding from the model's own parts (images, instruction, state), for reference losses."""
    images, img_masks = policy.prepare_images(batch)
    return policy.model.embed_prefix(
        images, img_masks, batch["observation.language.tokens"], batch["observation.language.attention_mask"],
        state=policy.prepare_state(batch),
    )


@pytest.mark.parametrize("policy_type", ["compliance_smolvla", "compliance_hybrid"])
def test_loss_matches_reference_and_mask(data, policy_type):
    cfg, policy, _, _, batch = make(data, policy_type)
    policy.eval()  # no force augmentation: deterministic token
    b, h = batch["action"].shape[:2]
    noise = torch.randn(b, h, cfg.max_action_dim)
    time = torch.full((b,), 0.4)
    loss, info = policy.forward(batch, noise=noise, time=time)
    # Reference from the model's raw outputs.
    from lerobot.policies.common.vla_utils import pad_vector

    prefix = _reference_prefix(policy, batch)
    actions = batch["action"][..., : cfg.flow_action_dim].clone()
    if cfg.flow_action_dim == 12:  # masked log K targets are the normalised masked mean, 0
        actions[..., 6:12] = actions[..., 6:12].masked_fill(~batch["action.log_k_mask"], 0.0)
    actions = pad_vector(policy.to_relative(actions, policy.tcp_position(batch)), cfg.max_action_dim)
    v, u, feats = policy.model.train_outputs(prefix, actions, noise, time, policy.force_token(batch, train=False))
    valid = ~batch["action_is_pad"]
    l1 = (v[..., :6] - u[..., :6]).abs()[valid].mean()
    mask = batch["action.log_k_mask"] & valid[..., None]
    pred = v[..., 6:12] if policy_type == "compliance_smolvla" else policy.model.log_k_head(feats)
    target = u[..., 6:12] if policy_type == "compliance_smolvla" else batch["action"][..., 6:12]
    hub = F.huber_loss(pred[mask], target[mask], delta=1.0)
    assert info["loss_x_eq"] == pytest.approx(l1.item(), rel=1e-5)
    assert info["loss_log_k"] == pytest.approx(hub.item(), rel=1e-5)
    assert loss.item() == pytest.approx(l1.item() + hub.item(), rel=1e-5)
    # All-false mask: exactly zero log K loss, finite total equal to the x_eq term, finite gradients.
    empty = dict(batch, **{"action.log_k_mask": torch.zeros_like(batch["action.log_k_mask"])})
    policy.train()
    torch.manual_seed(5)
    loss0, info0 = policy.forward(empty, noise=noise, time=time)
    assert info0["loss_log_k"] == 0.0 and loss0.item() == info0["loss_x_eq"]
    loss0.backward()
    assert all(torch.isfinite(p.grad).all() for p in policy.parameters() if p.grad is not None)


def test_unlabelled_log_k_weight_pulls_masked_entries_toward_the_masked_mean(data):
    cfg, policy, _, _, batch = make(data, "compliance_smolvla", unlabelled_log_k_weight=0.25)
    policy.eval()
    b, h = batch["action"].shape[:2]
    noise = torch.randn(b, h, cfg.max_action_dim, generator=torch.Generator().manual_seed(2))
    time = torch.full((b,), 0.4)
    _, info = policy.forward(batch, noise=noise, time=time)
    v, u, _ = policy.model.train_outputs(_reference_prefix(policy, batch), policy._flow_targets(batch), noise, time,
                                         policy.force_token(batch, train=False))
    valid = ~batch["action_is_pad"][..., None]
    labelled = batch["action.log_k_mask"] & valid
    unlabelled = ~batch["action.log_k_mask"] & valid
    assert unlabelled.any() and labelled.any()
    per = F.huber_loss(v[..., 6:12], u[..., 6:12], reduction="none", delta=1.0)
    w = labelled.float() + 0.25 * unlabelled.float()
    assert info["loss_log_k"] == pytest.approx(((per * w).sum() / w.sum()).item(), rel=1e-5)
    with pytest.raises(ValueError, match="unlabelled_log_k_weight"):
        make(data, "compliance_smolvla", unlabelled_log_k_weight=2.0)


def test_relative_positions_are_displacements_from_the_tcp(data):
    _, _, raw, _ = data
    cfg, policy, _, _, batch = make(data, "compliance_smolvla", action_frame="relative")
    got = policy._flow_targets(batch)
    # Reference in physical units, from the raw batch: (x_eq position - x_f position at the query) / scale.
    expected = (raw["action"][..., :3] - raw["observation.state"][:, None, 14:17]) / cfg.relative_scale_m
    torch.testing.assert_close(got[..., :3], expected, rtol=0, atol=2e-4)
    torch.testing.assert_close(got[..., 3:6], batch["action"][..., 3:6])  # rotations stay absolute
    anchor = policy.tcp_position(batch)
    torch.testing.assert_close(anchor, raw["observation.state"][:, 14:17], rtol=0, atol=1e-5)
    back = policy.to_absolute(policy.to_relative(batch["action"], anchor), anchor)
    torch.testing.assert_close(back, batch["action"], rtol=0, atol=1e-5)
    _, absolute, _, _, batch_abs = make(data, "compliance_smolvla")
    assert absolute.config.action_frame == "absolute"
    torch.testing.assert_close(absolute._flow_targets(batch_abs)[..., :6], batch_abs["action"][..., :6])
    with pytest.raises(ValueError, match="action_frame: expected one of"):
        make(data, "compliance_smolvla", action_frame="tcp")


@pytest.mark.parametrize("policy_type", POLICY_TYPES)
def test_chunk_shapes_and_execution_stiffness(data, policy_type):
    cfg, policy, _, _, batch = make(data, policy_type)
    loss, info = policy.forward(batch)
    assert torch.isfinite(loss)
    out = policy.predict_chunk(batch)
    assert out["x_eq"].shape == (6, 32, 6) and out["log_k"].shape == (6, 32, 6)
    assert torch.isfinite(out["x_eq"]).all() and torch.isfinite(out["log_k"]).all()
    if policy_type in ("compliance_force_in", "compliance_pose_only"):
        assert info["loss_log_k"] == 0.0
        expected = torch.log(torch.tensor(FIXED_STIFFNESS)).expand(6, 32, 6)
        torch.testing.assert_close(out["log_k"], expected)
    assert (policy.model.force_encoder is None) == (policy_type == "compliance_pose_only")


def test_fitted_k_uses_the_given_constants(data):
    fitted = [141.1, 149.5, 158.4, 5.0, 5.0, 5.0]
    cfg, policy, _, _, batch = make(data, "compliance_pose_only", stiffness_source="fitted", fitted_stiffness=fitted)
    out = policy.predict_chunk(batch)
    torch.testing.assert_close(out["log_k"][0, 0], torch.log(torch.tensor(fitted)))
    with pytest.raises(ValueError, match="fitted_stiffness: required"):
        make(data, "compliance_pose_only", stiffness_source="fitted")


def test_save_load_round_trip_predicts_the_same_chunk(data, tmp_path):
    from compliance.learning.inference import load_policy

    cfg, policy, pre, post, batch = make(data, "compliance_smolvla")
    policy.save_pretrained(tmp_path)
    pre.save_pretrained(tmp_path)
    post.save_pretrained(tmp_path)
    noise = torch.randn(6, cfg.chunk_size, cfg.max_action_dim, generator=torch.Generator().manual_seed(3))
    expected = policy.predict_chunk(batch, noise=noise)
    loaded, pre2, _ = load_policy(tmp_path, device="cpu")
    assert type(loaded) is type(policy) and loaded.config.type == "compliance_smolvla"
    got = loaded.predict_chunk(batch, noise=noise)
    torch.testing.assert_close(got["x_eq"], expected["x_eq"], rtol=0, atol=0)
    torch.testing.assert_close(got["log_k"], expected["log_k"], rtol=0, atol=0)
    torch.testing.assert_close(loaded.action_std, policy.action_std)


def test_optimisation_reduces_the_loss(data):
    cfg, policy, _, _, batch = make(data, "compliance_smolvla")
    opt = torch.optim.AdamW(policy.get_optim_params(), lr=3e-3)
    g = torch.Generator().manual_seed(0)
    b, h = batch["action"].shape[:2]
    noise = torch.randn(b, h, cfg.max_action_dim, generator=g)
    time = torch.rand(b, generator=g) * 0.9 + 0.05
    policy.eval()  # fixed token, so the objective is a fixed function of the weights
    first = policy.forward(batch, noise=noise, time=time)[0].item()
    for _ in range(40):
        loss, _ = policy.forward(batch, noise=noise, time=time)
        opt.zero_grad()
        loss.backward()
        opt.step()
    last = policy.forward(batch, noise=noise, time=time)[0].item()
    assert last < 0.6 * first


def test_backbone_choices():
    tiny = resolve_backbone("tiny", TinySmolVLMSpec(image_size=64))
    assert tiny.image_size == 64 and not tiny.load_vlm_weights and tiny.num_text_layers == 2
    assert resolve_backbone(tiny.vlm_model_name).vlm_model_name == tiny.vlm_model_name
    with pytest.raises(FileNotFoundError, match="neither one of"):
        resolve_backbone("/nonexistent/backbone")
    with pytest.raises(ValueError, match="patch grid side"):
        TinySmolVLMSpec(image_size=48, patch_size=16, scale_factor=2)


def test_smolvlm2_is_found_only_with_config_and_weights(tmp_path, monkeypatch):
    """The cache lookup on a hub cache laid out by hand: empty, config only, then config and weights."""
    import json

    from huggingface_hub import constants

    from compliance.learning.backbone import SMOLVLM2_REPO_ID

    monkeypatch.setattr(constants, "HF_HUB_CACHE", str(tmp_path))
    with pytest.raises(FileNotFoundError, match=f"huggingface-cli download {SMOLVLM2_REPO_ID}"):
        find_smolvlm2_in_cache()
    repo = tmp_path / f"models--{SMOLVLM2_REPO_ID.replace('/', '--')}"
    snapshot = repo / "snapshots" / "abc123"
    snapshot.mkdir(parents=True)
    (repo / "refs").mkdir()
    (repo / "refs" / "main").write_text("abc123")
    (snapshot / "config.json").write_text(json.dumps(
        {"vision_config": {"image_size": 512}, "text_config": {"num_hidden_layers": 32}}))
    with pytest.raises(FileNotFoundError, match="safetensors weights"):
        find_smolvlm2_in_cache()
    (snapshot / "model.safetensors").write_bytes(b"")
    assert find_smolvlm2_in_cache() == snapshot
    chosen = resolve_backbone("smolvlm2-500m")
    assert (chosen.vlm_model_name, chosen.load_vlm_weights, chosen.image_size, chosen.num_text_layers) == (
        SMOLVLM2_REPO_ID, True, 512, 32)


def test_tiny_tokenizer_has_smolvlm_special_tokens():
    from transformers import AutoProcessor

    proc = AutoProcessor.from_pretrained(resolve_backbone("tiny").vlm_model_name)
    tok = proc.tokenizer
    for name in ("fake_image_token", "image_token", "global_image_token", "end_of_utterance_token"):
        assert isinstance(getattr(tok, name), str)
    ids = {tok.fake_image_token_id, tok.global_image_token_id, tok.image_token_id}
    assert len(ids) == 3 and all(i < len(tok) for i in ids)
    a = tok("wipe the left mark firmly\n")["input_ids"]
    b = tok("wipe the right mark firmly\n")["input_ids"]
    assert a != b and len(a) <= 8  # whole-word merges for the instruction vocabulary


def test_registry_resolves_the_compliance_types():
    from lerobot.configs import PreTrainedConfig
    from lerobot.policies.factory import get_policy_class

    for t in POLICY_TYPES:
        assert t in PreTrainedConfig.get_known_choices()
        assert get_policy_class(t).name == t


def test_embed_prefix_is_lerobots_composed_of_frozen_parts(data):
    from lerobot.policies.smolvla.modeling_smolvla import VLAFlowMatching

    _, policy, _, _, batch = make(data, "compliance_smolvla")
    images, img_masks = policy.prepare_images(batch)
    args = (images, img_masks, batch["observation.language.tokens"], batch["observation.language.attention_mask"])
    state = policy.prepare_state(batch)
    ours = policy.model.embed_prefix(*args, state=state)
    ref = VLAFlowMatching.embed_prefix(policy.model, *args, state=state)
    for a, b in zip(ours, ref, strict=True):
        assert a.dtype == b.dtype and torch.equal(a, b)
    # The batch-level prefix takes the frozen parts from the batch when they are there.
    parts = policy.frozen_prefix_parts(batch)
    cached = dict(batch, **dict(zip(
        ("observation.prefix.image_embs", "observation.prefix.image_pad",
         "observation.prefix.lang_embs", "observation.prefix.lang_pad"), parts, strict=True)))
    del cached["observation.images.scene"], cached["observation.images.wrist"]
    for a, b in zip(policy.embed_prefix(cached), ref, strict=True):
        assert torch.equal(a, b)


def test_masked_and_constant_log_k_axes_keep_inputs_and_loss_bounded(data):
    """Synthetic labels: rotations all masked, x and y constant (ln 150) with filler 0 where masked."""
    from compliance.learning.training import LOG_K_STD_FLOOR

    _, stats, _, _ = data
    std = np.asarray(stats["action"]["std"])[6:12]
    mean = np.asarray(stats["action"]["mean"])[6:12]
    assert std[0] == pytest.approx(LOG_K_STD_FLOOR) and std[1] == pytest.approx(LOG_K_STD_FLOOR)  # constant axes
    assert mean[3] == 0.0 and std[3] == 1.0  # no valid label: identity normalisation
    cfg, policy, _, _, batch = make(data, "compliance_smolvla")
    mask = batch["action.log_k_mask"]
    assert (~mask[..., 0]).any() and not mask[..., 3].any()
    raw = batch["action"][..., 6:12]
    # The preprocessor still maps the filler 0 of a constant axis far out: (0 - ln 150) / 0.1 = -50.
    assert raw[..., 0][~mask[..., 0]].min() < -40
    targets = policy._flow_targets(batch)
    log_k = targets[..., 6:12]
    assert torch.isfinite(targets).all()
    assert torch.equal(log_k[~mask], torch.zeros_like(log_k[~mask]))  # masked -> normalised masked mean
    assert log_k[..., :2].abs().max() < 1e-4  # constant axes: every valid label sits at the mean
    assert log_k.abs().max() < 5  # the varying axis (z) stays within a few standard deviations
    assert targets[..., :6].abs().max() < 10
    b, h = targets.shape[:2]
    g = torch.Generator().manual_seed(0)
    noise = torch.randn(b, h, cfg.max_action_dim, generator=g)
    for t in (0.05, 0.5, 0.95):
        time = torch.full((b,), t)
        x_t = time[:, None, None] * noise + (1 - time[:, None, None]) * targets
        assert x_t.abs().max() < 10  # the noisy action the expert sees
        for policy_type in ("compliance_smolvla", "compliance_hybrid"):
            _, p, _, _, bt = make(data, policy_type)
            p.eval()
            loss, info = p.forward(bt, noise=noise, time=time)
            assert torch.isfinite(loss) and 0 < loss.item() < 10, (policy_type, t, info)
            assert info["loss_log_k"] < 5


def test_checkpoint_paths_resolve_through_the_run_folder_and_its_pointers(tmp_path):
    from compliance.learning.inference import resolve_checkpoint_dir

    run = tmp_path / "ours-seed0"
    for step in ("000250", "000500"):
        (run / "checkpoints" / step / "pretrained_model").mkdir(parents=True)
        (run / "checkpoints" / step / "pretrained_model" / "config.json").write_text("{}")
    (run / "checkpoints" / "best").write_text("000250")
    (run / "checkpoints" / "last").write_text("000500")
    best = run / "checkpoints" / "000250" / "pretrained_model"
    assert resolve_checkpoint_dir(best) == best
    assert resolve_checkpoint_dir(run) == best  # the run's best checkpoint
    assert resolve_checkpoint_dir(run / "checkpoints" / "best" / "pretrained_model") == best
    assert resolve_checkpoint_dir(run / "checkpoints" / "last") == run / "checkpoints" / "000500" / "pretrained_model"
    (run / "checkpoints" / "best").unlink()
    assert resolve_checkpoint_dir(run) == run / "checkpoints" / "000500" / "pretrained_model"  # no best: the last
    with pytest.raises(FileNotFoundError, match="no config.json"):
        resolve_checkpoint_dir(tmp_path / "nothing")
