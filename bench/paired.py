"""Is a closed-loop difference more than chance? Two runs on the same episodes, paired (issue 14)

    python bench/paired.py BASE.json NEW.json [NEW2.json ...]

Reads closed-loop results of the same episode list: `navwm-eval` rollout files (rollouts/*.json) or
`bench/goal_oracle.py --json` files (each of their readings is a run; name one with FILE:READING). Per
group it prints the successes of each run, the episodes NEW wins that BASE lost (+) and the reverse
(-), and the exact two-sided sign-test p-value of that split: at 40-50 episodes a run differs from
another by +-3-4 successes by chance alone (docs/history.md, the sixteenth and seventeenth stops), and
the sign test on the discordant episodes says whether a gain is more than that.
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path


def load_run(spec: str) -> dict[str, tuple[str, bool]]:
    """{episode id: (group, success)} of a rollout file or of one reading of a goal_oracle file
    (FILE or FILE:READING; a goal_oracle file with one reading needs no name)."""
    path, _, reading = spec.partition(":") if not Path(spec).is_file() else (spec, "", "")
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError) as e:
        raise ValueError(f"{path}: not a readable JSON file ({e})") from None
    if isinstance(d, dict) and "runs" in d and isinstance(d["runs"], dict):  # goal_oracle
        runs = d["runs"]
        if not reading:
            if len(runs) != 1:
                raise ValueError(f"{path}: holds readings {sorted(runs)}; name one as {path}:READING")
            reading = next(iter(runs))
        if reading not in runs:
            raise ValueError(f"{path}: no reading {reading!r} (it holds {sorted(runs)})")
        group = d.get("group", "seen")
        return {e["id"]: (group, bool(e["success"])) for e in runs[reading]["episodes"]}
    if isinstance(d, dict) and isinstance(d.get("episodes"), list):  # navwm-eval rollouts
        return {e["id"]: (e.get("group", "seen"), bool(e["success"])) for e in d["episodes"]}
    raise ValueError(f"{path}: neither a navwm-eval rollout file nor a bench/goal_oracle.py --json file")


def sign_test(wins: int, losses: int) -> float:
    """Exact two-sided sign-test p-value of `wins` against `losses` discordant pairs (1 for none)."""
    n = wins + losses
    if n == 0:
        return 1.0
    k = min(wins, losses)
    tail = sum(math.comb(n, i) for i in range(k + 1)) / 2.0**n
    return min(1.0, 2.0 * tail)


def compare(base: dict, new: dict) -> dict[str, dict]:
    """Per group of the episodes both runs hold: their successes, wins (+), losses (-), the p-value."""
    common = sorted(set(base) & set(new))
    if not common:
        raise ValueError("the two runs share no episode")
    out = {}
    for g in sorted({base[k][0] for k in common}):
        ks = [k for k in common if base[k][0] == g]
        wins = sum(new[k][1] and not base[k][1] for k in ks)
        losses = sum(base[k][1] and not new[k][1] for k in ks)
        out[g] = {"episodes": len(ks), "base": sum(base[k][1] for k in ks), "new": sum(new[k][1] for k in ks), "wins": wins, "losses": losses,
                  "p": sign_test(wins, losses)}  # fmt: skip
    return out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("base")
    p.add_argument("new", nargs="+")
    a = p.parse_args()
    try:
        base = load_run(a.base)
        for spec in a.new:
            for g, s in compare(base, load_run(spec)).items():
                print(f"{spec} against {a.base} ({g}, {s['episodes']} episodes): {s['new']} against {s['base']}, "
                      f"+{s['wins']} / -{s['losses']}, sign test p = {s['p']:.3f}")  # fmt: skip
    except ValueError as e:
        raise SystemExit(f"bench/paired.py: error: {e}") from None


if __name__ == "__main__":
    main()
