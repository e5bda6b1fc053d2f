"""The whole evaluation suite (navwm-eval) on tiny checkpoints and a tiny generated benchmark:
it finishes, writes the tables, plots and prediction files, and rescoring reproduces the tables
from the files alone. Also: the episode list is deterministic and checked against the data."""

from __future__ import annotations

import dataclasses
import importlib.util
import json
from pathlib import Path

import numpy as np
import pytest
import torch

from navwm.data import generate as gen
from navwm.data.spec import parse_spec
from navwm.eval import episodes as E
from navwm.eval import report
from navwm.eval.offline import load_predictions, nav_metrics, score_offline
from navwm.eval.planner import DEFAULT_SCORER
from navwm.model.config import preset
from navwm.model.navwm import NavWM

SPEC = {
    "version": 1,
    "global_seed": 7,
    "image": {"width": 32, "height": 32, "hfov_deg": 90.0},
    "driver": {"max_steps": 40},
    "families": {
        "warehouse": {"role": "seen", "train_seeds": [0], "test_seeds": [5], "routes_per_scene": 1},
        "forest": {"role": "unseen", "train_seeds": [], "test_seeds": [3], "routes_per_scene": 1},
    },
}
ROOT = Path(__file__).resolve().parents[1]
ANCHORS = np.array([[2.0, 0.0], [1.5, 1.0], [1.5, -1.0], [1.0, 0.0]], np.float32)


@pytest.fixture(scope="module")
def bench(tmp_path_factory):
    base = tmp_path_factory.mktemp("evalsuite")
    data = base / "data"
    gen.generate(parse_spec(SPEC), data, progress=False)
    spec = E.EpisodeSpec(min_len=8, max_len=16, context=2)
    eps = E.make_episodes(data, spec)
    E.save_episodes(base / "episodes.json", eps, spec, source=str(data))
    cfg = preset("tiny")
    ck = {}
    for name, over in {"navwm": {}, "no_wm": {"world_model": dataclasses.replace(cfg.world_model, enabled=False)}}.items():
        torch.manual_seed(0)
        m = NavWM(preset("tiny", **over))
        m.set_anchors(ANCHORS)
        ck[name] = m.save_pretrained(base / "ckpt" / name)
    return base, data, eps, ck


def test_episode_list_is_deterministic_and_checked(bench, tmp_path):
    base, data, eps, _ = bench
    assert {e.group for e in eps} == {"seen", "unseen"}
    assert all(8 <= e.length <= 16 and e.start >= 2 for e in eps)
    assert E.make_episodes(data, E.EpisodeSpec(min_len=8, max_len=16, context=2)) == eps  # same data, same list
    assert E.load_episodes(base / "episodes.json") == eps
    assert [e.group for e in E.load_episodes(base / "episodes.json", groups=("unseen",))] == ["unseen"] * sum(e.group == "unseen" for e in eps)
    from navwm.data.gnm import GNMRoot

    ep = eps[0]
    tr = GNMRoot(data).load_trajectory(ep.dataset, ep.traj)
    E.check_episode(ep, tr)
    moved = dataclasses.replace(ep, start_pose=(ep.start_pose[0] + 0.1, *ep.start_pose[1:]))
    with pytest.raises(E.EpisodeError, match="data changed"):
        E.check_episode(moved, tr)
    (tmp_path / "bad.json").write_text(json.dumps({"version": 99, "episodes": []}))
    with pytest.raises(E.EpisodeError, match="bad.json"):
        E.load_episodes(tmp_path / "bad.json")


