"""Trajectory proposal heads: the paper's anchor head and the GMM / diffusion / regression baselines.

Output contract, learning a bimodal toy (two modes, same H), the GMM NLL against a hand
computation, reproducible diffusion sampling, every head (and baseline) through `navwm-train`
with an exact save/load, the Table 3 ablations, and loading checkpoints written before the
baseline heads existed (tiny sizes, CPU, seconds).
"""

import dataclasses
import json
import math

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

from navwm.inference import Predictor
from navwm.model.config import PROPOSAL_HEADS, NavWMConfig, TrajectoryConfig, preset
from navwm.model.heads import AnchorTrajectoryHead, build_anchor_codebook, waypoint_features
from navwm.model.losses import closest_candidate, gmm_nll
from navwm.model.navwm import CheckpointError, NavWM, sample_seeds
from navwm.model.proposals import build_proposal_head
from navwm.train.cli import train_main
from navwm.train.data import SyntheticLatentSource

Q, D, N = 2, 8, 4  # pooled tokens, width, horizon of the toy heads


def _head(name: str, k: int = 4, hidden: int = 64, **kw):
    tc = TrajectoryConfig(head=name, num_anchors=1 if name == "regression" else k, hidden=hidden, **kw)
    return build_proposal_head(tc, D, Q, N)


def _modes() -> tuple[torch.Tensor, torch.Tensor]:
    """Two (N, 3) trajectories from the same start: a left arc and its mirror image (right)."""
    yaw = 0.3 * torch.arange(1, N + 1, dtype=torch.float32)
    xy = torch.cumsum(torch.stack([torch.cos(yaw - 0.15), torch.sin(yaw - 0.15)], -1), 0)  # (N, 2)
    left = torch.cat([xy, yaw[:, None]], -1)
    return left, left * torch.tensor([1.0, -1.0, -1.0])


def _ade(wp: torch.Tensor, ref: torch.Tensor) -> torch.Tensor:
    """(K, N, 3) candidates vs (N, 3) -> (K,) mean (x, y) distance."""
    return (wp[..., :2] - ref[:, :2]).norm(dim=-1).mean(-1)


# --------------------------------------------------------------------------- output contract
@pytest.mark.parametrize("name", PROPOSAL_HEADS)
def test_every_head_keeps_the_output_contract(name):
    torch.manual_seed(0)
    head = _head(name, k=5)
    k = 1 if name == "regression" else 5
    out = head(torch.randn(3, Q, D))
    assert out["waypoints"].shape == (3, k, N, 3)
    assert out["probs"].shape == (3, k) and out["targets"].shape == (3, k, 2)
    torch.testing.assert_close(out["probs"].sum(-1), torch.ones(3), rtol=0, atol=1e-6)
    assert bool((out["probs"] >= 0).all()) and bool(torch.isfinite(out["waypoints"]).all())
    assert bool((out["waypoints"][..., 2].abs() <= math.pi).all())  # yaw comes out wrapped
    if name == "diffusion":
        torch.testing.assert_close(out["probs"], torch.full((3, k), 1.0 / k), rtol=0, atol=0)
    gt = torch.randn(3, N, 3)
    loss, logs, matched = head.loss(out, gt, generator=torch.Generator().manual_seed(0))
    loss = loss.detach()
    assert loss.ndim == 0 and bool(torch.isfinite(loss)) and float(loss) >= 0 and "traj" in logs
    assert matched.shape == (3,) and matched.dtype == torch.long
    assert matched.tolist() == closest_candidate(out["waypoints"], gt).tolist()
    assert (head.anchors is not None) == (name == "anchor")  # only the anchor head has a codebook


