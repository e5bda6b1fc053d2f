"""`navwm-eval`: the whole evaluation suite for a set of checkpoints -> one report folder (issue 4).

    navwm-eval --ckpt navwm=checkpoints/navwm --ckpt no_wm=runs/no_wm/stage1/final \\
               --data data/benchmark --out reports/eval [--max-samples 64 --max-episodes 20 ...]

Stages (each writes files; the tables are built only from those files, so `--rescore` rebuilds the
report, e.g. with LPIPS weights, without running any model):

    predictions/<ckpt>.npz        offline predictions, seen test split (navwm.eval.offline)  Table 1, 3, 4, K sweep
    predictions/<ckpt>__unseen.npz  the same on the unseen families' test split         Table 1, 3, 4 (unseen)
    rollouts/<ckpt>__<run>.json   per-episode rollout results (navwm.eval.rollout)     Table 2, scorers, SR vs K
    rollouts/expert.json          the privileged expert (A* with the map; --expert)    Table 2's ceiling
    planning_cost.json            one decision of the foresight vs the CEM planner
    checkpoints.json              name -> path, modules (WR / AP / WM), proposal head, K (merged, so
                                  several navwm-eval processes can fill one folder in parallel)
    report.md, results.json, plots/{trajectories,foresight,k_sweep}.png

`--planner-wm NAME[=PATH]` lends one checkpoint's world model to the checkpoints that propose
candidates but have none (the GMM / diffusion heads, ViNT- / NoMaD-like baselines): their candidates
are imagined and scored by it offline, so Table 4 compares heads under one foresight scorer.

The report's header states the protocol the rollout files record (waypoints executed per decision,
step budget, contact model, episodes per group), not the last call's arguments. SRs carry their 95 %
Wilson interval (`metrics.wilson_interval`).

Tables follow the paper's layout (Tables 1-4, Fig. 5) with rows only for the checkpoints given
and "–" where a metric does not apply; LPIPS / DreamSim are "n/a" unless --lpips / --dreamsim
point to local TorchScript weights (navwm.eval.metrics.load_perceptual_metric).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import time
from dataclasses import replace
from pathlib import Path

import numpy as np

from navwm.eval import metrics
from navwm.eval.episodes import DEFAULT_EPISODES, GROUPS, EpisodeSpec, load_episodes
from navwm.eval.metrics import NOT_AVAILABLE, fmt
from navwm.eval.offline import OfflineConfig, load_predictions, predict_offline, score_offline
from navwm.eval.planner import CHOSEN_LOOP, CHOSEN_MEMORY, DEFAULT_SCORER, IMAGINING_SCORERS, CEMConfig, PlannerConfig, cem_plan, plan
from navwm.eval.rollout import EXPERT, MODES, RolloutConfig, load_episode_data, run_rollout
from navwm.eval.scorers import GOAL_MEASURES

DASH = "–"
CHECK = "✓"
CROSS = "×"


# ---------------------------------------------------------------------------------------------
# Running


def _modules(model) -> dict:
    cfg = model.config
    return {"wr": model.reasoning is not None, "ap": model.trajectory is not None, "wm": model.world_model is not None,
            "head": getattr(cfg.trajectory, "head", "anchor"), "k": int(cfg.trajectory.num_anchors) if model.trajectory is not None else 0,
            "context": cfg.frames.context, "horizon": cfg.frames.horizon, "image_size": cfg.frames.image_size, "preset": cfg.name,
            "sample_steps": int(cfg.world_model.sample_steps) if model.world_model is not None else None}  # fmt: skip


def _policies_for(mods: dict, wanted: list[str]) -> list[str]:
    ok = []
    for p in wanted:
        if p in ("sample", "intent") and not mods["ap"]:
            continue
        if p == "foresight" and not (mods["ap"] and mods["wm"]):
            continue
        if p == "cem" and not mods["wm"]:
            continue
        ok.append(p)
    return ok


def _jsonable(o):
    """json.dumps' fallback: settings dataclasses (--arrival, --memory) as dicts, numbers as floats."""
    import dataclasses

    return dataclasses.asdict(o) if dataclasses.is_dataclass(o) else float(o)


def _write_json(path: Path, obj) -> None:
    """Write, then rename (a per-process temporary: several navwm-eval processes share a folder)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    tmp.write_text(json.dumps(obj, indent=1, default=_jsonable) + "\n")
    os.replace(tmp, path)


def _merge_json(path: Path, update) -> dict:
    """Read `path` (None when missing), write `update(old)` in its place, under an exclusive lock:
    several navwm-eval processes merge into one folder's checkpoints.json / planning_cost.json, and
    two of them starting at once must not lose each other's entries."""
    import fcntl

    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(f".{path.name}.lock"), "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        old = json.loads(path.read_text()) if path.is_file() else None
        new = update(old)
        if new is not None:
            _write_json(path, new)
        return new if new is not None else old