def test_whole_suite_writes_the_report(bench):
    base, data, _, ck = bench
    out = base / "report"
    argv = ["--ckpt", f"navwm={ck['navwm']}", "--ckpt", f"no_wm={ck['no_wm']}", "--data", str(data),
            "--episodes", str(base / "episodes.json"), "--out", str(out), "--max-samples", "3", "--max-episodes", "1",
            "--modes", "imagined,closed_loop", "--policies", "sample,foresight,cem", "--replay", "--expert", "--budget-factor", "1.0",
            "--compare-scorers", "latent,ssim", "--k-values", "1", "--cem-samples", "5", "--cem-iterations", "1", "--threads", "1",
            "--planner-wm", "navwm"]  # fmt: skip
    assert report.main(argv) == 0
    md = (out / "report.md").read_text()
    for title in ("Table 1: offline evaluation (seen", "Table 1: offline evaluation (unseen", "Table 2: image-goal rollouts, imagined", "Table 2: image-goal rollouts, closed loop",
                  "Table 3: module ablations", "Table 4: proposal heads", "Fig. 5", "Foresight scorers", "Planning cost"):  # fmt: skip
        assert title in md, title
    assert "| navwm (sampled) |" in md and "| no_wm (sampled) |" in md and "copy current frame" in md
    # The targets come first, each with this folder's figure; here: offline and closed loop (no foresight_prior.json).
    targets = md.split("## Against the targets of issues 13 and 14")[1].split("## ")[0]
    assert md.index("Against the targets") < md.index("Table 1") and "| 14 offline | the pick leaves" in targets
    assert "| 14 closed loop | NavWM + foresight" in targets and "13 foresight" not in targets
    assert "n/a" in md  # LPIPS / DreamSim without weights
    # SR vs K: K=1 from its sweep rollouts, K=4 (every candidate) from the main foresight rollouts.
    fig5 = md.split("## Fig. 5")[1].split("## ")[0]
    sr = {line.split("|")[1].strip(): line.split("|")[2].strip() for line in fig5.splitlines() if line.startswith("| ") and line[2].isdigit()}
    assert sr["1"] != "–" and sr["4"] != "–" and sr["2"] == "–", sr
    closed = md.split("Table 2: image-goal rollouts, closed loop")[1].split("## ")[0]
    assert "| contact steps % |" in closed.splitlines()[2]  # the header of the closed-loop table
    for row in (line for line in closed.splitlines() if line.startswith("| navwm + ")):
        assert 0 <= float(row.split("|")[-3]) <= 100, row  # a share of the executed steps
        sr, lo, hi = (float(x) for x in row.split("|")[2].replace("[", " ").replace("]", " ").replace(",", " ").split())
        assert 0 <= lo <= sr <= hi <= 1, row  # SR with its Wilson interval
    # The ceiling: the privileged expert on the same episodes reaches the goal and touches nothing.
    ceiling = next(line for line in closed.splitlines() if line.startswith("| privileged expert"))
    assert ceiling.split("|")[2].strip().startswith("1.00 [") and ceiling.split("|")[-3].strip() == "0"
    assert "slid along it" in closed
    # Successes split by whether the goal stood in the start view: every episode counted once.
    import re

    for row in (line for line in closed.splitlines() if line.startswith("| navwm + ")):
        for cell in row.split("|")[-6:-4]:
            won_in, n_in, won_out, n_out = map(int, re.fullmatch(r"\s*(\d+)/(\d+) · (\d+)/(\d+)\s*", cell).groups())
            assert n_in + n_out == 1 and won_in <= n_in and won_out <= n_out, row
    loop = json.loads(next((out / "rollouts").glob("navwm__*__closed_loop__*.json")).read_text())
    assert all(e["goal_at_start"] in E.GOAL_VISIBILITY for e in loop["episodes"])
    # The header states the protocol the rollout files record, not the last call's defaults.
    head = md.split("## ")[0]
    assert "executed waypoints per decision: 1;" in head and "episodes per group: 1 seen, 1 unseen" in head
    assert "step budget: 1.0 x" in head and "contact model: slide" in head
    assert "no_wm + foresight" not in md and "no_wm + cem" not in md  # no rollout imagines with a lent world model
    # ... but offline, the lent world model scores no_wm's candidates (Table 4 under one scorer).
    assert f"| no_wm + WM planner ({DEFAULT_SCORER}, world model of navwm) |" in md
    m_no, a_no = load_predictions(out / "predictions" / "no_wm.npz")
    assert m_no["planned"] and not m_no["has_world_model"] and m_no["planner_world_model"] == "navwm"
    assert a_no[f"scores_{DEFAULT_SCORER}"].shape == (3, 4) and np.isfinite(a_no[f"scores_{DEFAULT_SCORER}"]).all()
    assert len(set(a_no[f"scores_{DEFAULT_SCORER}"][0].round(6))) > 1  # the candidates were imagined apart, not scored alike
    m_un, _ = load_predictions(out / "predictions" / "navwm__unseen.npz")
    assert m_un["group"] == "unseen" and m_un["datasets"] == ["navwm_forest"]
    for p in ("foresight.png", "trajectories.png", "k_sweep.png"):
        assert (out / "plots" / p).stat().st_size > 1000
    # The replay oracle reaches every goal without error.
    rep = json.loads((out / "rollouts" / "replay.json").read_text())
    assert all(e["success"] and e["ate"] < 1e-9 for e in rep["episodes"])
    cost = json.loads((out / "planning_cost.json").read_text())["costs"]["navwm"]
    steps = preset("tiny").world_model.sample_steps
    assert cost["foresight"]["cdit_frames"] == steps * 4 * 2 and cost["cem"]["cdit_frames"] == steps * 5

    # Scoring reads the files back: rescoring without models gives the same tables.
    meta, arrays = load_predictions(out / "predictions" / "navwm.npz")
    assert meta["has_world_model"] and arrays["waypoints"].shape == (3, 4, 2, 3) and arrays["foresight"].shape == (3, 2, 32, 32, 3)
    s = score_offline(out / "predictions" / "navwm.npz")
    assert set(s["k_sweep"]) == {1, 2, 3, 4} and len(s["foresight"]["psnr_per_step"]) == 2
    before = md
    (out / "report.md").unlink()
    assert report.main(["--out", str(out), "--rescore"]) == 0
    assert (out / "report.md").read_text() == before

    # bench/planner_weight.py rescoring the saved predictions: w = 1 is the planner's own pick,
    # a huge w the most probable candidate's.
    spec = importlib.util.spec_from_file_location("planner_weight", ROOT / "bench" / "planner_weight.py")
    pw = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(pw)
    assert DEFAULT_SCORER == "latent_intent"
    one, huge, intent = pw.sweep(out / "predictions" / "navwm.npz", [1.0, 1e9])
    assert np.isclose(one["ate"], s["chosen"]["latent_intent"]["ate"]) and np.isclose(one["rpe"], s["chosen"]["latent_intent"]["rpe"])
    assert np.isclose(huge["ate"], s["chosen"]["intent"]["ate"]) and huge["differs"] == 0.0
    assert np.isclose(intent["ate"], s["chosen"]["intent"]["ate"]) and np.isinf(intent["w"])
    # Crafted scores: candidate 0 is by far the most probable, candidate 3 has a slightly better
    # latent term. w = 0 must pick 3 everywhere, w = 1 candidate 0 (its log-prior lead outweighs 0.1).
    with np.load(out / "predictions" / "navwm.npz", allow_pickle=False) as z:
        a = {k: z[k] for k in z.files}
    n, k = a["probs"].shape
    probs = np.full((n, k), 0.1 / (k - 1))
    probs[:, 0] = 0.9
    latent = np.zeros((n, k))
    latent[:, 3] = 0.1
    a["probs"], a["scores_latent_intent"] = probs.astype(np.float32), latent + np.log(probs)
    np.savez(base / "crafted.npz", **a)
    zero, one, _ = pw.sweep(base / "crafted.npz", [0.0, 1.0])
    wp, gt, sp = a["waypoints"], a["gt"], a["spacing"]
    assert zero["differs"] == 1.0 and one["differs"] == 0.0 and zero["outside_top2"] == 1.0
    assert np.isclose(zero["ate"], nav_metrics(wp[:, 3], gt, sp)["ate"]) and np.isclose(one["ate"], nav_metrics(wp[:, 0], gt, sp)["ate"])


