"""The NavWM training loop: one process on a CPU, or many through `torchrun` (DDP), no code change.

    stage 1   all heads jointly, CDiT teacher-forced, goal masking (in the data), eq. 8 weighting
    stage 2   backbone and trajectory/reasoning heads frozen; CDiT fine-tuned on predicted trajectories

AdamW with the paper's warm-up + cosine schedule (navwm.train.schedule), gradient clipping, EMA
weights, a tqdm bar and a metrics CSV on rank 0, and resumable checkpoints: `run_dir/last/` holds
the weights, the EMA, the optimizer state, the step and the RNG state, written by
`navwm.io.atomic_directory`. The final EMA model is exported as a NavWM checkpoint folder
(`run_dir/final`).

Crash safety (a kill -9 at any instruction): on start, rank 0 finishes or undoes an interrupted
folder swap and removes temporary folders (`navwm.io.recover_parent`), resumes from the newest
committed `last/` (an incomplete one is an error, never a silent restart from step 0), cuts the
metrics CSV back to that step (rows logged after the checkpoint, and a half-written last line, go),
and writes a `--snapshot-at` snapshot of that step if the kill lost it. Snapshots are exported
before the checkpoint of their step, so a kill inside one always replays that step.

Data order and all per-sample randomness (goal choice and masking, flow-matching noise, time and
target frame) are functions of (seed, step, sample index) and never of the rank, so a run on R
ranks with local batch b takes exactly the optimisation steps of one process with batch R*b.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
import subprocess
import time
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Protocol

import numpy as np
import torch
import torch.distributed as dist
from safetensors.torch import load_file, save_file
from torch import nn
from tqdm import tqdm

from navwm.io import atomic_directory, atomic_write_lines, recover_parent
from navwm.model.navwm import NavWM
from navwm.train.schedule import paper_lr

METRIC_COLUMNS = (
    "step", "lr", "total", "visual", "action", "reason", "anchor", "traj", "depth_si", "semantic",
    "log_var/visual", "log_var/action", "log_var/reason", "grad_norm", "samples_per_s",
)


class BatchSource(Protocol):
    """What the trainer needs from a dataset (navwm.train.data.LatentNavDataset implements it)."""

    def __len__(self) -> int: ...

    def batch(self, indices: np.ndarray, epoch: int) -> dict[str, torch.Tensor]: ...


@dataclass
class TrainConfig:
    run_dir: str
    stage: int = 1
    steps: int = 1000  # total optimisation steps of this stage
    batch_size: int = 32  # GLOBAL batch, split evenly over ranks
    lr: float = 5e-4  # peak
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    ema_decay: float = 0.999
    log_every: int = 10
    ckpt_every: int = 200
    seed: int = 0
    stop_after: int | None = None  # stop (with a checkpoint) once this many steps are done in total
    snapshot_at: tuple[int, ...] = ()  # also export the EMA weights as run_dir/step<n> at these steps
    # "bfloat16": forward and loss under a bfloat16 autocast (CPU matrix units); weights, gradients,
    # the optimiser and the EMA stay float32 (bench/precision.py measures speed and loss curves).
    precision: str = "float32"
    # torch.compile of the forward (inductor's fused C++ kernels on CPU): a one-off compile of minutes
    # at the first step, then a faster step (bench/train_step.py; docs/results.md for the loss curves).
    compile: bool = False

    def __post_init__(self):
        if self.stage not in (1, 2):
            raise ValueError(f"stage must be 1 or 2, got {self.stage}")
        self.snapshot_at = tuple(int(n) for n in self.snapshot_at)
        if any(n < 1 or n > self.steps for n in self.snapshot_at):
            raise ValueError(f"snapshot_at steps must lie in [1, steps={self.steps}], got {self.snapshot_at}")
        for name in ("steps", "batch_size", "log_every", "ckpt_every"):
            if getattr(self, name) < 1:
                raise ValueError(f"{name} must be >= 1, got {getattr(self, name)}")
        if not 0.0 <= self.ema_decay < 1.0:
            raise ValueError(f"ema_decay must lie in [0, 1), got {self.ema_decay}")
        if self.precision not in ("float32", "bfloat16"):
            raise ValueError(f"precision must be float32 or bfloat16, got {self.precision!r}")


# --------------------------------------------------------------------------- distributed helpers
def init_distributed() -> tuple[int, int, torch.device]:
    """(rank, world_size, device) from torchrun's environment; gloo on CPU, nccl on CUDA."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    rank = int(os.environ.get("RANK", "0"))
    local = int(os.environ.get("LOCAL_RANK", "0"))
    if torch.cuda.is_available():
        torch.cuda.set_device(local)
        device = torch.device("cuda", local)
    else:
        device = torch.device("cpu")
    if world > 1 and not dist.is_initialized():
        dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
    return rank, world, device


