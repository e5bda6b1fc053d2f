"""`navwm-app`: the NavWM Explorer web app on viser (issue 6; DESIGN.md section 1).

    navwm-app [--host 127.0.0.1] [--port 8080] [--next-free-port] [--checkpoint checkpoints/navwm]
              [--data data/benchmark] [--extra-data <GNM root> ...] [--allow-root DIR ...]
              [--token TOKEN] [--spec scenes/benchmark.json] [--precision float32|bfloat16] [--threads N]
              [--plan-threads N] [--debug]

Starts a viser server, prints its URL and serves until Ctrl-C. When `--data` does not exist yet (or
is empty, or holds a benchmark whose generation was interrupted), the benchmark of `--spec` is
generated into it first (navwm-generate, with a progress bar); a folder of real robot data is never
written to. `--data` / `--extra-data` take GNM roots, the benchmark or real robot data processed by
the upstream GNM scripts (RECON, SCAND, ...: frames + traj_data.pkl, no scene, depth or semantics;
a single dataset folder `.../recon` works too); they are checked before the server starts. A missing
or mismatched checkpoint, or a baseline one, does not stop the app: the page says what is off and
why. Each browser tab gets its own `app.session.Session` (which imports nothing of this module).
The model runs on all cores but one (`--threads`; the last core serves the websocket, encodes the
images and renders the scene), a plan's networks on all cores (`--plan-threads`), at `--precision` (bfloat16 by default where the CPU has bfloat16
matrix units).

Serving (issue 17): `--host` must be an address of this machine or a name resolving to one (checked
before the server starts, IPv6 printed as `http://[::1]:8080`); a port in use is an error unless
`--next-free-port` is given. "Open GNM folder" opens only folders inside the `--data` /
`--extra-data` folders and the `--allow-root` folders (symbolic links resolved). Bound beyond
loopback, every new tab first shows only a token box: the token is printed at start (`--token` sets
it). Every CLI error is one line and exit status 2; `--debug` shows the traceback.
"""

from __future__ import annotations

import argparse
import errno
import hmac
import ipaddress
import os
import secrets
import socket
import sys
import threading
import time
import traceback
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

from app.session import Session
from navwm.inference import default_precision

DEFAULT_CHECKPOINT = "checkpoints/navwm"
DEFAULT_DATA = "data/benchmark"
DEFAULT_SPEC = "scenes/benchmark.json"
RESOLVE_TIMEOUT_S = 5.0
NEXT_FREE_PORTS = 100  # --next-free-port tries this many ports after --port
MAX_TOKEN_TRIES = 20  # wrong tokens a tab may enter before its box is switched off
# Python's GIL hand-over interval (default 5 ms). The model worker gives the GIL up at every torch
# op; a websocket or drawing thread that takes it then kept it for up to a whole interval, so the
# worker waited for it op after op (issue 15, quiet 2-core machine, bench/app.py-like run: plan ->
# all frames 405 vs 445 ms, teleop 21.9 vs 20.2 frames/s at 0.5 ms).
GIL_SWITCH_S = 5e-4