def test_single_trajectory_heads_get_no_planner_row():
    """A ViNT-like head regresses one trajectory: a 'planned' row would only repeat the sampled one."""
    meta = {"has_world_model": False, "planned": True, "planner_scorer": DEFAULT_SCORER, "planner_world_model": "navwm"}
    assert report._planned({"meta": meta | {"num_candidates": 8}})
    assert not report._planned({"meta": meta | {"num_candidates": 1}})
    assert not report._planned({"meta": meta | {"planned": False, "num_candidates": 8}})


def test_topological_mode_runs_in_the_suite_and_is_reported(bench, tmp_path):
    """navwm-eval --topological: the closed loop with the subgoal graph needs the checkpoint's critic;
    its rows stand in Table 2 beside the single-goal ones, and a checkpoint without a critic is skipped."""
    import shutil

    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    base, data, _, ck = bench
    folder = tmp_path / "navwm_critic"
    shutil.copytree(ck["navwm"], folder)
    cfg = NavWM.from_pretrained(folder).config
    torch.manual_seed(0)
    GoalDistanceCritic(CriticConfig(latent_channels=cfg.vae.latent_channels, latent_size=cfg.latent_size, channels=(8, 8))).save_pretrained(folder / "critic")
    out = tmp_path / "report"
    argv = ["--ckpt", f"navwm={folder}", "--ckpt", f"plain={ck['navwm']}", "--data", str(data), "--episodes", str(base / "episodes.json"),
            "--out", str(out), "--offline-groups", "", "--max-episodes", "1", "--modes", "closed_loop", "--policies", "intent",
            "--topological", "--budget-factor", "1.0", "--threads", "1"]  # fmt: skip
    assert report.main(argv) == 0
    files = sorted(p.name for p in (out / "rollouts").glob("*topological*"))
    assert files == ["navwm__topological__closed_loop__intent.json"], files  # "plain" has no critic/
    run = json.loads((out / "rollouts" / files[0]).read_text())
    assert run["kind"] == "topological" and all(e["goal_mode"] == "topological" and e["graph_nodes"] >= 2 for e in run["episodes"])
    closed = (out / "report.md").read_text().split("Table 2: image-goal rollouts, closed loop")[1].split("## ")[0]
    assert "| navwm + intent, topological graph (critic picks the subgoal) |" in closed
    assert "| navwm + intent |" in closed and "| plain + intent |" in closed