def global_batch_indices(n: int, step: int, batch_size: int, seed: int) -> tuple[np.ndarray, int]:
    """Sample indices (batch_size,) of global step `step` and its epoch: a fresh permutation per epoch."""
    per_epoch = max(1, n // batch_size)
    epoch, offset = divmod(step, per_epoch)
    perm = np.random.default_rng((seed, epoch)).permutation(n)
    if n >= batch_size:
        return perm[offset * batch_size : (offset + 1) * batch_size], epoch
    return np.resize(perm, batch_size), epoch  # tiny datasets (tests): wrap around


def git_commit() -> str:
    """HEAD of the checkout this code runs from, with "+dirty" when the package's tracked files
    differ from it (the weights then come from code no commit holds); "unknown" outside git."""
    here = Path(__file__).parent
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True, cwd=here).stdout.strip()
        status = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", str(here.parent)],
                                capture_output=True, text=True, check=True, cwd=here).stdout  # fmt: skip
    except Exception:
        return "unknown"
    return head + ("+dirty" if status.strip() else "")


# --------------------------------------------------------------------------- checkpoint I/O
CHECKPOINT_FILES = ("model.safetensors", "ema.safetensors", "state.pt", "config.json")


def recover_run(run_dir: str | os.PathLike) -> list[str]:
    """Repair a run folder after a kill (rank 0, before reading it): finish or undo interrupted
    folder swaps of last/, snapshots and final/, and remove temporary files; one line per action."""
    return recover_parent(run_dir)


def has_checkpoint(run_dir: str | os.PathLike) -> bool:
    """Whether a run folder holds a checkpoint to resume, committed or in the middle of its swap."""
    run_dir = Path(run_dir)
    return any((run_dir / n).is_dir() for n in ("last", ".last.new", ".last.old"))


def _state(model: nn.Module) -> dict[str, torch.Tensor]:
    return {k: v.detach().contiguous().cpu().clone() for k, v in model.state_dict().items()}