def test_closest_candidate_is_the_smallest_ade():
    gt = torch.zeros(2, 3, 3)
    cand = torch.zeros(2, 3, 3, 3)
    cand[0, 0, :, 0] = 1.0  # ADE 1
    cand[0, 1, :, 1] = 0.5  # ADE 0.5  <- sample 0
    cand[0, 2, :, 2] = 3.0  # ADE 0 in (x, y) but a wrong yaw: yaw does not count  <- would win
    cand[1, :, :, 0] = torch.tensor([2.0, 1.0, 0.1])[:, None]  # <- sample 1: candidate 2
    assert closest_candidate(cand, gt).tolist() == [2, 2]
    cand[0, 2, :, 0] = 0.7
    assert closest_candidate(cand, gt).tolist() == [1, 2]
    with pytest.raises(ValueError, match="closest_candidate"):
        closest_candidate(cand[0], gt)


# --------------------------------------------------------------------------- learning a bimodal toy
@pytest.mark.parametrize("name", PROPOSAL_HEADS)
def test_heads_learn_a_bimodal_toy(name):
    """Same H for every sample, half turn left and half right: multimodal heads must cover both
    modes after 30 Adam steps, the regressor must land on their mean (what Huber gives here)."""
    torch.manual_seed(0)
    left, right = _modes()
    b = 64
    gt = torch.stack([left if i % 2 == 0 else right for i in range(b)])  # (B, N, 3)
    gt[..., :2] += 0.05 * torch.randn(b, N, 2)  # a little spread so the codebook sees two clusters
    pooled = torch.randn(1, Q, D).expand(b, -1, -1).contiguous()
    k = 8 if name == "diffusion" else 4
    head = _head(name, k=k)
    if name == "anchor":
        head.anchors.copy_(torch.from_numpy(build_anchor_codebook(gt[:, -1, :2].numpy(), k, seed=0)))
    # The stochastic head's loss is evaluated on one fixed set of draws before and after.
    ev = torch.Generator().manual_seed(7)
    ev_noise, ev_tau = torch.randn(b, 4 * N, generator=ev), torch.rand(b, generator=ev)

    def eval_loss() -> float:
        with torch.no_grad():
            return float(head.loss(head(pooled), gt, noise=ev_noise, tau=ev_tau)[0])

    before = eval_loss()
    opt = torch.optim.Adam(head.parameters(), lr=1e-2)
    gen = torch.Generator().manual_seed(1)
    for _ in range(30):
        loss, _, _ = head.loss(head(pooled, generator=gen), gt, generator=gen)
        opt.zero_grad()
        loss.backward()
        opt.step()
    after = eval_loss()
    assert after < 0.7 * before, (before, after)
    with torch.no_grad():
        wp = head(pooled[:1], generator=torch.Generator().manual_seed(5))["waypoints"][0]  # (K, N, 3)
    d_left, d_right, d_mean = _ade(wp, left).min(), _ade(wp, right).min(), _ade(wp, (left + right) / 2).min()
    sep = float(_ade(left[None], right))  # ~2.1 spacing units between the modes
    if name == "regression":
        assert float(d_mean) < 0.3 and min(float(d_left), float(d_right)) > 0.35 * sep, (d_mean, d_left, d_right)
    else:
        assert max(float(d_left), float(d_right)) < 0.25 * sep, (name, d_left, d_right)


# --------------------------------------------------------------------------- GMM NLL by hand
def test_gmm_nll_matches_a_hand_computation():
    # One component, two dims: z = (1.5 - 1) / 0.5 = 1 and (0 - -2) / 2 = 1.
    logits, mean = torch.zeros(1, 1), torch.tensor([[[1.0, -2.0]]])
    log_std = torch.log(torch.tensor([[[0.5, 2.0]]]))
    target = torch.tensor([[1.5, 0.0]])
    expected = (0.5 + math.log(0.5) + 0.5 * math.log(2 * math.pi)) + (0.5 + math.log(2.0) + 0.5 * math.log(2 * math.pi))
    torch.testing.assert_close(gmm_nll(logits, mean, log_std, target), torch.tensor([expected]), rtol=1e-6, atol=1e-6)
    # Two components with weights 0.25 / 0.75, unit std, 1-D: NLL = -log(0.25 N(0; 0, 1) + 0.75 N(0; 2, 1)).
    two = gmm_nll(torch.log(torch.tensor([[0.25, 0.75]])), torch.tensor([[[0.0], [2.0]]]), torch.zeros(1, 2, 1), torch.zeros(1, 1))
    pdf = lambda x, m: math.exp(-0.5 * (x - m) ** 2) / math.sqrt(2 * math.pi)
    torch.testing.assert_close(two, torch.tensor([-math.log(0.25 * pdf(0, 0) + 0.75 * pdf(0, 2))]), rtol=1e-6, atol=1e-6)