def test_memory_switch_is_recorded_in_the_run_files_and_the_report(bench, tmp_path):
    """navwm-eval --memory PARTS: the foresight closed loop runs with the episode memory
    (navwm.eval.memory); the run file's tag, every episode and Table 2's row name it, and the
    recorded arguments keep its settings. A bad part is refused while parsing, naming it."""
    base, data, _, ck = bench
    out = tmp_path / "report"
    argv = ["--ckpt", f"navwm={ck['navwm']}", "--data", str(data), "--episodes", str(base / "episodes.json"), "--out", str(out),
            "--offline-groups", "", "--max-episodes", "1", "--modes", "closed_loop", "--policies", "foresight", "--scorer", "latent",
            "--memory", "bumps,escape", "--budget-factor", "1.0", "--threads", "1"]  # fmt: skip
    assert report.main(argv) == 0
    files = sorted(p.name for p in (out / "rollouts").glob("*.json"))
    assert files == ["navwm__main__closed_loop__foresight__latent__mem-bumps+escape.json"], files
    run = json.loads((out / "rollouts" / files[0]).read_text())
    assert all(e["memory"] == "bumps+escape" and e["escapes"] >= 0 for e in run["episodes"])
    args = json.loads((out / "checkpoints.json").read_text())["args"]
    assert args["memory"]["bumps"] is True and args["memory"]["goal"] is False
    closed = (out / "report.md").read_text().split("Table 2: image-goal rollouts, closed loop")[1].split("## ")[0]
    assert "| navwm + foresight (latent), memory: bumps+escape |" in closed
    with pytest.raises(SystemExit):
        report.main([*argv[:-4], "--memory", "goal,wings"])


