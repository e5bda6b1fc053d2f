"""`navwm-app`: the NavWM Explorer web app on viser (issue 6; DESIGN.md section 1).

    navwm-app [--host 127.0.0.1] [--port 8080] [--checkpoint checkpoints/navwm] [--data data/benchmark]
              [--extra-data <GNM root> ...] [--spec scenes/benchmark.json]

Starts a viser server, prints its URL and serves until Ctrl-C. When `--data` does not exist yet (or
is empty, or holds a benchmark whose generation was interrupted), the benchmark of `--spec` is
generated into it first (navwm-generate, with a progress bar); a folder of real robot data is never
written to. `--data` / `--extra-data` take GNM roots, the benchmark or real robot data processed by
the upstream GNM scripts (RECON, SCAND, ...: frames + traj_data.pkl, no scene, depth or semantics;
a single dataset folder `.../recon` works too); they are checked before the server starts. A missing
or mismatched checkpoint, or a baseline one, does not stop the app: the page says what is off and
why. Each browser tab gets its own `app.session.Session`.
"""

from __future__ import annotations

import argparse
import os
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

DEFAULT_CHECKPOINT = "checkpoints/navwm"
DEFAULT_DATA = "data/benchmark"
DEFAULT_SPEC = "scenes/benchmark.json"


@dataclass
class AppConfig:
    """Where the app serves and what it loads; validated on construction."""

    host: str = "127.0.0.1"
    port: int = 8080
    checkpoint: Path = Path(DEFAULT_CHECKPOINT)
    data: Path = Path(DEFAULT_DATA)
    extra_data: tuple[Path, ...] = ()
    spec: Path = Path(DEFAULT_SPEC)
    generate_missing: bool = True  # generate the benchmark of `spec` into `data` when it is missing
    device: str = "cpu"
    # torch CPU threads for the model. 1 by default: the model shares the cores with the websocket
    # server's threads, and two OpenMP threads fighting them were slower here (teleop 8.7 vs 14.0
    # frames/s, bench/app.py); 0 leaves torch's default.
    threads: int = 1
    data_roots: tuple[Path, ...] = field(init=False)

    def __post_init__(self) -> None:
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"AppConfig: port {self.port!r} must be an integer in 0..65535 (0 = any free port)")
        if not self.host:
            raise ValueError("AppConfig: host must not be empty")
        if not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(f"AppConfig: threads {self.threads!r} must be an integer >= 0")
        self.checkpoint, self.data, self.spec = Path(self.checkpoint), Path(self.data), Path(self.spec)
        self.extra_data = tuple(Path(p) for p in self.extra_data)
        self.data_roots = tuple(dict.fromkeys([self.data, *self.extra_data]))


def _first_trajectories(folder: Path, limit: int = 8) -> list[Path]:
    """Up to `limit` trajectory folders of a GNM root (`<folder>/<dataset>/<traj>/traj_data.pkl`) or
    of a dataset folder (`<folder>/<traj>/traj_data.pkl`), found without listing a whole large root."""
    from navwm.data.gnm import TRAJ_DATA_FILE

    out: list[Path] = []
    for d in sorted(folder.iterdir()):
        if not d.is_dir() or d.name.startswith("."):
            continue
        if (d / TRAJ_DATA_FILE).is_file():
            out.append(d)
        else:
            for t in sorted(d.iterdir()):
                if t.is_dir() and (t / TRAJ_DATA_FILE).is_file():
                    out.append(t)
                    break
        if len(out) >= limit:
            break
    return out


def ensure_benchmark(cfg: AppConfig, log=print) -> None:
    """Generate the shipped benchmark into `cfg.data` when it is missing (progress on stderr).

    Nothing is generated into a folder that holds real robot data (trajectories without the
    benchmark's meta.json) or anything else that is not a GNM root: such a `--data` is used as it is.
    """
    from navwm.data.gnm import META_FILE

    if (cfg.data / "data_config.yaml").is_file():
        return
    if cfg.data.is_dir() and any(cfg.data.iterdir()):
        trajs = _first_trajectories(cfg.data)
        if trajs and not any((t / META_FILE).is_file() for t in trajs):
            return  # real robot data (upstream GNM processing writes no data_config.yaml into the root)
        if not trajs:
            raise FileNotFoundError(f"{cfg.data}: not a GNM folder (no data_config.yaml and no <dataset>/<traj>/traj_data.pkl); "
                                    "refusing to generate the benchmark into a folder that holds other files")  # fmt: skip
        # else: benchmark trajectories without data_config.yaml: an interrupted generation, resumed below
    if not cfg.generate_missing:
        raise FileNotFoundError(f"{cfg.data}: no GNM data (data_config.yaml missing) and --no-generate was given")
    from navwm.data import generate as gen
    from navwm.data.spec import load_spec

    log(f"navwm-app: {cfg.data} is missing: generating the benchmark of {cfg.spec} first (this runs once)")
    spec = load_spec(cfg.spec)
    gen.generate(spec, cfg.data, workers=max(1, min(4, (os.cpu_count() or 1))), progress=True)