def test_gmm_head_loss_is_the_per_dimension_nll_above_its_floor():
    head = _head("gmm", k=1)
    gt = torch.tensor([[[1.0, 0.5, 0.2], [2.0, 1.0, 0.4], [3.0, 1.2, 0.5], [4.0, 1.5, 0.6]]])  # (1, N, 3)
    feats = waypoint_features(gt).flatten(1)  # (1, F): (x, y, cos yaw - 1, sin yaw) per waypoint
    mean = feats[:, None] + 0.3  # every dim off by 0.3
    log_std = torch.full_like(mean, math.log(0.6))  # z = 0.5 everywhere
    f = 4 * N
    out = {"mixture_logits": torch.zeros(1, 1), "mean": mean, "log_std": log_std, "waypoints": gt[:, None]}
    loss, logs, matched = head.loss(out, gt)
    nll = f * (0.5 * 0.5**2 + math.log(0.6) + 0.5 * math.log(2 * math.pi))
    torch.testing.assert_close(logs["gmm_nll"], torch.tensor(nll), rtol=1e-5, atol=1e-5)
    floor = math.log(0.05) + 0.5 * math.log(2 * math.pi)  # the default gmm_min_std
    torch.testing.assert_close(loss, torch.tensor(nll / f - floor), rtol=1e-5, atol=1e-5)
    # The forward pass clamps the std to [gmm_min_std, gmm_max_std].
    with torch.no_grad():
        head.params[-1].bias.fill_(-50.0)
    assert torch.allclose(head(torch.randn(2, Q, D))["log_std"], torch.tensor(math.log(0.05)))


# --------------------------------------------------------------------------- diffusion sampling
def test_diffusion_sampling_is_reproducible():
    torch.manual_seed(0)
    head = _head("diffusion", k=6, diffusion_steps=4)
    pooled = torch.randn(2, Q, D)
    a = head(pooled, generator=torch.Generator().manual_seed(11))["waypoints"]
    b = head(pooled, generator=torch.Generator().manual_seed(11))["waypoints"]
    c = head(pooled, generator=torch.Generator().manual_seed(12))["waypoints"]
    torch.testing.assert_close(a, b, rtol=0, atol=0)
    assert not torch.allclose(a, c)
    # No generator: seeded 0, so two calls (and Predictor.predict with seed 0) agree.
    torch.testing.assert_close(head(pooled)["waypoints"], head(pooled, generator=torch.Generator().manual_seed(0))["waypoints"], rtol=0, atol=0)
    # Explicit noise is what the generator would have drawn.
    noise = torch.randn(2, 6, 4 * N, generator=torch.Generator().manual_seed(11))
    torch.testing.assert_close(head(pooled, noise=noise)["waypoints"], a, rtol=0, atol=0)
    with pytest.raises(ValueError, match="noise must be"):
        head(pooled, noise=noise[:, :3])
    d1, d2 = head.draws([3, 4], "cpu"), head.draws([3, 4], "cpu")
    for key in ("sample_noise", "train_noise", "train_tau"):
        torch.testing.assert_close(d1[key], d2[key], rtol=0, atol=0)
    assert d1["sample_noise"].shape == (2, 6, 4 * N) and d1["train_tau"].shape == (2,)