def test_describe_counts_where_the_goals_stand(bench, capsys, tmp_path):
    """`navwm-episodes --describe` classifies every episode's goal from its scene, and writes nothing."""
    base, data, eps, _ = bench
    rows = E.describe_goals(eps, data)
    assert [r["id"] for r in rows] == [e.id for e in eps] and all(r["goal"] in E.GOAL_VISIBILITY for r in rows)
    assert E.main(["--describe", str(base / "episodes.json"), "--data", str(data), "--out", str(tmp_path / "x.json")]) == 0
    text = capsys.readouterr().out
    for g in ("seen", "unseen"):
        line = next(x for x in text.splitlines() if x.startswith(f"{g} (all)"))
        assert f"{sum(e.group == g for e in eps):4d} episodes" in line, line
    assert not (tmp_path / "x.json").exists()
    assert E.main(["--describe", str(tmp_path / "missing.json"), "--data", str(data)]) == 2
    assert "missing.json" in capsys.readouterr().err


def test_split_runs_fill_one_folder_and_the_k_sweep_runs_alone(bench, tmp_path):
    """scripts/eval-report runs NavWM's suite in resumable pieces: the offline pass, one closed-loop
    policy, and the K sweep alone (`--modes ""`), which still rolls out in the simulator. They merge
    into one folder: every piece's rollouts and checkpoints stay, and the report has them all."""
    base, data, _, ck = bench
    out = tmp_path / "report"
    common = ["--ckpt", f"navwm={ck['navwm']}", "--data", str(data), "--episodes", str(base / "episodes.json"), "--out", str(out),
              "--max-episodes", "1", "--budget-factor", "1.0", "--threads", "1", "--scorer", "latent"]  # fmt: skip
    assert report.main([*common, "--offline-groups", "seen", "--max-samples", "2", "--modes", "", "--policies", ""]) == 0
    assert report.main([*common, "--offline-groups", "", "--modes", "closed_loop", "--policies", "intent"]) == 0
    assert report.main([*common, "--offline-groups", "", "--modes", "", "--policies", "", "--k-values", "1,2"]) == 0
    files = sorted(p.name for p in (out / "rollouts").glob("*.json"))
    assert files == ["navwm__ksweep__closed_loop__foresight__latent__k1.json", "navwm__ksweep__closed_loop__foresight__latent__k2.json",
                     "navwm__main__closed_loop__intent.json"], files  # fmt: skip
    sweep = json.loads((out / "rollouts" / files[0]).read_text())
    assert sweep["episodes"] and all(e["steps"] > 0 for e in sweep["episodes"])
    text = (out / "report.md").read_text()
    assert "Fig. 5" in text and "| navwm + intent |" in text and "Table 1" in text


def _merge_many(args):
    path, key = args
    for i in range(25):
        report._merge_json(path, lambda old, i=i: {"checkpoints": (old or {}).get("checkpoints", {}) | {f"{key}{i}": i}})


def test_concurrent_merges_lose_no_entry(tmp_path):
    """Two lanes of navwm-eval merge into one checkpoints.json: under the lock, four processes each
    adding 25 entries at once leave all 100, and no temporary file behind."""
    import multiprocessing as mp

    path = tmp_path / "checkpoints.json"
    with mp.get_context("spawn").Pool(4) as pool:
        pool.map(_merge_many, [(path, k) for k in "abcd"])
    got = json.loads(path.read_text())["checkpoints"]
    assert len(got) == 100 and got["c24"] == 24
    assert not list(tmp_path.glob("*.tmp"))


def _ep(group, success, collisions=0, steps=10, view="in_view"):
    return {"group": group, "success": success, "ate": 1.0, "rpe": 1.0, "collisions": collisions, "steps": steps,
            "mean_decision_ms": 1.0, "goal_at_start": view, "id": f"{group}{success}{collisions}"}  # fmt: skip