class Trainer:
    def __init__(self, model: NavWM, source: BatchSource, config: TrainConfig, init: dict | None = None):
        """`init`: what a stage-2 run started from (path, step, git commit of that checkpoint); the
        export carries it, so a stage-2 checkpoint still names the commit stage 1 was trained at."""
        self.cfg = config
        self.init = init
        self.rank, self.world, self.device = init_distributed()
        if config.batch_size % self.world:
            raise ValueError(f"global batch {config.batch_size} is not divisible by {self.world} ranks")
        self.model = model.to(self.device)
        self.source = source
        self.run_dir = Path(config.run_dir)
        if config.stage == 2:
            # Paper 3.6: freeze the SSM backbone and the proposal heads; only the CDiT (and its
            # uncertainty weight) learns, conditioned on predicted trajectories.
            if model.world_model is None:
                raise ValueError("stage 2 fine-tunes the world model, but this config has none")
            for name, p in model.named_parameters():
                p.requires_grad_(name.startswith("world_model.") or name.startswith("uncertainty."))
        params = [p for p in model.parameters() if p.requires_grad]
        decay = [p for p in params if p.ndim >= 2]
        no_decay = [p for p in params if p.ndim < 2]
        # The fused AdamW kernel: one pass over all tensors instead of a loop of small ops (measured with
        # bench/train_step.py: the float32 step 2329 -> 2004 ms, the bfloat16 step 2042 -> 1588 ms).
        self.opt = torch.optim.AdamW(
            [{"params": decay, "weight_decay": config.weight_decay}, {"params": no_decay, "weight_decay": 0.0}], lr=config.lr, betas=(0.9, 0.99),
            fused=self.device.type in ("cpu", "cuda"),
        )
        self.ddp = (
            nn.parallel.DistributedDataParallel(model, device_ids=[self.device.index] if self.device.type == "cuda" else None)
            if self.world > 1
            else model
        )
        self.forward = torch.compile(self.ddp) if config.compile else self.ddp  # the same weights either way
        self.ema = _state(model)
        # Only trained parameters are averaged: a frozen weight must stay bit-identical.
        self._ema_keys = [n for n, p in model.named_parameters() if p.requires_grad]
        self.step = 0
        self.last_logs: dict[str, float] = {}
        # The commit each training segment (first start, every resume) ran at: the export records the
        # commit training started at, not the one it happened to end at.
        self.git_segments: list[str] = []
        self._resume()
        self.git_segments.append(git_commit())

    # ------------------------------------------------------------------ state
    def _resume(self) -> None:
        if self.rank == 0:
            for line in recover_run(self.run_dir):
                print(f"navwm-train: {self.run_dir}: {line}", flush=True)
        if self.world > 1:
            dist.barrier()  # the other ranks read last/ only once rank 0 has repaired it
        last = self.run_dir / "last"
        if not last.exists():
            dropped = self._truncate_metrics(0)
            if dropped and self.rank == 0:
                print(f"navwm-train: {self.run_dir}: no checkpoint was completed yet: starting at step 0 "
                      f"(dropped {dropped} metric rows logged before the first checkpoint)", flush=True)  # fmt: skip
            return
        missing = [f for f in CHECKPOINT_FILES if not (last / f).is_file()]
        if missing:
            raise RuntimeError(f"{last}: incomplete checkpoint (missing {', '.join(missing)}); refusing to restart "
                               "from step 0 over it: move the folder away to start afresh")  # fmt: skip
        self.model.load_state_dict(load_file(str(last / "model.safetensors")), strict=True)
        self.ema = load_file(str(last / "ema.safetensors"))
        state = torch.load(last / "state.pt", weights_only=True)  # tensors / numbers only
        self.opt.load_state_dict(state["optimizer"])
        self.step = int(state["step"])
        self.git_segments = list(state.get("git_segments", ["unknown"]))  # runs saved before this field: unknown
        torch.set_rng_state(state["torch_rng"])
        self._truncate_metrics(self.step)
        if self.rank == 0:
            print(f"navwm-train: {self.run_dir}: resuming at step {self.step} from {last}", flush=True)

    def save_last(self) -> None:
        if self.rank != 0:
            return

        def write(tmp: Path) -> None:
            save_file(_state(self.model), str(tmp / "model.safetensors"))
            save_file({k: v.contiguous() for k, v in self.ema.items()}, str(tmp / "ema.safetensors"))
            torch.save({"optimizer": self.opt.state_dict(), "step": self.step, "torch_rng": torch.get_rng_state(),
                        "git_segments": self.git_segments}, tmp / "state.pt")  # fmt: skip
            (tmp / "config.json").write_text(self.model.config.to_json())

        atomic_directory(self.run_dir / "last", write)

    def export(self, name: str = "final") -> Path:
        """The EMA weights as a NavWM checkpoint folder `run_dir/<name>` (rank 0 only)."""
        out = self.run_dir / name
        if self.rank != 0:
            return out
        live = _state(self.model)
        self.model.load_state_dict(self.ema, strict=True)
        try:
            extra = {"train": asdict(self.cfg), "step": self.step, "git_commit": self.git_segments[0], "final_losses": self.last_logs}
            if len(self.git_segments) > 1:
                extra["git_commits"] = self.git_segments  # resumed: the commit of every segment, in order
            if self.init is not None:
                extra["init"] = self.init
            self.model.save_pretrained(out, extra=extra)
        finally:
            self.model.load_state_dict(live, strict=True)
        return out

    def _restore_snapshots(self) -> None:
        """Export a `snapshot_at` snapshot of the resumed step that a kill lost (runs that exported
        it after their checkpoint); the EMA just loaded is exactly that step's. An older lost
        snapshot cannot be rebuilt: say so."""
        for n in self.cfg.snapshot_at:
            if n <= self.step and not (self.run_dir / f"step{n}").is_dir():
                if n == self.step:
                    print(f"navwm-train: {self.run_dir}: snapshot step{n} was lost: writing it again", flush=True)
                    self.export(f"step{n}")
                else:
                    print(f"navwm-train: WARNING: {self.run_dir}/step{n} is missing and the run is past step {n} "
                          f"(at {self.step}): it cannot be rebuilt", flush=True)  # fmt: skip

    # ------------------------------------------------------------------ metrics
    def _metrics_path(self) -> Path:
        return self.run_dir / f"metrics_stage{self.cfg.stage}.csv"

    def _truncate_metrics(self, step: int) -> int:
        """A killed run may have logged steps after its last checkpoint, or died inside a write; keep
        only the complete rows of steps <= `step` (atomically). Returns how many rows were dropped."""
        p = self._metrics_path()
        if self.rank != 0 or not p.is_file():
            return 0
        lines = p.read_text().splitlines(keepends=True)
        complete = [ln for ln in lines if ln.endswith("\n")]  # a kill mid-append leaves a line without its newline
        rows, dropped = [], len(lines) - len(complete)
        for r in csv.DictReader(complete):
            ok = set(r) == set(METRIC_COLUMNS) and None not in r.values() and r["step"].isdigit()
            if ok and int(r["step"]) <= step:
                rows.append(r)
            elif r:
                dropped += 1
        buf = io.StringIO()
        w = csv.DictWriter(buf, fieldnames=METRIC_COLUMNS)
        w.writeheader()
        w.writerows(rows)
        atomic_write_lines(p, buf.getvalue())
        return dropped

    def _write_metrics(self, rows: list[dict]) -> None:
        p = self._metrics_path()
        new = not p.is_file()
        with p.open("a", newline="") as f:
            w = csv.DictWriter(f, fieldnames=METRIC_COLUMNS, extrasaction="ignore")
            if new:
                w.writeheader()
            w.writerows(rows)

    # ------------------------------------------------------------------ loop
    def train_step(self) -> dict[str, float]:
        cfg = self.cfg
        lr = paper_lr(self.step, cfg.steps, cfg.lr)
        for g in self.opt.param_groups:
            g["lr"] = lr
        idx, epoch = global_batch_indices(len(self.source), self.step, cfg.batch_size, cfg.seed)
        local = cfg.batch_size // self.world
        idx = idx[self.rank * local : (self.rank + 1) * local]
        batch = {k: v.to(self.device, non_blocking=True) if torch.is_tensor(v) else v for k, v in self.source.batch(idx, epoch).items()}
        self.model.train()
        with torch.autocast(device_type=self.device.type, dtype=torch.bfloat16, enabled=cfg.precision == "bfloat16"):
            loss, logs = self.forward(batch, stage=cfg.stage)
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        params = [p for p in self.model.parameters() if p.requires_grad]
        grad_norm = torch.nn.utils.clip_grad_norm_(params, cfg.grad_clip)
        self.opt.step()
        # EMA with warm-up: early on the average must forget the random initialisation quickly,
        # or a short run (a few thousand steps at 0.999) would export a blend of init and trained weights.
        decay = min(cfg.ema_decay, (1.0 + self.step) / (10.0 + self.step))
        with torch.no_grad():
            live = self.model.state_dict()
            for k in self._ema_keys:
                self.ema[k].mul_(decay).add_(live[k].detach().cpu(), alpha=1 - decay)
        self.step += 1
        logs.update(lr=lr, grad_norm=float(grad_norm), step=self.step)
        return logs

    def fit(self) -> Path | None:
        cfg = self.cfg
        self.run_dir.mkdir(parents=True, exist_ok=True)
        if self.rank == 0:
            atomic_write_lines(self.run_dir / f"train_stage{cfg.stage}.json", json.dumps(asdict(cfg), indent=1))
            self._restore_snapshots()
        end = cfg.steps if cfg.stop_after is None else min(cfg.steps, cfg.stop_after)
        bar = tqdm(total=cfg.steps, initial=self.step, desc=f"stage {cfg.stage}", disable=self.rank != 0, dynamic_ncols=True)
        pending: list[dict] = []
        t0, n0 = time.perf_counter(), self.step
        while self.step < end:
            logs = self.train_step()
            if not all(math.isfinite(v) for v in logs.values() if isinstance(v, float)):
                raise FloatingPointError(f"non-finite loss at step {self.step}: {logs}")
            self.last_logs = logs
            bar.update(1)
            if self.step % cfg.log_every == 0 or self.step == end:
                dt = time.perf_counter() - t0
                logs["samples_per_s"] = (self.step - n0) * cfg.batch_size / max(dt, 1e-9)
                t0, n0 = time.perf_counter(), self.step
                pending.append(logs)
                bar.set_postfix(loss=f"{logs['total']:.3f}", lr=f"{logs['lr']:.1e}")
            # The snapshot goes first: a kill inside it then finds last/ at an earlier step and replays this one.
            if self.step in cfg.snapshot_at:
                self.export(f"step{self.step}")
            if self.step % cfg.ckpt_every == 0 or self.step == end:
                if self.rank == 0 and pending:
                    self._write_metrics(pending)
                    pending = []
                self.save_last()
        bar.close()
        if self.world > 1:
            dist.barrier()
        if self.step >= cfg.steps:
            return self.export()
        return None