def test_sample_seeds_depend_on_the_sample_not_its_batch():
    cfg = preset("tiny")
    src = SyntheticLatentSource(cfg, 8, seed=1)
    full = sample_seeds(src.batch(np.arange(4), 0))
    assert sample_seeds(src.batch(np.array([2]), 0)) == [full[2]]
    assert len(set(full)) == 4 and sample_seeds(src.batch(np.arange(4), 1)) != full  # a new epoch, new draws
    # What DDP relies on: two half batches average to the full batch, draws of the diffusion head included.
    model = _tiny("diffusion")
    with torch.no_grad():
        whole = model.loss(src.batch(np.arange(4), 0))[1]
        halves = [model.loss(src.batch(np.arange(2) + 2 * i, 0))[1] for i in range(2)]
    for key in ("traj", "action", "total"):
        torch.testing.assert_close(torch.tensor(whole[key]), torch.tensor((halves[0][key] + halves[1][key]) / 2), rtol=1e-5, atol=1e-6)


def _tiny(head: str, **kw) -> NavWM:
    base = preset("tiny")
    k = 1 if head == "regression" else base.trajectory.num_anchors
    tc = TrajectoryConfig(head=head, num_anchors=k, hidden=32, diffusion_steps=3)
    torch.manual_seed(0)
    return NavWM(preset("tiny", trajectory=tc, **kw))