def test_targets_section_says_met_and_missed_with_the_figures():
    """The report's first table: each target of issues 13 and 14 with this folder's figure. Crafted
    inputs where the answer is known: the planner beats intent seen but not unseen, leaves the top-1
    on 25 % / 5 %, the K sweep falls everywhere seen and not unseen; SR 0.75 seen (met) and 0.25
    unseen (missed), 0.25 / 0.0 above the baseline; the foresight rows from a prior JSON."""
    info = {"navwm": {"ap": True, "wm": True, "wr": True, "k": 3, "sample_steps": 1},
            "abl": {"ap": True, "wm": True, "wr": False, "k": 3, "sample_steps": 4},
            "vint": {"ap": True, "wm": False, "wr": False, "k": 1, "sample_steps": None}}  # fmt: skip

    def off(planner, intent, leaves, sweep):
        return {"meta": {"planner_scorer": "foresight", "num_candidates": 3}, "planner": {"ate": planner}, "chosen": {"intent": {"ate": intent}},
                "leaves_top1": {"foresight": leaves}, "k_sweep": {k: {"ate": a} for k, a in zip((1, 2, 3), sweep)}}  # fmt: skip

    vint = {"meta": {"num_candidates": 1}, "sampled": {"ate": 0.70}}
    off_g = {"seen": {"navwm": off(0.60, 0.70, 0.25, (0.70, 0.65, 0.60)), "vint": vint},
             "unseen": {"navwm": off(0.80, 0.70, 0.05, (0.70, 0.70, 0.80)), "vint": vint}}  # fmt: skip
    fs = [_ep("seen", True), _ep("seen", True), _ep("seen", True), _ep("seen", False, collisions=5),
          _ep("unseen", True), _ep("unseen", False), _ep("unseen", False), _ep("unseen", False)]  # fmt: skip
    base = [_ep("seen", True), _ep("seen", False), _ep("unseen", True), _ep("unseen", False), _ep("unseen", False), _ep("unseen", False)]
    runs = [{"checkpoint": "navwm", "kind": "main", "mode": "closed_loop", "policy": "foresight", "scorer": "foresight", "episodes": fs},
            {"checkpoint": "vint", "kind": "main", "mode": "closed_loop", "policy": "sample", "scorer": "intent", "episodes": base}]  # fmt: skip
    rows = {"copy": {"psnr": [19.0, 17.0], "ssim": [0.4, 0.3], "sharpness": [1.0, 1.0]},
            "navwm@1": {"psnr": [24.0, 20.5], "ssim": [0.7, 0.55], "sharpness": [0.6, 0.55]},
            "abl@4": {"psnr": [20.0, 19.0], "ssim": [0.5, 0.4], "sharpness": [0.1, 0.1]}}  # fmt: skip
    prior = {"seen": {"rows": rows}, "unseen": {"rows": rows}}
    md = "\n".join(report.targets_section(info, off_g, runs, prior))
    line = {r.split(" | ")[1]: r for r in md.splitlines() if r.startswith("| 1")}

    def cells(prefix):
        (key,) = [k for k in line if k.startswith(prefix)]
        return line[key].strip("| ").split(" | ")[2:]

    assert cells("NavWM + planner (foresight) ATE below the most") == ["0.600 vs 0.700: met", "0.800 vs 0.700: **missed**"]
    assert cells("NavWM + planner ATE below ViNT") == ["0.600 vs 0.700: met", "0.800 vs 0.700: **missed**"]
    assert cells("the pick leaves") == ["25 %: met", "5 %: **missed**"]
    assert cells("ATE falls")[0].endswith("falls at 2 of 2 steps: met") and cells("ATE falls")[1].endswith("**missed**")
    sr = cells("NavWM + foresight (foresight): SR >= 0.6")
    assert sr[0].startswith("0.75 [") and sr[0].endswith("met") and sr[1].startswith("0.25 [") and sr[1].endswith("**missed**")
    assert cells("NavWM + foresight (foresight): SR above") == ["+0.25 over vint + sample (0.50): met", "+0.00 over vint + sample (0.25): **missed**"]
    assert cells("NavWM + foresight (foresight): contact")[0] == "12.5 %: **missed**"
    assert cells("navwm@1: PSNR") == ["20.50 vs copy 17.00 (+3.50 dB): met", "20.50 vs copy 17.00 (+3.50 dB): met"]
    assert cells("navwm@1: SSIM") == ["0.550: met", "0.550"]
    assert cells("navwm@1: sharpness") == ["0.55: **missed**"] * 2
    assert cells("world reasoning")[0] == "+1.50 dB (20.50 vs 19.00, abl@4): met"
    # Nothing measured for a target: it is left out, and so is the whole section without a planner.
    no_prior = "\n".join(report.targets_section(info, off_g, [], None))
    assert "14 offline" in no_prior and "13 foresight" not in no_prior and "14 closed loop" not in no_prior
    assert report.targets_section({"vint": info["vint"]}, {"seen": {"vint": vint}, "unseen": {}}, [], None) == []
    # scripts/eval-report measures the ablation first: NavWM (with world reasoning) is still the planner.
    abl_first = {"abl": info["abl"], "vint": info["vint"], "navwm": info["navwm"]}
    off_abl = {g: dict(v, abl=off(0.90, 0.90, 0.0, (0.9, 0.9, 0.9))) for g, v in off_g.items()}
    md = "\n".join(report.targets_section(abl_first, off_abl, runs, prior))
    assert "planner: `navwm`" in md and "0.600 vs 0.700: met" in md and "0.900 vs 0.900" not in md


