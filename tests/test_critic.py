"""The goal-progress critic: training pairs carry the right offset labels and negatives, the network
round-trips through its folder strictly, a short training run learns the offset, resumes exactly,
and the validation split is carved from training scenes only."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
import torch

from navwm.model.critic import CriticConfig, CriticError, GoalDistanceCritic, critic_loss
from navwm.train import critic as T

TINY = CriticConfig(latent_channels=2, latent_size=8, channels=(8, 8), hidden=16, max_offset=12, far_distance=20.0)


def test_pairs_offset_labels_and_negatives():
    lengths = np.array([30, 8, 50, 40])
    scenes = ["a/0", "a/0", "b/0", "c/1"]
    p = T.sample_pairs(lengths, scenes, 4000, np.random.default_rng(0), max_offset=20, reverse_share=0.3, reverse_min=5)
    pos, far = ~p.far, p.far
    assert pos.sum() == 2000 and far.sum() == 2000
    # Same-route pairs: one trajectory, goal ahead by exactly the label, inside the trajectory.
    assert (p.traj_z[pos] == p.traj_g[pos]).all()
    np.testing.assert_array_equal(p.t_g[pos] - p.t_z[pos], p.offset[pos])
    assert (p.t_g[pos] < lengths[p.traj_g[pos]]).all() and (p.t_z[pos] >= 0).all()
    # Every offset 0..20 occurs, with about equal counts (trajectory 1, 8 frames, offers only 0..7).
    counts = np.bincount(p.offset[pos], minlength=21)
    assert counts.min() > 50 and counts.max() < 160
    assert (p.t_g[pos & (p.traj_z == 1)] - p.t_z[pos & (p.traj_z == 1)]).max() <= 7
    # Far pairs: another scene, or the goal at least reverse_min steps behind on the same route.
    other = far & (p.traj_z != p.traj_g)
    behind = far & (p.traj_z == p.traj_g)
    assert other.any() and behind.any()
    assert all(scenes[a] != scenes[b] for a, b in zip(p.traj_z[other], p.traj_g[other]))
    gap = p.t_z[behind] - p.t_g[behind]
    assert gap.min() >= 5 and gap.max() <= 20
    assert abs(behind.sum() / far.sum() - 0.3) < 0.05
    assert (p.offset[far] == -1).all()


def test_imagined_pairs_label_offsets_from_the_imagined_frame():
    lengths = np.array([30, 40])
    bank = T.ImaginedBank(traj=np.array([0, 0, 1, 1]), frame=np.array([5, 6, 20, 21]), latents=np.zeros((4, 2, 8, 8), np.float16))
    p, rows = T.sample_bank_pairs(bank, lengths, ["a/0", "b/0"], 2000, np.random.default_rng(0), max_offset=12, reverse_share=0.5, reverse_min=3)
    np.testing.assert_array_equal(p.traj_z, bank.traj[rows])
    np.testing.assert_array_equal(p.t_z, bank.frame[rows])  # the frame side is the imagined frame's route index
    pos = ~p.far
    assert pos.sum() == 1000 and (p.traj_g[pos] == p.traj_z[pos]).all()
    np.testing.assert_array_equal(p.t_g[pos] - p.t_z[pos], p.offset[pos])
    assert p.offset[pos].max() == 12 and p.offset[pos].min() == 0 and (p.t_g[pos] < lengths[p.traj_g[pos]]).all()
    behind = p.far & (p.traj_g == p.traj_z)
    assert behind.any() and ((p.t_z - p.t_g)[behind] >= 3).all()
    other = p.far & (p.traj_g != p.traj_z)
    assert other.any()


def test_pairs_bad_input():
    with pytest.raises(ValueError, match="scene keys"):
        T.sample_pairs(np.array([10, 10]), ["a"], 8, np.random.default_rng(0), 5)
    with pytest.raises(ValueError, match="no trajectory"):
        T.sample_pairs(np.array([], np.int64), [], 8, np.random.default_rng(0), 5)


def test_critic_round_trip_and_strict_load(tmp_path):
    torch.manual_seed(0)
    c = GoalDistanceCritic(TINY).eval()
    z, g = torch.randn(5, 2, 8, 8), torch.randn(1, 2, 8, 8)
    d = c.distance(z, g)
    assert d.shape == (5,) and (d >= 0).all() and (d <= TINY.far_distance).all()
    c.save_pretrained(tmp_path / "c", metrics={"x": 1})
    c2 = GoalDistanceCritic.from_pretrained(tmp_path / "c")
    torch.testing.assert_close(c2.distance(z, g), d, atol=0, rtol=0)
    assert json.loads((tmp_path / "c" / "metrics.json").read_text()) == {"x": 1}
    with pytest.raises(ValueError, match=r"goal latents must be \(B, 2, 8, 8\)"):
        c(z, torch.randn(1, 2, 16, 16))
    # A config that does not match the weights is refused, naming the file.
    cfg = json.loads((tmp_path / "c" / "config.json").read_text())
    cfg["hidden"] = 32
    (tmp_path / "c" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CriticError, match="does not match"):
        GoalDistanceCritic.from_pretrained(tmp_path / "c")
    cfg["type"] = "navwm"
    (tmp_path / "c" / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(CriticError, match="not a critic config"):
        GoalDistanceCritic.from_pretrained(tmp_path / "c")


def test_loss_ignores_offsets_of_far_pairs():
    out = {"log_dist": torch.tensor([0.0, 5.0]), "far_logit": torch.tensor([0.0, 0.0])}
    l1, logs1 = critic_loss(out, torch.tensor([0, -1]), torch.tensor([False, True]))
    l2, logs2 = critic_loss(out, torch.tensor([0, 99]), torch.tensor([False, True]))
    torch.testing.assert_close(l1, l2)
    assert logs1["dist"] == 0.0 and logs1["far"] == pytest.approx(np.log(2.0), abs=1e-6)


class FakeRoutes(T.LatentRoutes):
    """Synthetic routes whose latents encode the frame index (a ramp), so distance is learnable."""

    def __init__(self, lengths, scenes, seed=0):
        rng = np.random.default_rng(seed)
        self.latents = []
        for i, n in enumerate(lengths):
            t = np.arange(n, dtype=np.float32)[:, None, None, None] / 10.0
            base = rng.standard_normal((1, 2, 8, 8)).astype(np.float32) * 0.3 + i
            self.latents.append((base + t * np.ones((1, 2, 8, 8), np.float32)).astype(np.float16))
        self.scenes, self.ids = list(scenes), [f"x/{i}" for i in range(len(lengths))]
        self.lengths = np.array(lengths)


@pytest.mark.slow
def test_short_training_learns_and_resumes_exactly(tmp_path):
    routes = FakeRoutes([40, 40, 30, 30], ["a/0", "a/0", "b/0", "b/1"])
    cfg = T.CriticTrainConfig(steps=120, batch=64, lr=3e-3, warmup=10, val_every=60, ckpt_every=30, noise=0.0)
    before = T.evaluate_critic(GoalDistanceCritic(TINY), routes, pairs=256, triples=128)
    T.train_critic(routes, None, tmp_path / "full", cfg, TINY)
    full = GoalDistanceCritic.from_pretrained(tmp_path / "full" / "final")
    after = T.evaluate_critic(full, routes, pairs=256, triples=128)
    assert after["mae_steps"] < 0.6 * before["mae_steps"] and after["rank_accuracy"] > 0.7
    # Killed after step 60 (its checkpoint) and resumed: the same weights as one uninterrupted run.
    assert T.train_critic(routes, None, tmp_path / "part", T.CriticTrainConfig(**{**cfg.__dict__, "stop_after": 60}), TINY) is None
    assert torch.load(tmp_path / "part" / "last" / "state.pt", weights_only=True)["step"] == 60
    assert not (tmp_path / "part" / "final").exists()
    T.train_critic(routes, None, tmp_path / "part", cfg, TINY)
    resumed = GoalDistanceCritic.from_pretrained(tmp_path / "part" / "final")
    for (k, a), (_, b) in zip(full.state_dict().items(), resumed.state_dict().items()):
        torch.testing.assert_close(a, b, atol=1e-6, rtol=0, msg=k)


def test_validation_carve_holds_out_whole_training_scenes(tmp_path):
    from navwm.data.validation import carve_validation

    root = tmp_path / "root"
    (root / "data_splits" / "ds" / "train").mkdir(parents=True)
    (root / "data_splits" / "ds" / "test").mkdir(parents=True)
    names = [f"t{i}" for i in range(10)]
    for i, n in enumerate(names):
        (root / "ds" / n).mkdir(parents=True)
        (root / "ds" / n / "traj_data.pkl").write_bytes(b"")
        (root / "ds" / n / "meta.json").write_text(json.dumps({"scene": {"family": "office", "seed": i % 5}}))
    (root / "data_splits" / "ds" / "train" / "traj_names.txt").write_text("\n".join(names[:8]))
    (root / "data_splits" / "ds" / "test" / "traj_names.txt").write_text("\n".join(names[8:]))
    c = carve_validation(root, scenes_per_dataset=2, seed=0)
    assert len(c.val_scenes["ds"]) == 2
    val, train = set(c.val["ds"]), set(c.train["ds"])
    assert val and train and not val & train and val | train == set(names[:8])
    seeds = lambda ns: {int(n[1:]) % 5 for n in ns}  # noqa: E731
    assert not seeds(val) & seeds(train)  # no scene on both sides
    assert c == carve_validation(root, scenes_per_dataset=2, seed=0)  # deterministic
    assert c.describe()["source_split"] == "train"
    with pytest.raises(ValueError, match="scenes_per_dataset"):
        carve_validation(root, scenes_per_dataset=0)


# --------------------------------------------------------------------------- the pose head (issue 14)
POSE = CriticConfig(latent_channels=2, latent_size=8, channels=(8, 8), hidden=16, max_offset=12, far_distance=20.0, pose_head=True,
                    pose_max_offset=6, pose_scale=2.0)  # fmt: skip


class FakePoseRoutes(FakeRoutes):
    """FakeRoutes driving straight along +x at one unit per frame (yaw 0): the goal's relative pose is
    (g - t, 0, 0), and the ramp latents make the offset, hence x, learnable. A mirror leaves them
    unchanged and y = 0, so the mirror augmentation is consistent with them."""

    def __init__(self, lengths, scenes, seed=0):
        super().__init__(lengths, scenes, seed)
        self.poses = [(np.stack([np.arange(n, dtype=np.float64), np.zeros(n)], 1), np.zeros(n)) for n in lengths]

    relative_pose = T.LatentRoutes.relative_pose


def test_pose_head_output_loss_and_old_critics():
    z = torch.randn(5, 2, 8, 8)
    out = GoalDistanceCritic(POSE)(z, z[:1])
    assert out["pose"].shape == (5, 3) and out["log_dist"].shape == (5,)
    assert "pose" not in GoalDistanceCritic(TINY)(z, z[:1])  # a critic without the head keeps its two outputs
    with pytest.raises(CriticError, match="no pose head"):
        GoalDistanceCritic(TINY).goal_pose(z, z)
    assert CriticConfig.from_dict({k: v for k, v in json.loads(TINY.to_json()).items() if not k.startswith("pose")}) == TINY  # older configs load
    with pytest.raises(ValueError, match="pose_max_offset"):
        CriticConfig(pose_max_offset=0)
    from navwm.model.critic import pose_loss

    t = torch.tensor([[4.0, -1.0, 3.1], [2.0, 0.5, -0.2]])
    assert float(pose_loss(t, t, 4.0)) == 0.0
    wrapped = t.clone()
    wrapped[0, 2] = 3.1 - 2 * np.pi  # the same heading
    assert float(pose_loss(wrapped, t, 4.0)) < 1e-10
    assert float(pose_loss(t + torch.tensor([4.0, 0.0, 0.0]), t, 4.0)) == pytest.approx(0.5, abs=1e-6)  # one scale off in x: Huber 0.5 per pair


def test_relative_pose_and_pose_pairs():
    routes = FakePoseRoutes([10, 20], ["a/0", "b/0"])
    routes.poses[1] = (np.array([[0.0, 0.0], [0.0, 2.0]] * 10), np.full(20, np.pi / 2))  # facing +y, stepping 2 units along it
    got = routes.relative_pose(np.array([0, 1]), np.array([2, 0]), np.array([5, 1]))
    torch.testing.assert_close(got, torch.tensor([[3.0, 0.0, 0.0], [2.0, 0.0, 0.0]]), atol=1e-6, rtol=0)
    traj, t, g = T.sample_pose_pairs(np.array([10, 3, 40]), 3000, np.random.default_rng(0), 6)
    off = g - t
    assert off.min() == 1 and off.max() == 6 and (g < np.array([10, 3, 40])[traj]).all()
    assert set(np.unique(off[traj == 1])) <= {1, 2}


@pytest.mark.slow
def test_short_training_learns_the_goal_pose(tmp_path):
    routes = FakePoseRoutes([40, 40, 30, 30], ["a/0", "a/0", "b/0", "b/1"])
    cfg = T.CriticTrainConfig(steps=150, batch=32, lr=3e-3, warmup=10, val_every=75, ckpt_every=75, noise=0.0, pose_batch=64)
    before = T.evaluate_pose(GoalDistanceCritic(POSE), routes, pairs=256)
    T.train_critic(routes, routes, tmp_path / "run", cfg, POSE)
    critic = GoalDistanceCritic.from_pretrained(tmp_path / "run" / "final")
    after = T.evaluate_pose(critic, routes, pairs=256)
    assert after["xy_error"] < 0.5 * before["xy_error"] and after["xy_error"] < 0.5 * after["zero_xy_error"]
    assert after["r2_x"] > 0.7
    metrics = json.loads((tmp_path / "run" / "final" / "metrics.json").read_text())
    assert metrics["chosen_by"] == "validation pose xy_error" and "pose" in metrics["validation"]


def test_fine_tuning_starts_from_the_given_critic_and_refuses_another_config(tmp_path):
    """train_critic(init=...): the run starts from that critic's weights (at a learning rate of ~0 it
    ends there), and a critic of another config is refused by name."""
    import dataclasses

    routes = FakePoseRoutes([20, 20], ["a/0", "b/0"])
    torch.manual_seed(5)
    start = GoalDistanceCritic(POSE)
    start.save_pretrained(tmp_path / "start")
    cfg = T.CriticTrainConfig(steps=3, batch=8, lr=1e-12, warmup=1, val_every=100, ckpt_every=100, pose_batch=8, seed=3)
    T.train_critic(routes, None, tmp_path / "run", cfg, POSE, init=tmp_path / "start")
    got = GoalDistanceCritic.from_pretrained(tmp_path / "run" / "final").state_dict()
    for k, v in start.state_dict().items():
        torch.testing.assert_close(got[k], v, atol=1e-6, rtol=0)
    other = dataclasses.replace(POSE, hidden=8)
    GoalDistanceCritic(other).save_pretrained(tmp_path / "other")
    with pytest.raises(ValueError, match="--init .*other.*another config"):
        T.train_critic(routes, None, tmp_path / "run2", cfg, POSE, init=tmp_path / "other")
    with pytest.raises(ValueError, match="--init .*missing: not a critic folder"):
        T.load_init(tmp_path / "missing", POSE)


def test_correlation_branch_matches_shifted_content_and_round_trips(tmp_path):
    cfg = CriticConfig(latent_channels=2, latent_size=8, channels=(8, 8), hidden=16, max_offset=12, far_distance=20.0, pose_head=True,
                       correlation=6)  # fmt: skip
    torch.manual_seed(0)
    c = GoalDistanceCritic(cfg).eval()
    z = torch.randn(3, 2, 8, 8)
    out = c(z, z[:1])
    assert out["pose"].shape == (3, 3) and torch.isfinite(out["pose"]).all()
    # The volume: goal cell k against frame cell (i, j). A goal equal to the frame peaks on the diagonal.
    m = torch.nn.functional.normalize(c.match(torch.cat([z[:1], z[:1]])), dim=1)
    vol = torch.einsum("bfij,bfk->bkij", m[:1], m[1:].flatten(2))[0]  # (16, 4, 4)
    assert vol.shape == (16, 4, 4)
    assert torch.equal(vol.flatten(1).argmax(1), torch.arange(16))  # each goal cell matches itself best
    c.save_pretrained(tmp_path / "c")
    back = GoalDistanceCritic.from_pretrained(tmp_path / "c")
    torch.testing.assert_close(back(z, z[:1])["pose"], out["pose"])
    assert json.loads((tmp_path / "c" / "config.json").read_text())["correlation"] == 6
    assert CriticConfig.from_dict({k: v for k, v in json.loads(POSE.to_json()).items() if k != "correlation"}).correlation == 0  # older folders
    with pytest.raises(ValueError, match="correlation"):
        CriticConfig(latent_size=8, channels=(8, 8), correlation=-1)
    with pytest.raises(ValueError, match="correlation"):
        CriticConfig(latent_size=8, channels=(8,), correlation=4)


def test_match_scales_add_the_shrunk_goal_cells_and_round_trip(tmp_path):
    cfg = CriticConfig(latent_channels=2, latent_size=8, channels=(8, 8), hidden=16, max_offset=12, far_distance=20.0, pose_head=True,
                       correlation=6, match_scales=2)  # fmt: skip
    torch.manual_seed(0)
    c = GoalDistanceCritic(cfg).eval()
    assert c.match_read[0].in_channels == 16 + 4  # the 4 x 4 grid of goal cells and the 2 x 2 grid of the goal shrunk 2x
    z = torch.randn(3, 2, 8, 8)
    out = c(z, z[:1])
    assert out["pose"].shape == (3, 3) and torch.isfinite(out["pose"]).all()
    c.save_pretrained(tmp_path / "c")
    back = GoalDistanceCritic.from_pretrained(tmp_path / "c")
    torch.testing.assert_close(back(z, z[:1])["pose"], out["pose"])
    # The shrunk goal's channels are read: silencing them in the reader's first conv changes the pose.
    with torch.no_grad():
        c.match_read[0].weight[:, 16:] = 0.0
    assert not torch.allclose(c(z, z[:1])["pose"], out["pose"])
    assert CriticConfig.from_dict({k: v for k, v in json.loads(POSE.to_json()).items() if k != "match_scales"}).match_scales == 1  # older folders
    with pytest.raises(ValueError, match="match_scales"):
        CriticConfig(latent_size=8, channels=(8, 8), correlation=0, match_scales=2)  # no matching branch
    with pytest.raises(ValueError, match="match_scales"):
        CriticConfig(latent_size=8, channels=(8, 8), correlation=4, match_scales=3)  # 8 / 2^4: no grid left
    with pytest.raises(ValueError, match="match_scales"):
        CriticConfig(latent_size=8, channels=(8, 8), correlation=4, match_scales=0)


def test_critic_ensemble_averages_its_members_and_round_trips(tmp_path):
    from navwm.model.critic import CriticEnsemble

    cfg = CriticConfig(latent_channels=2, latent_size=8, channels=(8, 8), hidden=16, max_offset=12, far_distance=20.0, pose_head=True)
    torch.manual_seed(0)
    a, b = GoalDistanceCritic(cfg).eval(), GoalDistanceCritic(cfg).eval()
    with torch.no_grad():  # member poses (1, 2, yaw 3) and (3, 0, yaw -3): the yaws straddle +-pi
        for m, bias in ((a, [1.0, 0.0, 1.0 / 4, 2.0 / 4, 3.0]), (b, [3.0, 2.0, 3.0 / 4, 0.0, -3.0])):
            m.mlp[-1].weight.zero_()
            m.mlp[-1].bias.copy_(torch.tensor(bias))
    ens = CriticEnsemble([a, b]).eval()
    z = torch.randn(3, 2, 8, 8)
    out = ens(z, z[:1])
    torch.testing.assert_close(out["log_dist"], torch.full((3,), 2.0))
    torch.testing.assert_close(out["far_logit"], torch.full((3,), 1.0))
    torch.testing.assert_close(out["pose"][:, :2], torch.tensor([[2.0, 1.0]] * 3))
    assert torch.allclose(out["pose"][:, 2].abs(), torch.full((3,), math.pi), atol=1e-5)  # the circular mean, not 0
    ens.save_pretrained(tmp_path / "ens")
    back = GoalDistanceCritic.from_pretrained(tmp_path / "ens")  # either kind loads through the critic's loader
    assert isinstance(back, CriticEnsemble) and len(back.members) == 2
    torch.testing.assert_close(back(z, z[:1])["pose"], out["pose"])
    torch.testing.assert_close(back.route_distance(z, z[:1]), torch.full((3,), math.expm1(2.0)))
    other = GoalDistanceCritic(CriticConfig(latent_channels=2, latent_size=8, channels=(8, 8), hidden=16, max_offset=24, far_distance=40.0))
    with pytest.raises(CriticError, match="member 1"):
        CriticEnsemble([a, other])
    with pytest.raises(CriticError, match="at least 2"):
        CriticEnsemble([a])
    (tmp_path / "ens" / "ensemble.json").write_text('{"type": "navwm-critic-ensemble", "version": 1, "members": ["../x"]}')
    with pytest.raises(CriticError, match="members"):
        GoalDistanceCritic.from_pretrained(tmp_path / "ens")
    (tmp_path / "ens" / "ensemble.json").write_text("{")
    with pytest.raises(CriticError, match="ensemble.json"):
        GoalDistanceCritic.from_pretrained(tmp_path / "ens")


def test_pose_loss_bearing_term_weighs_the_direction_at_every_range():
    from navwm.model.critic import pose_loss

    target = torch.tensor([[8.0, 0.0, 0.0], [2.0, 0.0, 0.0], [0.5, 0.0, 0.0]])
    c, s = math.cos(math.radians(30)), math.sin(math.radians(30))
    longer = target.clone()
    longer[:, :2] *= 1.5  # the right direction, the wrong range: no bearing cost
    turned = target.clone()
    turned[:, 0], turned[:, 1] = target[:, 0] * c, target[:, 0] * s  # 30 degrees aside, the right range
    for pred in (longer, turned):
        assert pose_loss(pred, target, 4.0, 0.0) <= pose_loss(pred, target, 4.0, 2.0)
    torch.testing.assert_close(pose_loss(longer, target, 4.0, 2.0), pose_loss(longer, target, 4.0, 0.0))
    extra = pose_loss(turned, target, 4.0, 2.0) - pose_loss(turned, target, 4.0, 0.0)
    ang = math.radians(30)
    torch.testing.assert_close(extra, torch.tensor(2.0 * (ang - 0.05) * 2 / 3))  # Huber(beta 0.1) on 2 of 3 rows: the 0.5-unit goal is skipped
    # the position term alone charges the near goal's 30 degrees a quarter of the far goal's: the bearing term both alike
    per_row = [float(pose_loss(turned[i:i + 1], target[i:i + 1], 4.0, 0.0)) for i in range(2)]
    assert per_row[1] < 0.3 * per_row[0]
    with pytest.raises(ValueError, match="bearing_weight"):
        T.CriticTrainConfig(bearing_weight=-1.0)


def test_cli_refuses_a_malformed_channels_list(tmp_path, capsys):
    with pytest.raises(SystemExit):
        T.main(["--data", str(tmp_path), "--cache", str(tmp_path), "--out", str(tmp_path / "run"), "--channels", "64,wide"])
    assert "--channels must be comma-separated integers" in capsys.readouterr().err