@pytest.mark.parametrize("name", ("gmm", "diffusion"))
def test_stage2_conditions_the_cdit_on_the_closest_predicted_candidate(name, monkeypatch):
    model = _tiny(name)
    batch = SyntheticLatentSource(model.config, 8, seed=2).batch(np.arange(4), 0)
    seen = {}
    real = model.velocity

    def spy(z, tau, rel, ctx, obs, *prior):
        seen["rel"] = rel.clone()
        return real(z, tau, rel, ctx, obs, *prior)

    monkeypatch.setattr(model, "velocity", spy)
    with torch.no_grad():
        loss1, logs1 = model.loss(batch, stage=1)
        loss2, logs2 = model.loss(batch, stage=2)
        again, _ = model.loss(batch, stage=2)
        enc = model.encode(batch["context"], batch["obs"], batch["goal"], batch["goal_mask"])
        draws = model.trajectory.draws(sample_seeds(batch), "cpu")
        wp = model.propose(enc, noise=draws.get("sample_noise"))["waypoints"]  # (B, K, N, 3)
    gt, ar = batch["waypoints"], torch.arange(4)
    pose = wp[ar, closest_candidate(wp, gt), batch["fm_frame"]]  # (B, 3)
    sp = batch["spacing"]
    torch.testing.assert_close(seen["rel"], pose * torch.stack([sp, sp, torch.ones_like(sp)], -1), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(loss2, again, rtol=0, atol=0)  # per-sample draws: the same batch, the same loss
    assert "action" in logs1 and "traj" in logs1 and "action" not in logs2


# --------------------------------------------------------------------------- through navwm-train
def _train(out, *extra, steps="2"):
    return train_main(["--preset", "tiny", "--out", str(out), "--data", "synthetic:12", "--steps", steps, "--batch", "4",
                       "--log-every", "1", "--ckpt-every", "2", "--threads", "1", *extra])


@pytest.mark.parametrize("flags, head, reasoning, world_model", [
    (("--head", "gmm"), "gmm", True, True),
    (("--head", "diffusion"), "diffusion", True, True),
    (("--head", "regression"), "regression", True, True),
    (("--baseline", "vint"), "regression", False, False),
    (("--baseline", "nomad"), "diffusion", False, False),
    (("--baseline", "gmm"), "gmm", True, True),
])
def test_each_head_and_baseline_trains_and_reloads_exactly(tmp_path, flags, head, reasoning, world_model):
    _train(tmp_path, *flags)
    final = tmp_path / "stage1" / "final"
    model = NavWM.from_pretrained(final)
    cfg = model.config
    assert (cfg.trajectory.head, cfg.reasoning.enabled, cfg.world_model.enabled) == (head, reasoning, world_model)
    assert cfg.trajectory.num_anchors == (1 if head == "regression" else preset("tiny").trajectory.num_anchors)
    state = load_file(str(final / "model.safetensors"))
    own = model.state_dict()
    assert set(state) == set(own) and not any(k == "trajectory.anchors" for k in own)
    for k in state:
        torch.testing.assert_close(own[k], state[k], rtol=0, atol=0)
    assert json.loads((final / "anchors.json").read_text())["anchors_spacing_units"] is None
    # The trained, reloaded model predicts through the image API; the codebook is None here.
    rng = np.random.default_rng(0)
    frames = rng.integers(0, 256, (cfg.frames.context + 2, 32, 32, 3), dtype=np.uint8)
    pred = [Predictor(NavWM.from_pretrained(final)).predict(frames[:-2], frames[-2], frames[-1], seed=3) for _ in range(2)]
    assert pred[0].anchors is None and pred[0].waypoints.shape == (cfg.trajectory.num_anchors, cfg.frames.horizon, 3)
    np.testing.assert_array_equal(pred[0].waypoints, pred[1].waypoints)
    assert (pred[0].frames is not None) == world_model


def test_table3_ablations_build_and_train(tmp_path):
    for i, flags in enumerate((("--no-reasoning",), ("--no-world-model",), ("--no-trajectory",), ("--no-trajectory", "--no-reasoning"))):
        _train(tmp_path / str(i), *flags)
        cfg = NavWM.from_pretrained(tmp_path / str(i) / "stage1" / "final").config
        assert cfg.reasoning.enabled == ("--no-reasoning" not in flags) and cfg.world_model.enabled == ("--no-world-model" not in flags)
        assert cfg.trajectory.enabled == ("--no-trajectory" not in flags)
    # Without action prediction the world model trains on ground-truth poses, in both stages.
    _train(tmp_path / "2", "--stage", "2", steps="1")
    assert (tmp_path / "2" / "stage2" / "final" / "model.safetensors").is_file()


def test_bad_heads_and_flag_combinations_are_refused(tmp_path):
    with pytest.raises(ValueError, match="trajectory head must be one of"):
        TrajectoryConfig(head="transformer")
    d = json.loads(preset("tiny").to_json())
    d["trajectory"]["head"] = "transformer"
    with pytest.raises(ValueError, match="trajectory head must be one of"):
        NavWMConfig.from_dict(d)
    with pytest.raises(ValueError, match="num_anchors must be 1"):
        TrajectoryConfig(head="regression", num_anchors=4)
    with pytest.raises(ValueError, match="gmm_min_std"):
        TrajectoryConfig(head="gmm", gmm_min_std=0.0)
    with pytest.raises(SystemExit):
        _train(tmp_path / "a", "--head", "transformer")  # argparse: invalid choice
    with pytest.raises(SystemExit, match="uses the regression head"):
        _train(tmp_path / "b", "--baseline", "vint", "--head", "gmm")
    with pytest.raises(SystemExit, match="num_anchors must be 1"):
        _train(tmp_path / "c", "--head", "regression", "--num-anchors", "3")
    # A checkpoint whose config names an unknown head fails to load with the file named.
    path = _tiny("gmm").save_pretrained(tmp_path / "ckpt")
    cfg = json.loads((path / "config.json").read_text())
    cfg["trajectory"]["head"] = "transformer"
    (path / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CheckpointError, match=r"config\.json.*trajectory head must be one of"):
        NavWM.from_pretrained(path)


# --------------------------------------------------------------------------- compatibility
OLD_ANCHOR_KEYS = [
    "trajectory.anchors", "trajectory.control.0.bias", "trajectory.control.0.weight", "trajectory.control.2.bias",
    "trajectory.control.2.weight", "trajectory.intent.0.bias", "trajectory.intent.0.weight", "trajectory.intent.2.bias",
    "trajectory.intent.2.weight", "trajectory.summary.0.bias", "trajectory.summary.0.weight", "trajectory.summary.1.bias",
    "trajectory.summary.1.weight", "trajectory.traj.0.bias", "trajectory.traj.0.weight", "trajectory.traj.2.bias",
    "trajectory.traj.2.weight", "trajectory.traj.4.bias", "trajectory.traj.4.weight",
]
OLD_TRAJECTORY_FIELDS = {"enabled", "head", "num_anchors", "hidden", "lambda_traj", "huber_delta"}


def test_anchor_checkpoints_from_before_the_baseline_heads_still_load(tmp_path):
    torch.manual_seed(0)
    # The anchor head as the first shipped checkpoint was trained (before the anchor embedding).
    old_head = dataclasses.replace(preset("tiny").trajectory, anchor_embedding=False)
    model = NavWM(preset("tiny", trajectory=old_head))
    model.set_anchors(np.arange(8, dtype=np.float32).reshape(4, 2))
    # The anchor head's state-dict keys are exactly those the pre-baseline code wrote.
    assert sorted(k for k in model.state_dict() if k.startswith("trajectory.")) == OLD_ANCHOR_KEYS
    path = model.save_pretrained(tmp_path / "ckpt")
    cfg = json.loads((path / "config.json").read_text())
    cfg["trajectory"] = {k: v for k, v in cfg["trajectory"].items() if k in OLD_TRAJECTORY_FIELDS}  # an old config.json
    (path / "config.json").write_text(json.dumps(cfg))
    back = NavWM.from_pretrained(path)
    assert back.config == model.config  # the new fields took their defaults
    batch = SyntheticLatentSource(model.config, 8, seed=1).batch(np.arange(4), 0)
    model.eval()
    with torch.no_grad():
        p1, p2 = (m.propose(m.encode(batch["context"], batch["obs"], batch["goal"], batch["goal_mask"])) for m in (model, back))
        for key in ("waypoints", "probs", "intent_logits", "targets"):
            torch.testing.assert_close(p1[key], p2[key], rtol=0, atol=0)
        torch.testing.assert_close(model.loss(batch, 1)[0], back.loss(batch, 1)[0], rtol=0, atol=0)
    torch.testing.assert_close(back.trajectory.anchors, torch.arange(8.0).reshape(4, 2), rtol=0, atol=0)


def test_anchor_head_loss_is_eqs_3_to_6():
    """The anchor head's own loss equals L_anchor + lambda_traj * L_traj computed from the outputs."""
    torch.manual_seed(0)
    head = AnchorTrajectoryHead(D, Q, 4, N, 32, anchor_scale=float(N), lambda_traj=0.5)
    head.anchors.copy_(torch.tensor([[4.0, 0.0], [3.0, 2.0], [3.0, -2.0], [1.0, 0.0]]))
    out = head(torch.randn(3, Q, D))
    gt = torch.tensor([[[1.0, 0.0, 0.0]] * N, [[0.8, 0.5, 0.6]] * N, [[0.8, -0.5, -0.6]] * N]).cumsum(1)  # (3, N, 3)
    k_star = torch.cdist(gt[:, -1, :2], head.anchors).argmin(-1)
    ce = torch.nn.functional.cross_entropy(out["intent_logits"], k_star)
    off = torch.nn.functional.huber_loss(out["offsets"][torch.arange(3), k_star], gt[:, -1, :2] - head.anchors[k_star], reduction="none").sum(-1).mean()
    traj = torch.nn.functional.huber_loss(out["raw"][torch.arange(3), k_star], waypoint_features(gt))
    loss, logs, _ = head.loss(out, gt)
    torch.testing.assert_close(loss, ce + off + 0.5 * traj, rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(logs["anchor"], (ce + off).detach(), rtol=1e-6, atol=1e-6)