class ExplorerApp:
    """The server plus one `Session` per connected client."""

    def __init__(self, config: AppConfig):
        import viser

        from app.resources import Resources

        self.config = config
        if config.threads > 0:
            import torch

            torch.set_num_threads(config.threads)
        self.resources = Resources(config.checkpoint, device=config.device)
        self.sessions: dict[int, object] = {}
        self._lock = threading.Lock()
        self._initial_camera_set = False
        self.server = viser.ViserServer(host=config.host, port=config.port, label="NavWM Explorer", verbose=False)
        self.server.gui.configure_theme(dark_mode=False, show_logo=False, control_width="large", brand_color=(40, 110, 200))
        self.server.scene.set_up_direction("+z")
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)

    def set_initial_camera(self, look_at: Sequence[float], position: Sequence[float]) -> None:
        """The camera new pages open with (the first view any session showed); set once."""
        with self._lock:
            if self._initial_camera_set:
                return
            self._initial_camera_set = True
        self.server.initial_camera.look_at = tuple(float(v) for v in look_at)
        self.server.initial_camera.position = tuple(float(v) for v in position)

    @property
    def port(self) -> int:
        return self.server.get_port()

    @property
    def url(self) -> str:
        host = self.config.host if self.config.host not in ("0.0.0.0", "::") else "localhost"
        return f"http://{host}:{self.port}"

    def _on_connect(self, client) -> None:
        from app.session import Session

        try:
            s = Session(self, client)
            s.start()
            with self._lock:  # registered once its first view is up (tests wait on this)
                self.sessions[client.client_id] = s
        except Exception:  # never leave a tab silently empty: print why and tell the page
            traceback.print_exc()
            client.add_notification("NavWM Explorer failed to start this tab", traceback.format_exc(limit=3), color="red")

    def _on_disconnect(self, client) -> None:
        with self._lock:
            s = self.sessions.pop(client.client_id, None)
        if s is not None:
            s.close()

    def wait_for_sessions(self, n: int, timeout: float = 30.0) -> list:
        """Block until `n` clients are connected and their sessions built (tests, bench)."""
        t0 = time.time()
        while time.time() - t0 < timeout:
            with self._lock:
                if len(self.sessions) >= n:
                    return list(self.sessions.values())
            time.sleep(0.02)
        raise TimeoutError(f"only {len(self.sessions)} of {n} clients connected within {timeout} s")

    def stop(self, timeout: float = 5.0) -> None:
        t0 = time.time()  # let disconnects that are under way finish before the thread pool goes
        while self.server.get_clients() and time.time() - t0 < timeout:
            time.sleep(0.05)
        with self._lock:
            sessions = list(self.sessions.values())
            self.sessions.clear()
        for s in sessions:
            s.close()
        self.server.stop()


def check_data_roots(cfg: AppConfig) -> None:
    """Every data folder must hold GNM data (after `ensure_benchmark`); raises ValueError naming it."""
    from app.resources import resolve_data_folder
    from navwm.data.gnm import GNMFormatError

    for root in cfg.data_roots:
        try:
            resolve_data_folder(root)
        except GNMFormatError as e:
            flag = "--data" if root == cfg.data else "--extra-data"
            raise ValueError(f"{flag} {root}: {e}") from e


def parse_args(argv: list[str] | None) -> AppConfig:
    p = argparse.ArgumentParser(prog="navwm-app", description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1", help="interface to serve on (default 127.0.0.1: this machine only)")
    p.add_argument("--port", type=int, default=8080)
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT, help="NavWM checkpoint folder (save_pretrained)")
    p.add_argument("--data", default=DEFAULT_DATA, help="GNM root to browse (the benchmark by default)")
    p.add_argument("--extra-data", action="append", default=[],
                   help="more GNM roots or dataset folders (repeatable), e.g. RECON processed by the upstream GNM scripts: "
                        "shown without a scene mesh, simulator-only features off")  # fmt: skip
    p.add_argument("--spec", default=DEFAULT_SPEC, help="benchmark spec used when --data must be generated")
    p.add_argument("--no-generate", action="store_true", help="fail instead of generating a missing benchmark")
    p.add_argument("--device", default="cpu", help="torch device of the model")
    p.add_argument("--threads", type=int, default=1, help="torch CPU threads for the model (default 1; 0 = torch default)")
    a = p.parse_args(argv)
    return AppConfig(host=a.host, port=a.port, checkpoint=a.checkpoint, data=a.data, extra_data=tuple(a.extra_data),
                     spec=a.spec, generate_missing=not a.no_generate, device=a.device, threads=a.threads)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    try:
        cfg = parse_args(argv)
        ensure_benchmark(cfg)
        check_data_roots(cfg)
    except (ValueError, FileNotFoundError) as e:
        print(f"navwm-app: {e}", file=sys.stderr)
        return 2
    app = ExplorerApp(cfg)
    err = app.resources.load_model()
    if err:
        print(f"navwm-app: WARNING: {err} (serving the data views only)", file=sys.stderr)
    print(f"navwm-app: NavWM Explorer at {app.url}  (checkpoint {cfg.checkpoint}, data {', '.join(map(str, cfg.data_roots))})", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