def run_suite(args) -> Path:
    """Run every stage for the checkpoints of `args` and write the files listed in the module docstring."""
    import torch

    from navwm.data.gnm import GNMRoot
    from navwm.inference import Predictor

    if args.threads:
        torch.set_num_threads(args.threads)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    ckpts = dict(_parse_ckpt(c) for c in args.ckpt)
    predictors = {name: Predictor.from_pretrained(path, precision=args.precision) for name, path in ckpts.items()}
    info = {name: {"path": str(ckpts[name]), **_modules(p.model)} for name, p in predictors.items()}
    imaginer, wm_name = None, None
    if args.planner_wm:
        wm_name, wm_path = args.planner_wm.split("=", 1) if "=" in args.planner_wm else (args.planner_wm, None)
        if wm_path is None and wm_name not in ckpts:
            raise SystemExit(f"navwm-eval: --planner-wm {wm_name!r} is not one of the --ckpt names {sorted(ckpts)} (or give NAME=PATH)")
        imaginer = predictors[wm_name] if wm_path is None else Predictor.from_pretrained(wm_path, precision=args.precision)
        if imaginer.model.world_model is None:
            raise SystemExit(f"navwm-eval: --planner-wm {args.planner_wm!r} has no world model")
    for name in info:
        info[name]["planner_wm"] = wm_name if (imaginer is not None and info[name]["ap"] and not info[name]["wm"]) else None
    run_args = {k: v for k, v in vars(args).items() if k != "func"}
    _merge_json(out / "checkpoints.json", lambda old: {"checkpoints": (old or {}).get("checkpoints", {}) | info, "args": run_args})
    t_all = time.perf_counter()

    # Offline evaluation (Tables 1, 3, 4), per family group.
    groups = [g for g in args.offline_groups.split(",") if g]
    for name, p in predictors.items():
        for group in groups:
            t0 = time.perf_counter()
            planned = info[name]["wm"] or info[name]["planner_wm"] is not None
            oc = OfflineConfig(max_samples=args.max_samples, steps=args.steps, seed=args.seed, planner_scorer=args.scorer if planned else "intent",
                               group=group, planner_world_model=info[name]["planner_wm"])  # fmt: skip
            predict_offline(p, args.data, out / "predictions" / _pred_name(name, group), oc, imaginer=imaginer if info[name]["planner_wm"] else None)
            print(f"navwm-eval: offline {name} ({group}): {time.perf_counter() - t0:.1f} s", flush=True)

    # Rollouts (Table 2, scorer comparison, SR vs K).
    gnm = GNMRoot(args.data)
    episodes = load_episodes(args.episodes, limit=args.max_episodes)
    ctx = max((i["context"] for i in info.values()), default=EpisodeSpec().context)
    modes = [m for m in args.modes.split(",") if m]
    # A scene for every closed-loop rollout: the main ones, the expert's, the topological mode's, and the
    # scorer comparison / K sweep, which run in the first mode (closed loop when --modes is empty).
    sweeps_closed = bool(args.k_values or args.compare_scorers) and (modes[:1] or ["closed_loop"])[0] == "closed_loop"
    need_scene = "closed_loop" in modes or args.expert or args.topological or sweeps_closed
    data = [load_episode_data(ep, gnm, ctx, with_scene=need_scene) for ep in episodes]
    seen = [d for d in data if d.group == "seen"]
    pcfg = PlannerConfig(scorer=args.scorer, steps=args.steps, seed=args.seed, arrival=args.arrival, primitives=args.primitives,
                         steer=args.steer, goal_measure=args.goal_measure, approach_radius=args.approach_radius,
                         near_goal=args.near_goal, near_progress=args.near_progress, verify_goal=args.goal_verifier,
                         seek_goal=args.seek_goal)  # fmt: skip
    ccfg = CEMConfig(samples=args.cem_samples, iterations=args.cem_iterations, elites=max(1, args.cem_samples // 5), steps=args.steps,
                     seed=args.seed, scorer=args.cem_scorer or (args.scorer if args.scorer in ("latent", "ssim", "psnr") else "latent"))  # fmt: skip

    def rollouts(name, kind, mode, policy, eps, planner=pcfg):
        t0 = time.perf_counter()
        if mode == "closed_loop":  # nothing looks at the imagined frames: only what the scorer reads (the same choices)
            planner = dataclasses.replace(planner, imagine="scored")
        rc = RolloutConfig(mode=mode, policy=policy, execute=args.execute, budget_factor=args.budget_factor, planner=planner, cem=ccfg, seed=args.seed,
                           memory=args.memory)  # fmt: skip
        res = [run_rollout(d, predictors[name], rc) for d in eps]
        tag = f"{name}__{kind}__{mode}__{policy}" + (f"__{planner.scorer}" if policy == "foresight" else "") + (f"__k{planner.top_k}" if planner.top_k else "")
        tag += _planner_tag(planner, args.memory) if policy == "foresight" else ""
        _write_json(out / "rollouts" / f"{tag}.json", {"checkpoint": name, "kind": kind, "mode": mode, "policy": policy,
                                                       "scorer": planner.scorer if policy == "foresight" else (ccfg.scorer if policy == "cem" else "intent"),
                                                       "top_k": planner.top_k, "execute": args.execute, "budget_factor": args.budget_factor,
                                                       **_planner_record(planner if policy == "foresight" else None),
                                                       "episodes_file": str(args.episodes), "episodes": res})  # fmt: skip
        sr = metrics.success_rate([r["success"] for r in res]) if res else float("nan")
        print(f"navwm-eval: {tag}: {len(res)} episodes, SR {sr:.2f}, {time.perf_counter() - t0:.1f} s", flush=True)
        return res

    policies = [p for p in args.policies.split(",") if p]
    for name in predictors:
        for mode in modes:
            if mode == "imagined" and not info[name]["wm"]:
                continue  # nothing to imagine the next observation with
            for pol in _policies_for(info[name], policies):
                rollouts(name, "main", mode, pol, data)
    if args.topological:
        # The deployment mode of ViNT / NoMaD (navwm.eval.topological): a graph of subgoal images along
        # the recorded route, the checkpoint's critic choosing the next subgoal; closed loop, same episodes.
        from navwm.eval.topological import TopoConfig, topological_rollout

        for name, p in predictors.items():
            if p.critic is None or not info[name]["ap"]:
                print(f"navwm-eval: {name}: no critic/ (or no proposals), so no topological rollouts", flush=True)
                continue
            for pol in [q for q in _policies_for(info[name], policies) if q != "cem"]:
                t0 = time.perf_counter()
                rc = RolloutConfig(mode="closed_loop", policy=pol, execute=args.execute, budget_factor=args.budget_factor,
                                   planner=dataclasses.replace(pcfg, imagine="scored"), cem=ccfg, seed=args.seed, memory=args.memory)  # fmt: skip
                res = [topological_rollout(d, p, rc, TopoConfig()) for d in data]
                tag = f"{name}__topological__closed_loop__{pol}" + (f"__{pcfg.scorer}" if pol == "foresight" else "")
                tag += _planner_tag(pcfg, args.memory) if pol == "foresight" else ""
                _write_json(out / "rollouts" / f"{tag}.json", {"checkpoint": name, "kind": "topological", "mode": "closed_loop", "policy": pol,
                                                               **_planner_record(pcfg if pol == "foresight" else None),
                                                               "scorer": pcfg.scorer if pol == "foresight" else "intent", "top_k": None,
                                                               "execute": args.execute, "budget_factor": args.budget_factor,
                                                               "episodes_file": str(args.episodes), "episodes": res})  # fmt: skip
                sr = metrics.success_rate([r["success"] for r in res]) if res else float("nan")
                print(f"navwm-eval: {tag}: {len(res)} episodes, SR {sr:.2f}, {time.perf_counter() - t0:.1f} s", flush=True)
    if args.expert:
        # The ceiling: A* with the map on the same episodes, contact model and step budget (no model).
        t0 = time.perf_counter()
        rc = RolloutConfig(mode="closed_loop", policy=EXPERT, execute=args.execute, budget_factor=args.budget_factor, seed=args.seed)
        res = [run_rollout(d, None, rc) for d in data]
        _write_json(out / "rollouts" / "expert.json", {"checkpoint": EXPERT, "kind": EXPERT, "mode": "closed_loop", "policy": EXPERT, "scorer": "map",
                                                      "top_k": None, "execute": args.execute, "budget_factor": args.budget_factor,
                                                      "episodes_file": str(args.episodes), "episodes": res})  # fmt: skip
        print(f"navwm-eval: expert ceiling: {len(res)} episodes, SR {metrics.success_rate([r['success'] for r in res]):.2f}, "
              f"{time.perf_counter() - t0:.1f} s", flush=True)  # fmt: skip
    if args.replay:
        # The oracle replay needs no model; run it once under the first checkpoint's name.
        rc = RolloutConfig(mode="replay", policy="intent")
        res = [run_rollout(d, None, rc) for d in data]
        _write_json(out / "rollouts" / "replay.json", {"checkpoint": "replay", "kind": "replay", "mode": "replay", "policy": "replay",
                                                      "scorer": DASH, "top_k": None, "execute": 1, "episodes": res})  # fmt: skip
    planners_ok = [n for n in predictors if info[n]["ap"] and info[n]["wm"]]
    main_mode = modes[0] if modes else "closed_loop"
    scorers = [s for s in args.compare_scorers.split(",") if s]
    if scorers and planners_ok:
        name = planners_ok[0]
        for s in scorers:
            rollouts(name, "scorer", main_mode, "foresight", seen, replace(pcfg, scorer=s))
    ks = [int(k) for k in args.k_values.split(",") if k]
    for name in planners_ok:
        for k in ks:
            if k <= info[name]["k"]:
                rollouts(name, "ksweep", main_mode, "foresight", seen, replace(pcfg, top_k=k))

    # Planning cost of one decision: foresight vs CEM on the same world model.
    cost = {}
    if data:
        d0 = data[0]
        for name in [n for n in predictors if info[n]["wm"]]:
            p = predictors[name]
            m = p.cfg.frames.context
            c_in, o_in = d0.context[-m:], d0.obs
            row = {}
            for label, fn in (("foresight", lambda: plan(p, c_in, o_in, d0.goal_frame, d0.spacing, pcfg)),
                              ("cem", lambda: cem_plan(p, c_in, o_in, d0.goal_frame, d0.spacing, ccfg))):  # fmt: skip
                if label == "foresight" and not info[name]["ap"]:
                    continue
                fn()  # warm-up (first calls allocate)
                r = fn()
                row[label] = r.cost.as_dict()
            cost[name] = row
    # Merged with an earlier process's file, so parallel / successive runs can fill one folder.
    def merge_cost(old):
        if old is not None and not cost:
            return None  # nothing new: leave the file as it is
        return {"episode": data[0].id if data else old and old.get("episode"), "threads": torch.get_num_threads(),
                "cem": {"samples": ccfg.samples, "iterations": ccfg.iterations, "elites": ccfg.elites},
                "costs": (old or {}).get("costs", {}) | cost}  # fmt: skip

    _merge_json(out / "planning_cost.json", merge_cost)
    print(f"navwm-eval: suite ran in {time.perf_counter() - t_all:.1f} s", flush=True)
    return out


GROUP_TITLE = {"seen": "seen test split", "unseen": "unseen families' test split"}


def _planned(r: dict) -> bool:
    """Offline results with foresight scores (own world model or a lent one) and more than one
    candidate to choose from: a single regressed trajectory (ViNT-like) gets no planner row."""
    return bool(r["meta"].get("planned", r["meta"]["has_world_model"])) and r["meta"].get("num_candidates", 2) > 1


def _planner_label(r: dict) -> str:
    wm = r["meta"].get("planner_world_model")
    return f"WM planner ({r['meta']['planner_scorer']}{', world model of ' + wm if wm else ''})"


def _pred_name(name: str, group: str) -> str:
    return f"{name}.npz" if group == "seen" else f"{name}__{group}.npz"


def _parse_ckpt(s: str) -> tuple[str, Path]:
    if "=" not in s:
        raise SystemExit(f"navwm-eval: --ckpt takes name=path, got {s!r}")
    name, path = s.split("=", 1)
    if not name or not name.replace("_", "").replace("-", "").isalnum():
        raise SystemExit(f"navwm-eval: checkpoint name {name!r} must be letters, digits, '-' or '_'")
    return name, Path(path)


# ---------------------------------------------------------------------------------------------
# Scoring (from files only)


def _table(header: list[str], rows: list[list[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join([":---"] + ["---:"] * (len(header) - 1)) + "|"]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return "\n".join(lines)


def _perceptual(arrays: dict, meta: dict, fn) -> float | str:
    if fn is None or not meta["has_world_model"]:
        return NOT_AVAILABLE if meta["has_world_model"] else DASH
    fut, fs = arrays["future"], arrays["foresight"]
    return float(np.mean(fn(fs, fut)))


def _load_rollouts(out: Path) -> list[dict]:
    return [json.loads(p.read_text()) for p in sorted((out / "rollouts").glob("*.json"))] if (out / "rollouts").is_dir() else []


def _group_stats(eps: list[dict], group: str) -> dict:
    mine = [e for e in eps if e["group"] == group]
    if not mine:
        nan = float("nan")
        return {"n": 0, "sr": nan, "sr_ci": (nan, nan), "ate": nan, "rpe": nan, "collisions": nan, "blocked": nan}
    wins = int(sum(bool(e["success"]) for e in mine))
    # blocked: the share of executed steps that touched an obstacle (contact steps; before the slide
    # contact model the robot kept its place at them).
    return {"n": len(mine), "sr": metrics.success_rate([e["success"] for e in mine]), "sr_ci": metrics.wilson_interval(wins, len(mine)),
            "ate": metrics.finite_mean([e["ate"] for e in mine]), "rpe": metrics.finite_mean([e["rpe"] for e in mine]),
            "collisions": float(np.mean([e["collisions"] for e in mine])),
            "blocked": metrics.finite_mean([e["collisions"] / e["steps"] if e["steps"] else float("nan") for e in mine]),
            "decision_ms": float(np.mean([e["mean_decision_ms"] for e in mine]))}  # fmt: skip


def _by_goal_view(eps: list[dict], group: str) -> str:
    """Successes / episodes of `group` with the goal in the start view, then without, e.g. "9/21 · 1/19"
    ("–" for rollouts recorded before `goal_at_start` was)."""
    mine = [e for e in eps if e["group"] == group]
    if not mine or any(e.get("goal_at_start") is None for e in mine):
        return DASH
    cells = []
    for view in (True, False):
        part = [e for e in mine if (e["goal_at_start"] == "in_view") == view]
        cells.append(f"{sum(bool(e['success']) for e in part)}/{len(part)}")
    return " · ".join(cells)


def _sr_cell(s: dict) -> str:
    """SR with its 95 % Wilson interval, e.g. "0.45 [0.31, 0.60]"."""
    if not s["n"]:
        return fmt(s["sr"], 2)
    lo, hi = s["sr_ci"]
    return f"{fmt(s['sr'], 2)} [{lo:.2f}, {hi:.2f}]"


def _values(runs: list[dict], key: str, default=None) -> str:
    """The distinct values of `key` over rollout files, with the runs that used each when they differ."""
    by: dict[str, list[str]] = {}
    for r in runs:
        v = r.get(key, default)
        by.setdefault("?" if v is None else str(v), []).append(f"{r['checkpoint']} {r['policy']}")
    if len(by) == 1:
        return next(iter(by))
    return "; ".join(f"{v} ({', '.join(sorted(set(names)))})" for v, names in by.items())


_REPO = Path(__file__).resolve().parents[2]  # the checkout: paths inside it are printed relative to it


def _protocol(runs: list[dict]) -> str:
    """The rollout protocol the files under rollouts/ record (what actually ran)."""
    loop = [r for r in runs if r["kind"] != "replay"]
    if not loop:
        return "no rollouts"
    eps: dict[str, set] = {g: set() for g in GROUPS}
    for r in loop:
        for e in r["episodes"]:
            eps[e["group"]].add(e["id"])
    # Per-episode records say which contact model ran (absent: the rollout predates the slide model).
    contact = {e.get("contact_model") or "freeze" for r in loop if r["mode"] == "closed_loop" for e in r["episodes"]}
    files = _values(loop, "episodes_file").replace(f"{_REPO}/", "")  # the repository's own list by its relative path
    return (f"executed waypoints per decision: {_values(loop, 'execute', 1)}; step budget: {_values(loop, 'budget_factor', '?')} x the "
            f"episode length; episodes per group: {len(eps['seen'])} seen, {len(eps['unseen'])} unseen (episode list `{files}`)"
            + (f"; closed-loop contact model: {', '.join(sorted(contact))}" if contact else ""))  # fmt: skip


def _cell(text: str, ok: bool | None) -> str:
    """A target's figure with its verdict ("met" / "**missed**"; none for a figure without a target)."""
    return text if ok is None else f"{text}: {'met' if ok else '**missed**'}"


def targets_section(info: dict, off_g: dict, runs: list[dict], prior: dict | None = None) -> list[str]:
    """Issue 13's and 14's targets, each with the figure measured in this folder and whether it is met.

    `info` / `off_g` / `runs` as `build_report` reads them (checkpoints.json, the scored predictions per
    group, the rollout files); `prior` the JSON of bench/foresight_prior.py (phase 3 of
    scripts/eval-report), or None. The planning checkpoint is NavWM: the first with proposals, a world
    model and world reasoning (else the first with proposals and a world model), wherever the evaluation
    put it in checkpoints.json (scripts/eval-report measures the ablation first); ViNT-like is the
    single-trajectory checkpoint; the ablation is the other checkpoint with a world model and no world
    reasoning. A target whose figure is not in the folder is left out."""
    plan = next((n for n, i in info.items() if i.get("ap") and i.get("wm") and i.get("wr")), None)
    plan = plan or next((n for n, i in info.items() if i.get("ap") and i.get("wm")), None)
    if plan is None:
        return []
    rows: list[list[str]] = []

    def both(issue: str, target: str, fn) -> None:
        cells = [fn(g) for g in GROUPS]
        if any(c is not None for c in cells):
            rows.append([issue, target] + [DASH if c is None else _cell(*c) for c in cells])

    def offline(g: str, name: str = plan) -> dict | None:
        return off_g.get(g, {}).get(name)

    def single(g: str) -> dict | None:
        return next((r for r in off_g.get(g, {}).values() if r.get("meta", {}).get("num_candidates", 2) == 1 and "sampled" in r), None)

    def vs_intent(g):
        r = offline(g)
        if not r or "planner" not in r or "intent" not in r.get("chosen", {}):
            return None
        a, b = r["planner"]["ate"], r["chosen"]["intent"]["ate"]
        return f"{fmt(a)} vs {fmt(b)}", a < b

    def vs_vint(g):
        r, v = offline(g), single(g)
        if not r or "planner" not in r or v is None:
            return None
        a, b = r["planner"]["ate"], v["sampled"]["ate"]
        return f"{fmt(a)} vs {fmt(b)}", a < b

    def leaves(g):
        r = offline(g)
        share = r.get("leaves_top1", {}).get(r["meta"].get("planner_scorer")) if r else None
        return None if share is None else (f"{100 * share:.0f} %", share >= 0.2)

    def k_falls(g):
        r = offline(g)
        if not r or not r.get("k_sweep"):
            return None
        sweep = {int(k): v["ate"] for k, v in r["k_sweep"].items()}
        ks = sorted(sweep)
        falls = sum(sweep[b] < sweep[a] for a, b in zip(ks, ks[1:]))
        return f"K={ks[0]} {fmt(sweep[ks[0]])} ... K={ks[-1]} {fmt(sweep[ks[-1]])}, falls at {falls} of {len(ks) - 1} steps", falls == len(ks) - 1

    scorer = next((r["meta"].get("planner_scorer") for g in GROUPS if (r := offline(g))), "?")
    both("14 offline", f"NavWM + planner ({scorer}) ATE below the most probable candidate's", vs_intent)
    both("14 offline", "NavWM + planner ATE below ViNT-like's", vs_vint)
    both("14 offline", "the pick leaves the top-1 intent candidate on >= 20 % of samples", leaves)
    both("14 offline", "ATE falls monotonically from K = 1 to K = 8", k_falls)

    closed = [r for r in runs if r["mode"] == "closed_loop"]
    fs = [r for r in closed if r["kind"] == "main" and r["checkpoint"] == plan and r["policy"] == "foresight"]
    others = [r for r in closed if r["kind"] == "main" and r["checkpoint"] not in (plan, EXPERT) and r["policy"] != EXPERT and r["checkpoint"] in info]
    for r in fs:
        mem = next((e.get("memory") for e in r["episodes"] if e.get("memory")), None)
        tag = f"NavWM + foresight ({r['scorer']})" + (f", memory {mem}" if mem else "")
        tag += f", no intent term within {r['near_goal']:g} m of the goal estimate" if r.get("near_goal") else ""
        tag += f", progress weight {r['near_progress']:g} there" if r.get("near_goal") and r.get("near_progress") is not None else ""
        tag += ", goal verifier" if r.get("verify_goal") else ""
        tag += f", arc to the goal within {r['seek_goal']:g} m" if r.get("seek_goal") else ""
        st = {g: _group_stats(r["episodes"], g) for g in GROUPS}
        floor = {"seen": 0.6, "unseen": 0.4}
        both("14 closed loop", f"{tag}: SR >= 0.6 seen, >= 0.4 unseen (single goal)",
             lambda g: (_sr_cell(st[g]), st[g]["sr"] >= floor[g]) if st[g]["n"] else None)  # fmt: skip

        def margin(g, st=st):
            base = [(_group_stats(o["episodes"], g), f"{o['checkpoint']} + {o['policy']}") for o in others]
            best = max(((b["sr"], name) for b, name in base if b["n"]), default=None)
            if best is None or not st[g]["n"]:
                return None
            return f"{st[g]['sr'] - best[0]:+.2f} over {best[1]} ({best[0]:.2f})", st[g]["sr"] - best[0] >= 0.1 - 1e-9

        both("14 closed loop", f"{tag}: SR above every baseline by >= 0.1", margin)
        both("14 closed loop", f"{tag}: contact steps below 10 %",
             lambda g, st=st: (f"{100 * st[g]['blocked']:.1f} %", st[g]["blocked"] < 0.1) if st[g]["n"] else None)  # fmt: skip
    for r in closed:
        if r["policy"] == EXPERT or (r["kind"] == "topological" and r["checkpoint"] == plan and r["policy"] == "foresight"):
            st = {g: _group_stats(r["episodes"], g) for g in GROUPS}
            what = "privileged expert (A* with the map): the ceiling" if r["policy"] == EXPERT else "NavWM + foresight, topological graph"
            both("14 closed loop", f"for reference, no target: {what}", lambda g, st=st: (_sr_cell(st[g]), None) if st[g]["n"] else None)

    if prior:
        def row_of(name: str) -> str | None:
            steps = info.get(name, {}).get("sample_steps")
            have = {k for g in GROUPS for k in prior.get(g, {}).get("rows", {})}
            return f"{name}@{steps}" if f"{name}@{steps}" in have else (name if name in have else None)

        key = row_of(plan)
        ablation = next((n for n, i in info.items() if n != plan and i.get("wm") and not i.get("wr")), None)
        abl_key = row_of(ablation) if ablation else None

        def last(g, k, what):
            v = prior.get(g, {}).get("rows", {}).get(k)
            return v[what][-1] if v else None

        gain = {"seen": 3.0, "unseen": 1.5}

        def psnr(g):
            a, c = last(g, key, "psnr"), last(g, "copy", "psnr")
            return None if a is None or c is None else (f"{a:.2f} vs copy {c:.2f} ({a - c:+.2f} dB)", a - c >= gain[g])

        def ssim(g):
            a = last(g, key, "ssim")
            return None if a is None else (f"{a:.3f}", a >= 0.5 if g == "seen" else None)

        def sharp(g):
            a = last(g, key, "sharpness")
            return None if a is None else (f"{a:.2f}", a >= 0.7)

        def reasoning(g):
            a, b = last(g, key, "psnr"), last(g, abl_key, "psnr") if abl_key else None
            return None if a is None or b is None else (f"{a - b:+.2f} dB ({a:.2f} vs {b:.2f}, {abl_key})", a - b >= 1.0)

        if key:
            n = len(next(iter(prior.get("seen", prior.get("unseen", {})).get("rows", {}).values()), {}).get("psnr", [])) or "N"
            both("13 foresight", f"{key}: PSNR at t+{n} >= copy + 3 dB seen, + 1.5 dB unseen", psnr)
            both("13 foresight", f"{key}: SSIM at t+{n} >= 0.50 seen", ssim)
            both("13 foresight", f"{key}: sharpness at t+{n} >= 0.7 (image-gradient energy, imagined / real)", sharp)
            both("13 foresight", f"world reasoning raises PSNR at t+{n} by >= 1 dB over the ablation", reasoning)
    if not rows:
        return []
    n_met = sum(c.endswith(": met") for r in rows for c in r[2:])
    n_missed = sum(c.endswith("**missed**") for r in rows for c in r[2:])
    return ["## Against the targets of issues 13 and 14", "",
            _table(["Issue", "Target", "Seen", "Unseen"], rows), "",
            f"{n_met} met, {n_missed} missed. Offline figures from predictions/ (planner: `{plan}`), closed loop from "
            "rollouts/, foresight from foresight_prior.json (bench/foresight_prior.py, phase 3 of scripts/eval-report) "
            "when it is in this folder. Each figure is this folder's; the tables below hold the rest.", ""]  # fmt: skip


def build_report(out: str | os.PathLike, lpips: str | None = None, dreamsim: str | None = None) -> Path:
    """Read predictions, rollouts and costs under `out`; write report.md, results.json and plots."""
    out = Path(out)
    ck_file = out / "checkpoints.json"
    if not ck_file.is_file():
        raise SystemExit(f"navwm-eval: {ck_file} not found; run the suite first")
    ck = json.loads(ck_file.read_text())
    info, run_args = ck["checkpoints"], ck.get("args", {})
    lp = metrics.load_perceptual_metric("lpips", lpips)
    ds = metrics.load_perceptual_metric("dreamsim", dreamsim)
    off_g: dict[str, dict] = {g: {} for g in GROUPS}
    arrays_of = {}
    for name in info:
        for group in GROUPS:
            f = out / "predictions" / _pred_name(name, group)
            if f.is_file():
                r = off_g[group][name] = score_offline(f)
                meta, arr = load_predictions(f)
                r["lpips"] = _perceptual(arr, meta, lp)
                r["dreamsim"] = _perceptual(arr, meta, ds)
                if group == "seen":
                    arrays_of[name] = arr
    order = {n: i for i, n in enumerate(info)}
    pol_order = {p: i for i, p in enumerate(("replay", EXPERT, "sample", "intent", "foresight", "cem"))}
    runs = sorted(_load_rollouts(out), key=lambda r: (order.get(r["checkpoint"], -1), pol_order.get(r["policy"], 9), str(r["scorer"]), r["top_k"] or 0))
    cost = json.loads((out / "planning_cost.json").read_text()) if (out / "planning_cost.json").is_file() else {"costs": {}}
    md = ["# NavWM evaluation report", ""]
    # What ran, from the files (several navwm-eval calls may have filled this folder with different arguments).
    n_off = {g: sorted({r["samples"] for r in off_g[g].values()}) for g in GROUPS if off_g[g]}
    fs = [r for r in runs if r["policy"] == "foresight" and r["kind"] == "main"]
    md.append(f"Data: `{run_args.get('data', '?')}`; network precision of the last call: {run_args.get('precision', 'float32')}. Rollouts: {_protocol(runs)}"
              + (f"; foresight scorer of the main rollouts: {_values(fs, 'scorer')}" if fs else "") + ". "
              + (f"Offline samples per checkpoint: {'; '.join(f'{g} {v}' for g, v in n_off.items())}. " if n_off else "")
              + "ATE / RPE in waypoint-spacing units, AOE / MAOE in degrees, APD in spacing units, PSNR in dB; SR = fraction of "
              "episodes ending within 0.5 m of the goal, with its 95 % Wilson interval in brackets.")  # fmt: skip
    md.append("")
    md.append("Checkpoints: " + (", ".join(f"`{n}` ({i['preset']}, head {i['head'] if i['ap'] else DASH}, K={i['k'] or DASH}, "
                                           f"WR {CHECK if i['wr'] else CROSS} AP {CHECK if i['ap'] else CROSS} WM {CHECK if i['wm'] else CROSS})"
                                           for n, i in info.items()) or "none (model-free rollouts only)"))  # fmt: skip
    md.append("")
    prior_file = out / "foresight_prior.json"
    md += targets_section(info, off_g, runs, json.loads(prior_file.read_text()) if prior_file.is_file() else None)

    # Table 1.
    for group in GROUPS:
        off = off_g[group]
        if not off:
            continue
        rows = []
        copy_row = None
        for name, r in off.items():
            f = r.get("foresight")
            vis = [fmt(f["ssim"]), fmt(f["psnr"]), fmt(r["lpips"]), fmt(r["dreamsim"])] if f else [DASH] * 4
            if "sampled" in r:
                s = r["sampled"]
                rows.append([f"{name} (sampled)", fmt(s["ate"]), fmt(s["rpe"]), fmt(s["aoe"]), fmt(s["maoe"]), *vis])
                if _planned(r):
                    c = r["planner"]
                    rows.append([f"{name} + {_planner_label(r)}", fmt(c["ate"]), fmt(c["rpe"]), fmt(c["aoe"]), fmt(c["maoe"]), *vis])
            else:
                rows.append([name, DASH, DASH, DASH, DASH, *vis])
            if f and copy_row is None:
                copy_row = ["copy current frame", DASH, DASH, DASH, DASH, fmt(f["copy_ssim"]), fmt(f["copy_psnr"]), DASH, DASH]
        if copy_row:
            rows.append(copy_row)
        md += [f"## Table 1: offline evaluation ({GROUP_TITLE[group]})", "",
               _table(["Method", "ATE ↓", "RPE ↓", "AOE ↓", "MAOE ↓", "SSIM ↑", "PSNR ↑", "LPIPS ↓", "DreamSim ↓"], rows), ""]  # fmt: skip
        n_s = {n: r["samples"] for n, r in off.items()}
        md.append(f"Samples per checkpoint: {n_s}. MAOE keeps samples whose last true waypoint is at least 1 m away "
                  f"({ {n: r['sampled']['maoe_samples'] for n, r in off.items() if 'sampled' in r} }). Foresight: the world model "
                  "conditioned on the recorded future waypoints, compared with the real future frames.")  # fmt: skip
        md.append("")
        hz = [(n, r["foresight"]) for n, r in off.items() if r.get("foresight")]
        if hz:
            n_steps = len(hz[0][1]["psnr_per_step"])
            hrows = []
            for k in range(n_steps):
                row = [f"t+{k + 1}"]
                for _, f in hz:
                    row += [fmt(f["psnr_per_step"][k]) if k < len(f["psnr_per_step"]) else DASH, fmt(f["ssim_per_step"][k]) if k < len(f["ssim_per_step"]) else DASH]
                row += [fmt(hz[0][1]["copy_psnr_per_step"][k]), fmt(hz[0][1]["copy_ssim_per_step"][k])]
                hrows.append(row)
            head = ["Horizon"] + [x for n, _ in hz for x in (f"{n} PSNR", f"{n} SSIM")] + ["copy PSNR", "copy SSIM"]
            md += [f"### Foresight per horizon step ({GROUP_TITLE[group]})", "", _table(head, hrows), ""]

    # Table 2.
    main = [r for r in runs if r["kind"] in ("main", "replay", EXPERT, "topological")]
    for mode in MODES:
        mine = [r for r in main if r["mode"] == mode]
        if not mine:
            continue
        rows = []
        for r in mine:
            label = r["checkpoint"] if r["policy"] == "replay" else f"{r['checkpoint']} + {r['policy']}" + (f" ({r['scorer']})" if r["policy"] in ("foresight", "cem") else "")
            if r["policy"] == EXPERT:
                label = "privileged expert (A* with the map): the ceiling"
            if r["kind"] == "topological":
                label += ", topological graph (critic picks the subgoal)"
            mem = next((e.get("memory") for e in r["episodes"] if e.get("memory")), None)
            if mem:
                label += f", memory: {mem}"
            if r.get("primitives"):
                label += f", {len(r['primitives'])} motion primitives beside the proposals"
            if r.get("steer"):
                label += f", the most probable proposal steered by {'/'.join(f'{d:+g}' for d in r['steer'])} degrees beside it"
            if r.get("goal_measure") == "path":
                label += ", goal term: closest approach"
            if r.get("approach_radius"):
                label += f", one waypoint a decision within {r['approach_radius']:g} m of the goal estimate"
            if r.get("near_goal"):
                label += f", no intent term within {r['near_goal']:g} m of the goal estimate"
                if r.get("near_progress") is not None:
                    label += f", progress weight {r['near_progress']:g} there"
            if r.get("verify_goal"):
                label += ", near goals read with the goal verifier too"
            if r.get("seek_goal"):
                label += f", an arc to the goal estimate beside the proposals within {r['seek_goal']:g} m"
            st = [_group_stats(r["episodes"], g) for g in GROUPS]
            cells = [label]
            for s in st:
                cells += [_sr_cell(s), fmt(s["ate"]), fmt(s["rpe"])]
            if mode == "closed_loop":
                cells += [_by_goal_view(r["episodes"], g) for g in GROUPS]
                cells += [fmt(metrics.finite_mean([s["collisions"] for s in st if s["n"]]), 2),
                          fmt(100 * metrics.finite_mean([s["blocked"] for s in st if s["n"]]), 0)]  # fmt: skip
            cells += [fmt(metrics.finite_mean([s.get("decision_ms", float("nan")) for s in st if s["n"]]), 0)]
            rows.append(cells)
        title = {"imagined": "imagined observations (the paper's protocol)", "closed_loop": "closed loop in the simulator",
                 "replay": "replay of the recorded path (oracle check)"}[mode]  # fmt: skip
        head = ["Method", "Seen SR ↑", "Seen ATE ↓", "Seen RPE ↓", "Unseen SR ↑", "Unseen ATE ↓", "Unseen RPE ↓"]
        head += ["Seen reached: goal in view · not", "Unseen reached: goal in view · not", "contacts / episode", "contact steps %"] if mode == "closed_loop" else []
        head += ["ms / decision"]
        n_ep = {g: sorted({_group_stats(r["episodes"], g)["n"] for r in mine}) for g in GROUPS}
        note = ""
        if mode == "closed_loop":
            models = {e.get("contact_model") or "freeze" for r in mine for e in r["episodes"]}
            how = {"slide": "the robot stopped at the obstacle and slid along it with the tangential part of the step "
                            "(navwm.eval.contact)",
                   "freeze": "the robot kept its place (the contact model before issue 14)"}  # fmt: skip
            note = (" Reached: successes of the episodes whose goal was in the start view (inside the field of view, the straight line "
                    "to it free) and of the others (navwm.eval.episodes.goal_visibility): a single goal image says where to go only "
                    "for the first. Contacts and contact steps are means over both groups; a contact step ran into an obstacle: "
                    + "; ".join(f"{how.get(m, m)}" for m in sorted(models)) + "; it took the step's new heading.")  # fmt: skip
        ep_txt = ", ".join(f"{'/'.join(map(str, n_ep[g]))} {g}" for g in GROUPS)
        md += [f"## Table 2: image-goal rollouts, {title}", "", _table(head, rows), "",
               f"Episodes: {ep_txt}. SR in brackets: 95 % Wilson interval.{note}", ""]  # fmt: skip

    # Tables 3 and 4.
    for group in GROUPS:
        off = off_g[group]
        if not off:
            continue
        rows = []
        for name, r in off.items():
            i = info[name]
            f = r.get("foresight")
            s = r.get("sampled")
            rows.append([name, CHECK if i["wr"] else "", CHECK if i["ap"] else "", CHECK if i["wm"] else "",
                         fmt(s["ate"]) if s else DASH, fmt(s["rpe"]) if s else DASH,
                         fmt(f["ssim"]) if f else DASH, fmt(f["psnr"]) if f else DASH, fmt(r["lpips"]), fmt(r["dreamsim"])])  # fmt: skip
        md += [f"## Table 3: module ablations (offline, raw sampling, {GROUP_TITLE[group]})", "",
               _table(["Checkpoint", "WR", "AP", "WM", "ATE ↓", "RPE ↓", "SSIM ↑", "PSNR ↑", "LPIPS ↓", "DreamSim ↓"], rows), ""]  # fmt: skip

        # Table 4.
        rows = []
        for name, r in off.items():
            if "sampled" not in r:
                continue
            head = info[name]["head"]
            s = r["sampled"]
            rows.append([f"{head} ({name})", CROSS, DASH, fmt(s["ate"]), fmt(s["rpe"]), fmt(s["aoe"]), fmt(s["maoe"])])
            if _planned(r):
                c = r["planner"]
                wm = r["meta"].get("planner_world_model")
                rows.append(["", CHECK + (f" ({wm})" if wm else ""), fmt(r["apd"]), fmt(c["ate"]), fmt(c["rpe"]), fmt(c["aoe"]), fmt(c["maoe"])])
            elif r["meta"].get("num_candidates", 2) > 1:
                rows.append(["", CHECK, fmt(r["apd"]), DASH, DASH, DASH, DASH])
            else:
                rows.append(["", "n/a (K=1: nothing to choose)", fmt(r["apd"]), DASH, DASH, DASH, DASH])
        md += [f"## Table 4: proposal heads with and without world-model planning (offline, {GROUP_TITLE[group]})", "",
               _table(["Method", "WM planning", "APD ↑", "ATE ↓", "RPE ↓", "AOE ↓", "MAOE ↓"], rows), "",
               "APD is a property of the candidate set; as in the paper it is listed on the planning row. "
               "A checkpoint name in the planning column: that checkpoint's world model imagined and scored these candidates.", ""]  # fmt: skip

    off = off_g["seen"]
    # K sweep.
    ksw = {n: r["k_sweep"] for n, r in off.items() if "k_sweep" in r and r["meta"]["has_world_model"]}
    sr_k: dict[str, dict[int, float]] = {}
    swept: dict[str, tuple] = {}  # checkpoint -> (mode, scorer) of its sweep rollouts
    for r in runs:
        if r["kind"] == "ksweep":
            sr_k.setdefault(r["checkpoint"], {})[int(r["top_k"])] = _group_stats(r["episodes"], "seen")["sr"]
            swept[r["checkpoint"]] = (r["mode"], r["scorer"])
    for r in runs:  # the main foresight rollouts are the sweep's K = every candidate (same planner otherwise)
        k_all = int(info.get(r["checkpoint"], {}).get("k", 0))
        if (r["kind"] == "main" and r["policy"] == "foresight" and r.get("top_k") in (None, k_all) and k_all
                and swept.get(r["checkpoint"]) == (r["mode"], r["scorer"])):  # fmt: skip
            sr_k[r["checkpoint"]].setdefault(k_all, _group_stats(r["episodes"], "seen")["sr"])
    if ksw or sr_k:
        allk = sorted({k for v in ksw.values() for k in map(int, v)} | {k for v in sr_k.values() for k in v})
        names = sorted(set(ksw) | set(sr_k))
        rows = []
        for k in allk:
            row = [str(k)]
            for n in names:
                row += [fmt(sr_k.get(n, {}).get(k), 2), fmt(ksw.get(n, {}).get(k, ksw.get(n, {}).get(str(k), {})).get("ate") if n in ksw else None)]
            rows.append(row)
        head = ["K (top-k by intent)"] + [x for n in names for x in (f"{n} SR (seen rollouts) ↑", f"{n} planner ATE (offline) ↓")]
        md += ["## Fig. 5: navigation vs candidate count K", "", _table(head, rows), "",
               "The planner chooses among the k most probable candidates of one checkpoint; SR from rollouts in the first mode, "
               "ATE from the saved offline scores.", ""]  # fmt: skip

    # Scorers.
    sc = [r for r in runs if r["kind"] == "scorer"]
    if sc:
        rows = []
        for r in sc:
            s = _group_stats(r["episodes"], "seen")
            o = off.get(r["checkpoint"], {}).get("chosen", {}).get(r["scorer"])
            rows.append([r["scorer"], fmt(s["sr"], 2), fmt(s["ate"]), fmt(s["rpe"]), fmt(o["ate"]) if o else DASH, fmt(s["decision_ms"], 0)])
        md += [f"## Foresight scorers ({sc[0]['checkpoint']}, {sc[0]['mode']}, seen episodes)", "",
               _table(["Scorer", "SR ↑", "ATE ↓", "RPE ↓", "offline ATE of chosen ↓", "ms / decision"], rows), ""]  # fmt: skip

    # Planning cost.
    if cost.get("costs"):
        rows = []
        for name, row in cost["costs"].items():
            for label, c in row.items():
                rows.append([name, label, str(c["encoder_calls"]), str(c["cdit_calls"]), str(c["cdit_frames"]), str(c["frames_imagined"]), fmt(c["wall_ms"], 1)])
        cem = cost.get("cem", {})
        md += ["## Planning cost of one decision", "",
               _table(["Checkpoint", "Planner", "encoder calls", "CDiT calls", "CDiT frame evals", "imagined frames", "wall ms"], rows), "",
               f"CEM: {cem.get('samples')} samples x {cem.get('iterations')} iterations, {cem.get('elites')} elites; "
               f"torch threads {cost.get('threads')}; episode {cost.get('episode')}. A CDiT frame evaluation is one latent "
               "frame through the CDiT at one Euler step.", ""]  # fmt: skip

    plots = _plots(out, off, arrays_of, runs, sr_k, ksw, run_args)
    if plots:
        md += ["## Plots", ""] + [f"![{p.stem}](plots/{p.name})" for p in plots] + [""]
    (out / "report.md").write_text("\n".join(md))
    results = {"offline": {n: {k: v for k, v in r.items()} for n, r in off.items()},
               "offline_unseen": {n: {k: v for k, v in r.items()} for n, r in off_g["unseen"].items()},
               "rollouts": [{k: v for k, v in r.items() if k != "episodes"} | {g: _group_stats(r["episodes"], g) for g in GROUPS} for r in runs],
               "planning_cost": cost}  # fmt: skip
    _write_json(out / "results.json", results)
    return out / "report.md"


def _plots(out: Path, off: dict, arrays_of: dict, runs: list[dict], sr_k: dict, ksw: dict, run_args: dict) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pdir = out / "plots"
    pdir.mkdir(exist_ok=True)
    made = []

    # Imagined vs real frames.
    name = next((n for n, a in arrays_of.items() if "foresight" in a), None)
    if name:
        a = arrays_of[name]
        s_n = min(4, len(a["gt"]))
        n = a["future"].shape[1]
        fig, axes = plt.subplots(2 * s_n, n + 1, figsize=(1.6 * (n + 1), 3.2 * s_n), squeeze=False)
        for i in range(s_n):
            j = int(np.linspace(0, len(a["gt"]) - 1, s_n).round()[i])
            axes[2 * i, 0].imshow(a["obs"][j])
            axes[2 * i, 0].set_title("current", fontsize=7)
            axes[2 * i + 1, 0].axis("off")
            for k in range(n):
                axes[2 * i, k + 1].imshow(a["future"][j, k])
                axes[2 * i, k + 1].set_title(f"real t+{k + 1}", fontsize=7)
                axes[2 * i + 1, k + 1].imshow(a["foresight"][j, k])
                axes[2 * i + 1, k + 1].set_title(f"imagined t+{k + 1}", fontsize=7)
        for ax in axes.flat:
            ax.set_xticks([])
            ax.set_yticks([])
        fig.suptitle(f"{name}: imagined (conditioned on the recorded path) vs real future frames", fontsize=9)
        fig.tight_layout()
        p = pdir / "foresight.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        made.append(p)

    # Trajectories over the occupancy map.
    main = [r for r in runs if r["kind"] in ("main", "replay")]
    if main:
        ep_file = run_args.get("episodes") or str(DEFAULT_EPISODES)
        try:
            eps = {e.id: e for e in load_episodes(ep_file)}
        except Exception:  # a missing episode file only costs the map background
            eps = {}
        modes_run = [r["mode"] for r in main if r["mode"] != "replay"]
        main_mode = "closed_loop" if "closed_loop" in modes_run else (modes_run[0] if modes_run else "replay")
        ids = []
        for g in GROUPS:
            ids += [e["id"] for e in main[0]["episodes"] if e["group"] == g][:2]
        if ids:
            fig, axes = plt.subplots(1, len(ids), figsize=(4.2 * len(ids), 4.2), squeeze=False)
            for ax, eid in zip(axes[0], ids):
                ep = eps.get(eid)
                lo = hi = None
                if ep is not None and ep.family is not None:
                    from navwm.eval.rollout import scene_and_renderer

                    grid = scene_and_renderer(ep.family, int(ep.scene_seed))[0].occupancy
                    gy, gx = grid.occupied.shape
                    ext = [grid.origin[0], grid.origin[0] + gx * grid.resolution, grid.origin[1], grid.origin[1] + gy * grid.resolution]
                    ax.imshow(grid.occupied, origin="lower", extent=ext, cmap="Greys", alpha=0.6)
                first = next(e for e in main[0]["episodes"] if e["id"] == eid)
                gt = np.asarray(first["gt"])
                ax.plot(gt[:, 0], gt[:, 1], "k--", lw=2, label="recorded")
                shown = [r for r in main if r["mode"] == main_mode]
                for r in shown:
                    e = next((e for e in r["episodes"] if e["id"] == eid), None)
                    if e is None or r["policy"] == "replay":
                        continue
                    pth = np.asarray(e["path"])
                    ax.plot(pth[:, 0], pth[:, 1], lw=1.2, label=f"{r['checkpoint']} {r['policy']}" + (" (success)" if e["success"] else ""))
                ax.add_patch(plt.Circle(gt[-1, :2], 0.5, color="r", fill=False, lw=1.5, label="goal, 0.5 m"))
                ax.plot(*gt[0, :2], "ko", label="start")
                pts = np.concatenate([gt[:, :2]] + [np.asarray(e["path"])[:, :2] for r in main for e in r["episodes"] if e["id"] == eid])
                lo, hi = pts.min(0) - 2.0, pts.max(0) + 2.0
                ax.set_xlim(lo[0], hi[0])
                ax.set_ylim(lo[1], hi[1])
                ax.set_aspect("equal")
                ax.set_title(f"{eid} ({first['group']}, {main_mode})", fontsize=7)
                ax.legend(fontsize=5, loc="best")
            fig.tight_layout()
            p = pdir / "trajectories.png"
            fig.savefig(p, dpi=90)
            plt.close(fig)
            made.append(p)

    # SR (and offline ATE) vs K.
    if sr_k or ksw:
        fig, axes = plt.subplots(1, 2, figsize=(8, 3.2))
        for n, d in sr_k.items():
            ks = sorted(d)
            axes[0].plot(ks, [d[k] for k in ks], "o-", label=n)
        axes[0].set_xlabel("K (top-k candidates)")
        axes[0].set_ylabel("SR, seen episodes")
        axes[0].set_ylim(-0.05, 1.05)
        for n, d in ksw.items():
            ks = sorted(map(int, d))
            axes[1].plot(ks, [d[k]["ate"] if k in d else d[str(k)]["ate"] for k in ks], "o-", label=n)
        axes[1].set_xlabel("K (top-k candidates)")
        axes[1].set_ylabel("planner ATE offline")
        for ax in axes:
            if ax.lines:
                ax.legend(fontsize=7)
        fig.tight_layout()
        p = pdir / "k_sweep.png"
        fig.savefig(p, dpi=90)
        plt.close(fig)
        made.append(p)
    return made


# ---------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="navwm-eval", description="Run the NavWM evaluation suite and write a report folder.")
    p.add_argument("--ckpt", action="append", default=[], help="name=checkpoint folder (repeat)")
    p.add_argument("--data", default="data/benchmark", help="GNM root")
    p.add_argument("--episodes", default=str(DEFAULT_EPISODES), help="episode list (navwm.eval.episodes)")
    p.add_argument("--out", required=True, help="report folder")
    p.add_argument("--max-samples", type=int, default=64, help="offline samples per family group's test split")
    p.add_argument("--offline-groups", default="seen,unseen", help="family groups of the offline evaluation (seen, unseen)")
    p.add_argument("--planner-wm", default=None, help="NAME or NAME=PATH: the world model that imagines and scores (offline) the "
                                                        "candidates of checkpoints without one")
    p.add_argument("--max-episodes", type=int, default=None, help="episodes per group (seen / unseen); default all")
    p.add_argument("--modes", default="imagined,closed_loop", help=f"rollout modes, comma-separated, from {MODES[:2]}")
    p.add_argument("--policies", default="sample,foresight,cem", help="policies: sample, intent, foresight, cem")
    p.add_argument("--replay", action="store_true", help="also run the recorded-path replay (oracle check)")
    p.add_argument("--topological", action="store_true",
                   help="also run the closed loop in the topological mode (subgoal graph along the route; needs the checkpoint's critic/)")
    p.add_argument("--expert", action="store_true", help="also run the privileged expert (A* with the map) in the closed loop: the ceiling")
    p.add_argument("--scorer", default=DEFAULT_SCORER, choices=IMAGINING_SCORERS + ("goal",), help="foresight scorer of the main runs (goal: the goal head steers, nothing imagined)")
    p.add_argument("--compare-scorers", default="", help="scorers to compare in seen rollouts of the first planning checkpoint")
    p.add_argument("--memory", default=None, type=_memory, metavar="PARTS",
                   help="what the foresight planner remembers between decisions (navwm.eval.memory), comma-separated from "
                        "goal (odometry-fused goal tracking), bumps (contact memory), escape (turn in place when every candidate is blocked), "
                        "explore (a penalty on returning to visited places), map (the goal term measures the geodesic distance "
                        "around the obstacles seen so far), or chosen (navwm.eval.planner.CHOSEN_MEMORY); default off")
    p.add_argument("--arrival", default=None, type=_arrival, metavar="MIN_SSIM,MIN_GAIN",
                   help="the foresight planner's goal-approach rule (navwm.eval.planner.ArrivalRule), e.g. 0.45,0.1; default off")
    p.add_argument("--primitives", default=(), type=_primitives, metavar="V:W,...",
                   help="motion primitives that compete beside the proposals (navwm.eval.planner.PlannerConfig.primitives): "
                        "forward step V spacing units and turn W rad per step, held for the horizon, e.g. 0:0.6,0:-0.6,0.6:0.5,0.6:-0.5; default none")
    p.add_argument("--steer", default=(), type=_steer, metavar="DEG,...",
                   help="steered copies of the most probable proposal that compete beside the proposals, rotated about the robot "
                        "by -DEG and +DEG for each DEG and keeping its probability (navwm.eval.planner.PlannerConfig.steer), "
                        "e.g. 4,8 for -8,-4,+4,+8 degrees; default none")
    p.add_argument("--goal-measure", default="end", choices=GOAL_MEASURES,
                   help="how the goal term measures a candidate (navwm.eval.scorers, goal): end (its last waypoint, the default) "
                        "or path (its closest approach while the goal estimate lies within the candidates' reach)")
    p.add_argument("--approach-radius", type=_approach_radius, default=0.0, metavar="M",
                   help="metres: within this distance of the goal estimate the foresight planner executes one waypoint per decision "
                        "(navwm.eval.planner.PlannerConfig.approach_radius); default 0 (off)")
    p.add_argument("--near-goal", type=_near_goal, default=0.0, metavar="M",
                   help="metres: within this distance of the goal estimate the foresight scorer drops its intent term and the goal "
                        "term picks the approach (navwm.eval.planner.PlannerConfig.near_goal); default 0 (off)")
    p.add_argument("--near-progress", type=_near_progress, default=None, metavar="W",
                   help="with --near-goal: the foresight scorer's progress weight within that radius "
                        "(navwm.eval.planner.PlannerConfig.near_progress); default: the checkpoint's weight")
    p.add_argument("--seek-goal", type=_seek_goal, default=0.0, metavar="M",
                   help="metres: within this distance of the goal estimate an arc from the robot through it competes beside the "
                        "proposals (navwm.eval.planner.PlannerConfig.seek_goal); default 0 (off)")
    p.add_argument("--goal-verifier", action="store_true",
                   help="the foresight planner reads near goals with the checkpoint's goal verifier too (its goal_verifier/, "
                        "navwm.eval.planner.PlannerConfig.verify_goal); default off")
    p.add_argument("--chosen-loop", action="store_true",
                   help=f"the closed loop's chosen approach settings (navwm.eval.planner.CHOSEN_LOOP: --near-goal {CHOSEN_LOOP['near_goal']:g} "
                        f"--seek-goal {CHOSEN_LOOP['seek_goal']:g}{' --goal-verifier' if CHOSEN_LOOP['verify_goal'] else ''}, chosen on the "
                        "fresh validation sets); not with those flags")
    p.add_argument("--k-values", default="", help="top-k values for the SR-vs-K sweep (seen rollouts), e.g. 1,2,4,8")
    p.add_argument("--execute", type=int, default=1, help="waypoints executed per decision")
    p.add_argument("--budget-factor", type=float, default=1.5, help="step budget = ceil(factor x episode length)")
    p.add_argument("--steps", type=int, default=None, help="Euler steps of the world model (default: checkpoint)")
    p.add_argument("--cem-samples", type=int, default=32)
    p.add_argument("--cem-iterations", type=int, default=3)
    p.add_argument("--cem-scorer", default=None, choices=("latent", "ssim", "psnr"),
                   help="CEM's scorer (it has no intent prior; default: --scorer if CEM can use it, else latent)")
    p.add_argument("--lpips", default=None, help="LPIPS TorchScript weights (else reported n/a)")
    p.add_argument("--dreamsim", default=None, help="DreamSim TorchScript weights (else reported n/a)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: default)")
    p.add_argument("--precision", default="float32", choices=("float32", "bfloat16"),
                   help="network precision (bfloat16: autocast on CPU matrix units; geometry and outputs stay float32)")
    p.add_argument("--rescore", action="store_true", help="only rebuild the report from the files under --out")
    return p


def _memory(text: str):
    """--memory PARTS -> MemoryConfig (None for ''; 'chosen': navwm.eval.planner.CHOSEN_MEMORY), checked while the
    arguments are parsed."""
    from navwm.eval.memory import MemoryConfig

    try:
        return MemoryConfig.from_parts(CHOSEN_MEMORY if text.strip() == "chosen" else text)
    except ValueError as e:
        raise argparse.ArgumentTypeError(str(e)) from None


def _primitives(text: str) -> tuple[tuple[float, float], ...]:
    """--primitives V:W,... -> ((V, W), ...) (() for ''), checked while the arguments are parsed."""
    from navwm.eval.planner import PlannerConfig

    try:
        prims = tuple(tuple(float(x) for x in item.split(":")) for item in text.split(",") if item.strip())
        if any(len(p) != 2 for p in prims):
            raise ValueError("each primitive is V:W")
        PlannerConfig(primitives=prims)  # the ranges
        return prims
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"takes V:W,... (forward step spacing units : turn rad per step), got {text!r} ({e})") from e


def _steer(text: str) -> tuple[float, ...]:
    """--steer DEG,... -> (-DEG_n, ..., -DEG_1, DEG_1, ..., DEG_n) (() for ''): each magnitude both ways
    (a leading minus would read as a flag), checked while the arguments are parsed."""
    try:
        mags = sorted({abs(float(x)) for x in text.split(",") if x.strip()})
        return PlannerConfig(steer=tuple(-d for d in reversed(mags)) + tuple(mags)).steer
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"takes DEG,... (rotation magnitudes in (0, 45] degrees), got {text!r} ({e})") from e


def _planner_tag(planner: PlannerConfig, memory) -> str:
    """The rollout file name's suffix of a foresight run's settings that differ from the defaults."""
    tag = f"__mem-{memory.describe()}" if memory is not None else ""
    tag += f"__prim{len(planner.primitives)}" if planner.primitives else ""
    tag += f"__steer{len(planner.steer)}" if planner.steer else ""
    tag += f"__goal-{planner.goal_measure}" if planner.goal_measure != "end" else ""
    tag += f"__near{planner.near_goal:g}" if planner.near_goal > 0 else ""
    tag += f"__nearprog{planner.near_progress:g}" if planner.near_goal > 0 and planner.near_progress is not None else ""
    tag += "__verifier" if planner.verify_goal else ""
    tag += f"__seek{planner.seek_goal:g}" if planner.seek_goal > 0 else ""
    return tag + (f"__appr{planner.approach_radius:g}" if planner.approach_radius > 0 else "")


def _planner_record(planner: PlannerConfig | None) -> dict:
    """A rollout file's record of the foresight planner's settings (None: not a foresight run)."""
    if planner is None:
        return {"primitives": [], "steer": [], "goal_measure": None, "approach_radius": None, "near_goal": None, "near_progress": None,
                "verify_goal": None, "seek_goal": None}
    return {"primitives": [list(q) for q in planner.primitives], "steer": list(planner.steer), "goal_measure": planner.goal_measure,
            "approach_radius": planner.approach_radius, "near_goal": planner.near_goal, "near_progress": planner.near_progress,
            "verify_goal": planner.verify_goal, "seek_goal": planner.seek_goal}


def _near_goal(text: str) -> float:
    """--near-goal M -> metres, checked while the arguments are parsed."""
    try:
        return PlannerConfig(near_goal=float(text)).near_goal
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--near-goal {text!r}: {e}") from None


def _near_progress(text: str) -> float:
    """--near-progress W -> the weight, checked while the arguments are parsed."""
    try:
        return PlannerConfig(near_progress=float(text)).near_progress
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--near-progress {text!r}: {e}") from None


def _seek_goal(text: str) -> float:
    """--seek-goal M -> metres, checked while the arguments are parsed."""
    try:
        return PlannerConfig(seek_goal=float(text)).seek_goal
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--seek-goal {text!r}: {e}") from None


def _approach_radius(text: str) -> float:
    """--approach-radius M -> metres, checked while the arguments are parsed."""
    try:
        return PlannerConfig(approach_radius=float(text)).approach_radius
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"--approach-radius {text!r}: {e}") from None