def default_threads() -> int:
    """Torch threads of the app's model: all cores but one (at least one)."""
    return max(1, (os.cpu_count() or 1) - 1)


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
    # torch CPU threads for the model: all cores but one by default, which serves the websocket,
    # encodes images and renders (on 2 cores, bench/app.py: teleop 18.8 frames/s with 1 torch thread,
    # 11.3 with 2; Plan -> all frames sent 568 vs 511 ms); 0 leaves torch's default.
    threads: int = field(default_factory=lambda: default_threads())
    # torch threads of a plan's networks (all cores by default; 0 = as `threads`): the model worker
    # switches to them for the plan alone (app.scheduling.torch_threads says why not throughout).
    plan_threads: int = field(default_factory=lambda: os.cpu_count() or 1)
    gil_switch_s: float = GIL_SWITCH_S  # sys.setswitchinterval of the app's process
    # "bfloat16" runs the networks under a bfloat16 autocast (Predictor(precision=)); the default is
    # bfloat16 where the CPU has bfloat16 matrix units (AMX / AVX-512 BF16), else float32.
    precision: str = field(default_factory=lambda: default_precision())
    allow_roots: tuple[Path, ...] = ()  # "Open GNM folder" may open folders inside these and the data roots
    next_free_port: bool = False  # a port in use moves to the next free one instead of being an error
    # Access token every new tab must enter; None: a random one when bound beyond loopback, none on it.
    token: str | None = None
    data_roots: tuple[Path, ...] = field(init=False)
    checkpoint_roots: tuple[Path, ...] = field(init=False)  # where the checkpoint picker looks and may open

    def __post_init__(self) -> None:
        if not isinstance(self.port, int) or not 0 <= self.port <= 65535:
            raise ValueError(f"AppConfig: port {self.port!r} must be an integer in 0..65535 (0 = any free port)")
        if not self.host:
            raise ValueError("AppConfig: host must not be empty")
        if not isinstance(self.threads, int) or self.threads < 0:
            raise ValueError(f"AppConfig: threads {self.threads!r} must be an integer >= 0")
        if not isinstance(self.plan_threads, int) or self.plan_threads < 0:
            raise ValueError(f"AppConfig: plan_threads {self.plan_threads!r} must be an integer >= 0")
        if not isinstance(self.gil_switch_s, (int, float)) or not 1e-6 <= self.gil_switch_s <= 1.0:
            raise ValueError(f"AppConfig: gil_switch_s {self.gil_switch_s!r} must be seconds in [1e-6, 1]")
        self.checkpoint, self.data, self.spec = Path(self.checkpoint), Path(self.data), Path(self.spec)
        self.extra_data = tuple(Path(p) for p in self.extra_data)
        self.allow_roots = tuple(Path(p).expanduser() for p in self.allow_roots)
        self.data_roots = tuple(dict.fromkeys([self.data, *self.extra_data]))
        self.checkpoint_roots = tuple(dict.fromkeys([self.checkpoint.parent, *self.allow_roots]))
        from navwm.inference import PRECISIONS

        if self.precision not in PRECISIONS:
            raise ValueError(f"AppConfig: precision {self.precision!r} is not one of {', '.join(PRECISIONS)}")
        if self.token is not None and (not isinstance(self.token, str) or len(self.token) < 8):
            raise ValueError("AppConfig: token must be a string of at least 8 characters")

    @property
    def open_roots(self) -> tuple[Path, ...]:
        """Real paths under which "Open GNM folder" may open a folder."""
        return tuple(dict.fromkeys(Path(os.path.realpath(p.expanduser())) for p in (*self.data_roots, *self.allow_roots)))


# --------------------------------------------------------------------------- serving checks
def resolve_host(host: str) -> list[tuple[int, tuple]]:
    """(family, sockaddr) of every address `host` names; ValueError with one line when it names
    none (a malformed address like 999.1.1.1, an unknown name, a lookup slower than RESOLVE_TIMEOUT_S)."""
    try:
        ip = ipaddress.ip_address(host.strip("[]"))
    except ValueError:
        ip = None
    if ip is not None:
        fam = socket.AF_INET6 if ip.version == 6 else socket.AF_INET
        return [(fam, (str(ip), 0) if fam == socket.AF_INET else (str(ip), 0, 0, 0))]
    if all(c.isdigit() or c == "." for c in host):
        raise ValueError(f"--host {host}: not a valid IPv4 address")
    box: dict = {}

    def lookup() -> None:
        try:
            box["infos"] = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)
        except OSError as e:
            box["error"] = e

    t = threading.Thread(target=lookup, daemon=True)
    t.start()
    t.join(RESOLVE_TIMEOUT_S)
    if t.is_alive():
        raise ValueError(f"--host {host}: name lookup took longer than {RESOLVE_TIMEOUT_S:.0f} s")
    if "error" in box:
        raise ValueError(f"--host {host}: cannot be resolved ({box['error']})")
    out = list(dict.fromkeys((fam, addr) for fam, _, _, _, addr in box["infos"] if fam in (socket.AF_INET, socket.AF_INET6)))
    if not out:
        raise ValueError(f"--host {host}: resolves to no IPv4 / IPv6 address")
    return out


def is_loopback(host: str) -> bool:
    """True when every address `host` names is a loopback address (only this machine can connect)."""
    return all(ipaddress.ip_address(addr[0].split("%")[0]).is_loopback for _, addr in resolve_host(host))


def _bind_error(host: str, port: int) -> OSError | None:
    """The OSError binding (host, port) raises, None when every address of `host` can be bound."""
    for fam, addr in resolve_host(host):
        with socket.socket(fam, socket.SOCK_STREAM) as sock:
            if fam == socket.AF_INET6:
                sock.setsockopt(socket.IPPROTO_IPV6, socket.IPV6_V6ONLY, 1)
            sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)  # as the server will: a port in TIME_WAIT is free
            try:
                sock.bind((addr[0], port, *addr[2:]))
            except OSError as e:
                return e
    return None


def choose_port(host: str, port: int, next_free: bool) -> int:
    """The port to serve on: `port` when it can be bound on `host`, else with `next_free` the next
    free one. ValueError (one line) for an address this machine does not have or a port in use."""
    if port == 0:
        return 0  # the OS picks a free one
    for p in range(port, min(port + (NEXT_FREE_PORTS if next_free else 0), 65535) + 1):
        e = _bind_error(host, p)
        if e is None:
            return p
        if e.errno == errno.EADDRNOTAVAIL:
            raise ValueError(f"--host {host}: no network interface of this machine has that address")
        if e.errno in (errno.EACCES, errno.EPERM):
            raise ValueError(f"--port {p} on {host}: permission denied (ports below 1024 need privileges)")
        if e.errno != errno.EADDRINUSE:
            raise ValueError(f"--host {host} --port {p}: cannot serve there ({e.strerror or e})")
        if not next_free:
            raise ValueError(f"--port {port} on {host} is in use; pick another --port, or pass --next-free-port to take the next free one")
    raise ValueError(f"--port {port}..{port + NEXT_FREE_PORTS} on {host} are all in use")