def test_lent_world_model_scores_foresight_with_its_critics_goal_estimate(bench, tmp_path):
    """Table 4 under issue 14's foresight score: a checkpoint without a world model or a goal estimate of
    its own (no_wm) gets its candidates imagined and scored by NavWM's, whose critic (with its pose head)
    also says where the goal is for the foresight score's goal term."""
    import shutil

    from navwm.eval.scorers import WEIGHTS_NAME, ForesightWeights
    from navwm.model.critic import CriticConfig, GoalDistanceCritic

    base, data, _, ck = bench
    folder = tmp_path / "navwm_planner"
    shutil.copytree(ck["navwm"], folder)
    cfg = NavWM.from_pretrained(folder).config
    torch.manual_seed(0)
    GoalDistanceCritic(CriticConfig(latent_channels=cfg.vae.latent_channels, latent_size=cfg.latent_size, channels=(8, 8),
                                    pose_head=True)).save_pretrained(folder / "critic")  # fmt: skip
    ForesightWeights(progress=0.2, safety=0.0, intent=1.0, goal=2.0, chosen_on={"split": "fixture"}).save(folder / WEIGHTS_NAME)
    out = tmp_path / "report"
    argv = ["--ckpt", f"no_wm={ck['no_wm']}", "--planner-wm", f"navwm={folder}", "--data", str(data), "--out", str(out),
            "--episodes", str(base / "episodes.json"), "--max-episodes", "1", "--offline-groups", "seen", "--max-samples", "2", "--modes", "", "--policies", "", "--scorer", "foresight", "--threads", "1"]  # fmt: skip
    assert report.main(argv) == 0
    meta, a = load_predictions(out / "predictions" / "no_wm.npz")
    assert meta["planner_scorer"] == "foresight" and meta["planner_world_model"] == "navwm" and meta["foresight_weights"]["goal"] == 2.0
    assert {"scores_foresight", "scores_goal"} <= set(a) and np.isfinite(a["scores_foresight"]).all()


def test_protocol_names_the_repositorys_episode_list_by_its_relative_path(tmp_path):
    """The report's header names the episode list the rollouts recorded: the shipped one by its path in the
    repository (not this machine's absolute path), any other as it was given."""
    inside = str(report._REPO / "navwm" / "eval" / "episodes.json")
    run = {"kind": "main", "mode": "closed_loop", "execute": 2, "budget_factor": 1.5, "checkpoint": "navwm", "policy": "foresight",
           "episodes": [{"group": "seen", "id": "a", "contact_model": "slide"}]}
    assert "(episode list `navwm/eval/episodes.json`)" in report._protocol([dict(run, episodes_file=inside)])
    other = str(tmp_path / "eps.json")
    assert f"(episode list `{other}`)" in report._protocol([dict(run, episodes_file=other)])