def _arrival(text: str):
    """--arrival MIN_SSIM,MIN_GAIN -> ArrivalRule, checked while the arguments are parsed."""
    from navwm.eval.planner import ArrivalRule

    try:
        lo, gain = (float(x) for x in text.split(","))
        return ArrivalRule(lo, gain)
    except ValueError as e:
        raise argparse.ArgumentTypeError(f"takes MIN_SSIM,MIN_GAIN (e.g. 0.45,0.1), got {text!r} ({e})") from e


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    for g in (g for g in args.offline_groups.split(",") if g):
        if g not in GROUPS:
            raise SystemExit(f"navwm-eval: unknown offline group {g!r} (choose from {GROUPS})")
    for m in (m for m in args.modes.split(",") if m):
        if m not in MODES[:2]:
            raise SystemExit(f"navwm-eval: unknown mode {m!r} (choose from {MODES[:2]}; --replay adds the replay)")
    for s in (s for s in args.compare_scorers.split(",") if s):
        if s not in IMAGINING_SCORERS:
            raise SystemExit(f"navwm-eval: unknown scorer {s!r} in --compare-scorers (choose from {IMAGINING_SCORERS})")
    if args.chosen_loop:
        given = [f for f, v in (("--near-goal", args.near_goal), ("--seek-goal", args.seek_goal), ("--goal-verifier", args.goal_verifier)) if v]
        if given:
            raise SystemExit(f"navwm-eval: --chosen-loop sets {', '.join(given)} itself (navwm.eval.planner.CHOSEN_LOOP); give one or the other")
        args.near_goal, args.seek_goal, args.goal_verifier = CHOSEN_LOOP["near_goal"], CHOSEN_LOOP["seek_goal"], CHOSEN_LOOP["verify_goal"]
    from navwm.data.gnm import GNMFormatError
    from navwm.eval.episodes import EpisodeError
    from navwm.model.navwm import CheckpointError

    try:
        if not args.rescore:
            if not args.ckpt and not args.expert:
                raise SystemExit("navwm-eval: give at least one --ckpt name=path (or --expert, or --rescore)")
            if any(m for m in args.modes.split(",") if m) or args.expert:
                load_episodes(args.episodes)  # a bad episode list fails now, not after the offline pass
            run_suite(args)
        report = build_report(args.out, args.lpips, args.dreamsim)
    except (GNMFormatError, CheckpointError, EpisodeError, FileNotFoundError) as e:
        # A missing or malformed input (data root, checkpoint, episode list): one line, not a traceback.
        print(f"navwm-eval: error: {e}", file=sys.stderr)
        return 2
    print(f"navwm-eval: report -> {report}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