def url_for(host: str, port: int) -> str:
    """The address to print: IPv6 in brackets, the wildcard addresses as localhost."""
    h = host.strip("[]")
    if h in ("0.0.0.0", "::"):
        h = "localhost"
    elif ":" in h:
        h = f"[{h}]"
    return f"http://{h}:{port}"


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

        from app.viser_patch import cache_prop_hints

        self.config = config
        sys.setswitchinterval(config.gil_switch_s)
        cache_prop_hints()  # every scene node / GUI handle otherwise re-evaluates its props' type hints
        if config.threads > 0:
            import torch

            torch.set_num_threads(config.threads)
        self.resources = Resources(config.checkpoint, device=config.device, precision=config.precision)
        self.sessions: dict[int, object] = {}
        self.gates: dict[int, tuple] = {}  # client id -> (token box, enter button) while a tab waits for the token
        self._lock = threading.Lock()
        self._initial_camera_set = False
        self.loopback = is_loopback(config.host)
        self.token = config.token if config.token is not None else (None if self.loopback else secrets.token_urlsafe(16))
        port = choose_port(config.host, config.port, config.next_free_port)
        self.server = viser.ViserServer(host=config.host.strip("[]"), port=port, label="NavWM Explorer", verbose=False)
        if port and self.server.get_port() != port:  # taken in the moment between the check and the bind
            self.server.stop()
            raise ValueError(f"--port {port} on {config.host} was taken while the server started; try again")
        self.server.gui.configure_theme(dark_mode=False, show_logo=False, control_width="large", brand_color=(40, 110, 200))
        # The controls dock right (after configure_theme, which resets the main panel's placement), so
        # nothing floats over the 3D view: the canvas is exactly the visible scene between the docked
        # first-person view (left) and the controls, and the chase camera's look-at, at the canvas
        # centre, is the centre of what the user sees (a floating panel covered the robot).
        self.server.gui.main_panel.dock_right()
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
        return url_for(self.config.host, self.port)

    def allowed_folder(self, path: str) -> Path:
        """`path` as a Path when its real location lies inside `config.open_roots`; Refused otherwise."""
        from app.validate import Refused

        p = Path(path).expanduser()
        real = Path(os.path.realpath(p))
        roots = self.config.open_roots
        if not any(real == r or r in real.parents for r in roots):
            raise Refused(f"Open GNM folder: {path} is outside the folders this server may open "
                          f"({', '.join(map(str, roots))}); start navwm-app with --allow-root DIR to add one")  # fmt: skip
        return p

    def allowed_checkpoint(self, path: str) -> Path:
        """`path` as a Path when its real location lies inside `config.checkpoint_roots`; Refused otherwise."""
        from app.validate import Refused

        p = Path(path).expanduser()
        real = Path(os.path.realpath(p))
        roots = tuple(Path(os.path.realpath(r)) for r in self.config.checkpoint_roots)
        if not any(real == r or r in real.parents for r in roots):
            raise Refused(f"Open checkpoint: {path} is outside the folders this server may open "
                          f"({', '.join(map(str, roots))}); start navwm-app with --allow-root DIR to add one")  # fmt: skip
        return p

    def _on_connect(self, client) -> None:
        if self.token is not None:
            self._gate(client)
        else:
            self._open_session(client)

    def _gate(self, client) -> None:
        """Show a new tab only a token box; the explorer opens once the printed token is entered."""
        gui = client.gui
        intro = gui.add_markdown("**NavWM Explorer** — this server is reachable from other machines: enter the access "
                                 "token `navwm-app` printed when it started.")  # fmt: skip
        box = gui.add_text("Access token", "")
        enter = gui.add_button("Open the explorer")
        tries = [0]
        lock = threading.Lock()

        def check(_event) -> None:
            with lock:
                if client.client_id not in self.gates:
                    return  # already admitted
                tries[0] += 1
                if tries[0] > MAX_TOKEN_TRIES:
                    enter.disabled = True
                    return
                given = box.value if isinstance(box.value, str) else ""
                if not hmac.compare_digest(given.encode(), self.token.encode()):
                    client.add_notification("NavWM Explorer", "wrong token", color="red", auto_close_seconds=4.0)
                    return
                del self.gates[client.client_id]
            for h in (intro, box, enter):
                h.remove()
            self._open_session(client)

        enter.on_click(check)
        self.gates[client.client_id] = (box, enter)

    def _open_session(self, client) -> None:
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
            self.gates.pop(client.client_id, None)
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


