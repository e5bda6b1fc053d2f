"""The explorer's decision, staged (issue 15): click -> the chosen candidate's frames, and -> all frames.

    python bench/decision.py [--checkpoint checkpoints/navwm] [--data data/benchmark] [--threads 2]
                             [--repeats 9] [--scorers latent_intent,foresight] [--precision float32]

`navwm.explore.decide` as the Plan tab calls it (the observation encoded when it is selected, world
reasoning after the chosen candidate is out), on real test frames of the benchmark (goal 20 frames
ahead; random images without the data), two orders alternating run by run in one process:

    staged   the frames the scorer reads first (`navwm.eval.scorers.frames_read`), the chosen
             candidate's other frames next, the rest after it is handed over (the default)
    all      all K x N frames imagined before the choice (the order before; `imagine_all_first`)

Both give the same decision and frames (tests/test_explore.py). Prints the medians of each and the
ratio staged / all; bench/app.py measures the same through the browser. Then the closed loop's
planner, `navwm.eval.planner.plan` with `PlannerConfig.imagine` "scored" (only what the scorer
reads, nothing decoded) against "all" (every frame imagined and decoded), alternating likewise:
the same pick (tests/test_planner.py), the time one closed-loop decision takes.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import numpy as np
import torch

from navwm.eval import planner as planning
from navwm.explore import Settings, decide, encode_decision
from navwm.inference import Predictor, default_precision, kept_casts


def frames(data: Path, size: int, count: int) -> list[np.ndarray]:
    """`count` consecutive frames of the first office test trajectory (random images without the data)."""
    import cv2

    split = data / "data_splits" / "navwm_office" / "test" / "traj_names.txt"
    if split.exists():
        traj = data / "navwm_office" / split.read_text().split()[0]
        out = [cv2.cvtColor(cv2.imread(str(traj / f"{i}.jpg")), cv2.COLOR_BGR2RGB) for i in range(count) if (traj / f"{i}.jpg").exists()]
        if len(out) == count:
            return out
    print(f"no benchmark test frames under {data}: random images")
    return list(np.random.default_rng(0).integers(0, 255, (count, size, size, 3), dtype=np.uint8))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", default="checkpoints/navwm")
    p.add_argument("--data", default="data/benchmark")
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--repeats", type=int, default=9)
    p.add_argument("--scorers", default="latent_intent,foresight")
    p.add_argument("--precision", default=None, choices=("float32", "bfloat16"), help="default: the CPU's (navwm.inference.default_precision)")
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    prec = a.precision or default_precision()
    pred = Predictor.from_pretrained(a.checkpoint, precision=prec)
    m, s = pred.cfg.frames.context, pred.cfg.frames.image_size
    fr = frames(Path(a.data), s, a.repeats + m + 22)
    print(f"{a.checkpoint}: torch {torch.__version__}, {a.threads} threads, {prec}, medians of {a.repeats} decisions per order (after one warm-up)")
    report = {}
    with kept_casts():
        for scorer in a.scorers.split(","):
            st = Settings(policy="foresight", scorer=scorer)
            times = {"staged": ([], []), "all": ([], [])}
            for rep in range(a.repeats + 1):
                ctx, obs, goal = np.stack(fr[rep : rep + m]), fr[rep + m], fr[rep + m + 20]
                enc = encode_decision(pred, ctx, obs, goal)  # the app encodes when the observation is selected
                for order in (("staged", "all") if rep % 2 else ("all", "staged")):
                    seen = []
                    t0 = time.perf_counter()
                    decide(pred, ctx, obs, goal, st, encoded=enc, late_reasoning=True, imagine_all_first=order == "all",
                           on_chosen=lambda d: seen.append(time.perf_counter() - t0))  # fmt: skip
                    total = time.perf_counter() - t0
                    if rep:  # the first decision warms up
                        times[order][0].append(1e3 * seen[0])
                        times[order][1].append(1e3 * total)
            med = {o: (statistics.median(c), statistics.median(t)) for o, (c, t) in times.items()}
            report[scorer] = med
            print(f"{scorer:14s} chosen frames: staged {med['staged'][0]:.0f} ms, all first {med['all'][0]:.0f} ms "
                  f"(x{med['staged'][0] / med['all'][0]:.2f});  all frames: staged {med['staged'][1]:.0f} ms, "
                  f"all first {med['all'][1]:.0f} ms (x{med['staged'][1] / med['all'][1]:.2f})")  # fmt: skip
        for scorer in a.scorers.split(","):
            times = {"scored": [], "all": []}
            for rep in range(a.repeats + 1):
                ctx, obs, goal = np.stack(fr[rep : rep + m]), fr[rep + m], fr[rep + m + 20]
                enc = pred.encode(ctx, obs, goal)  # a rollout encodes each observation once
                for mode in (("scored", "all") if rep % 2 else ("all", "scored")):
                    t0 = time.perf_counter()
                    planning.plan(pred, ctx, obs, goal, None, planning.PlannerConfig(scorer=scorer, imagine=mode), encoded=enc)
                    if rep:
                        times[mode].append(1e3 * (time.perf_counter() - t0))
            med = {o: statistics.median(t) for o, t in times.items()}
            report[f"plan/{scorer}"] = med
            print(f"{scorer:14s} closed-loop decision (plan, encoded): scored {med['scored']:.0f} ms, all {med['all']:.0f} ms (x{med['scored'] / med['all']:.2f})")
    print(json.dumps({k: ({o: [round(x, 1) for x in v] if isinstance(v, tuple) else round(v, 1) for o, v in r.items()}) for k, r in report.items()}))


if __name__ == "__main__":
    main()
