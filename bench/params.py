"""Parameter counts per part for every preset; `paper` (~1.5B) is built on the meta device.

    python bench/params.py
"""

import torch

from navwm.model.config import preset
from navwm.model.navwm import NavWM, count_parameters


def main() -> None:
    for name in ("tiny", "default", "paper"):
        with torch.device("meta" if name == "paper" else "cpu"):
            model = NavWM(preset(name))
        counts = count_parameters(model)
        parts = ", ".join(f"{k} {v / 1e6:.3f}M" for k, v in counts.items() if k != "total")
        print(f"{name:8s} total {counts['total'] / 1e6:9.3f}M  ({parts})")


if __name__ == "__main__":
    main()