class _OneLineParser(argparse.ArgumentParser):
    """argparse whose usage errors are one line (through main's handler), not usage + message."""

    def error(self, message: str):
        raise ValueError(f"{message} (navwm-app --help lists the options)")


def parse_args(argv: list[str] | None) -> AppConfig:
    p = _OneLineParser(prog="navwm-app", description=__doc__.splitlines()[0])
    p.add_argument("--host", default="127.0.0.1",
                   help="address or name to serve on (default 127.0.0.1: this machine only); beyond loopback tabs need the printed token")
    p.add_argument("--port", type=int, default=8080, help="port to serve on (in use: an error, unless --next-free-port)")
    p.add_argument("--next-free-port", action="store_true", help=f"when --port is in use, take the next free one (up to +{NEXT_FREE_PORTS})")
    p.add_argument("--allow-root", action="append", default=[],
                   help="folder whose subfolders 'Open GNM folder' may open (repeatable); default: only inside --data / --extra-data")
    p.add_argument("--token", default=None, help="access token tabs must enter (default: a random one, printed, when not on loopback)")
    p.add_argument("--debug", action="store_true", help="show the traceback of an error")
    p.add_argument("--checkpoint", default=DEFAULT_CHECKPOINT, help="NavWM checkpoint folder (save_pretrained)")
    p.add_argument("--data", default=DEFAULT_DATA, help="GNM root to browse (the benchmark by default)")
    p.add_argument("--extra-data", action="append", default=[],
                   help="more GNM roots or dataset folders (repeatable), e.g. RECON processed by the upstream GNM scripts: "
                        "shown without a scene mesh, simulator-only features off")  # fmt: skip
    p.add_argument("--spec", default=DEFAULT_SPEC, help="benchmark spec used when --data must be generated")
    p.add_argument("--no-generate", action="store_true", help="fail instead of generating a missing benchmark")
    p.add_argument("--device", default="cpu", help="torch device of the model")
    p.add_argument("--threads", type=int, default=default_threads(), help="torch CPU threads for the model (default: all cores but one; 0 = torch default)")
    p.add_argument("--plan-threads", type=int, default=os.cpu_count() or 1,
                   help="torch CPU threads while a plan's networks run (default: all cores; 0 = as --threads)")
    p.add_argument("--precision", choices=("float32", "bfloat16"), default=None,
                   help="network precision (default: bfloat16 where the CPU has AMX / AVX-512 BF16, else float32)")
    a = p.parse_args(argv)
    for root in a.allow_root:
        if not Path(root).expanduser().is_dir():
            raise ValueError(f"--allow-root {root}: not a folder")
    return AppConfig(host=a.host, port=a.port, checkpoint=a.checkpoint, data=a.data, extra_data=tuple(a.extra_data),
                     spec=a.spec, generate_missing=not a.no_generate, device=a.device, threads=a.threads, plan_threads=a.plan_threads,
                     precision=a.precision or default_precision(),
                     allow_roots=tuple(a.allow_root), next_free_port=a.next_free_port, token=a.token)  # fmt: skip


def main(argv: list[str] | None = None) -> int:
    debug = "--debug" in (sys.argv[1:] if argv is None else argv)
    try:
        cfg = parse_args(argv)
        resolve_host(cfg.host)  # an unusable --host fails before a benchmark is generated
        ensure_benchmark(cfg)
        check_data_roots(cfg)
        app = ExplorerApp(cfg)
    except Exception as e:  # every CLI error is one line; --debug shows where it came from
        if debug:
            traceback.print_exc()
        kind = "" if isinstance(e, (ValueError, FileNotFoundError)) else f"{type(e).__name__}: "
        print(f"navwm-app: {kind}{e}" + ("" if debug else "  (--debug shows the traceback)" if kind else ""), file=sys.stderr)
        return 2
    err = app.resources.load_model()
    if err:
        print(f"navwm-app: WARNING: {err} (serving the data views only)", file=sys.stderr)
    for w in app.resources.model_warnings:
        print(f"navwm-app: WARNING: checkpoint {cfg.checkpoint}: {w}", file=sys.stderr)
    print(f"navwm-app: NavWM Explorer at {app.url}  (checkpoint {cfg.checkpoint} at {cfg.precision}, {cfg.threads} threads, {cfg.plan_threads or cfg.threads} in a plan, data {', '.join(map(str, cfg.data_roots))})", flush=True)
    if app.token is not None:
        print(f"navwm-app: access token (every new tab asks for it): {app.token}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except KeyboardInterrupt:
        app.stop()
    return 0


if __name__ == "__main__":
    sys.exit(main())
