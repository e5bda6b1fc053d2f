"""Helpers for tests and the bench: a headless websocket client and tiny fixtures (no browser).

`HeadlessClient` connects to the viser server exactly as a browser tab's websocket does (same
subprotocol), so `on_client_connect` builds a real `Session`; it reads and counts the messages the
server sends and discards them. Tests then drive that session's GUI handles from Python, or send
what a page (or a hostile script) could send over the websocket: `send_gui_update` sets any value on
any control, bypassing the page's slider limits and dropdown lists.

`make_tiny_checkpoint` / `make_tiny_benchmark` build an untrained tiny NavWM (or a baseline of it:
another proposal head, no world model, no reasoning) and a one-scene benchmark in seconds, for tests
and benches that must not depend on a trained checkpoint; `make_upstream_folder` writes benchmark
frames and poses as real robot data looks after upstream GNM processing (no scene, depth, semantics).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import socket
import threading
import time
from pathlib import Path

import numpy as np

TINY_SPEC = {
    "version": 1,
    "global_seed": 11,
    "image": {"width": 32, "height": 32, "hfov_deg": 90.0},
    "driver": {"max_steps": 40},
    "families": {"warehouse": {"role": "seen", "train_seeds": [], "test_seeds": [1], "routes_per_scene": 2}},
}


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class HeadlessClient:
    """A websocket client in a background thread; `bytes_received` / `messages` grow as the server sends."""

    def __init__(self, url: str, timeout: float = 10.0):
        import viser

        self.url = url.replace("http://", "ws://")
        self.subprotocol = f"viser-v{viser.__version__}"
        self.messages = 0
        self.bytes_received = 0
        self.last_message_time = 0.0
        self._stop = threading.Event()
        self._loop: asyncio.AbstractEventLoop | None = None
        self._ws = None
        self._connected = threading.Event()
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, daemon=True, name="headless-client")
        self._thread.start()
        if not self._connected.wait(timeout):
            raise TimeoutError(f"HeadlessClient: could not connect to {self.url}: {self._error}")

    def _run(self) -> None:
        asyncio.run(self._main())

    async def _main(self) -> None:
        import websockets

        try:
            async with websockets.connect(self.url, subprotocols=[self.subprotocol], max_size=None) as ws:
                self._loop, self._ws = asyncio.get_running_loop(), ws
                # viser counts a client as connected once it reports its camera, as the browser does on load.
                await ws.send(camera_message())
                self._connected.set()
                while not self._stop.is_set():
                    try:
                        msg = await asyncio.wait_for(ws.recv(), timeout=0.1)
                    except asyncio.TimeoutError:
                        continue
                    self.messages += 1
                    self.bytes_received += len(msg)
                    self.last_message_time = time.perf_counter()
        except Exception as e:  # surfaced through the constructor's timeout message
            self._error = e

    def send(self, data: bytes, timeout: float = 5.0) -> None:
        """Send one raw websocket message (msgpack bytes) and wait until it is written."""
        if self._loop is None or self._ws is None:
            raise RuntimeError("HeadlessClient.send: not connected")
        asyncio.run_coroutine_threadsafe(self._ws.send(data), self._loop).result(timeout)

    def send_gui_update(self, handle, value) -> None:
        """What the page sends when a control changes: viser's GuiUpdateMessage for `handle` (a GUI
        handle of this client's session) with any `value`, in or out of the control's range."""
        import msgspec
        from viser import _messages

        msg = _messages.GuiUpdateMessage(uuid=handle._impl.uuid, updates={"value": value})
        self.send(msgspec.msgpack.encode(msg.as_serializable_dict()))

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@contextlib.contextmanager
def served_tab(config, wait: float = 120.0):
    """An explorer started with AppConfig `config` and one headless tab connected to it: yields that
    tab's session once its first work is done; closes the tab and stops the app afterwards."""
    from app.main import ExplorerApp

    app = ExplorerApp(config)
    client = HeadlessClient(app.url)
    try:
        (s,) = app.wait_for_sessions(1)
        assert s.wait_idle(wait), "the tab's first work did not finish"
        yield s
    finally:
        client.close()
        app.stop()


def camera_message(position=(0.0, -8.0, 8.0), look_at=(0.0, 0.0, 0.0)) -> bytes:
    """A browser's camera report (viser ViewerCameraMessage) as the msgpack bytes the server reads."""
    import msgspec
    from viser import _messages

    msg = _messages.ViewerCameraMessage(wxyz=(1.0, 0.0, 0.0, 0.0), position=tuple(map(float, position)), fov=1.0, near=0.01,
                                        far=1000.0, image_height=720, image_width=1280, look_at=tuple(map(float, look_at)),
                                        up_direction=(0.0, 0.0, 1.0))  # fmt: skip
    return msgspec.msgpack.encode(msg.as_serializable_dict())


def make_tiny_benchmark(out: str | Path, spec: dict | None = None) -> Path:
    """Generate a one-scene benchmark (32 px frames) into `out` (about a second)."""
    from navwm.data import generate as gen
    from navwm.data.spec import load_spec

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    spec_file = out.parent / f"{out.name}_spec.json"
    spec_file.write_text(json.dumps(spec or TINY_SPEC))
    gen.generate(load_spec(spec_file), out, progress=False)
    return out


def make_tiny_checkpoint(out: str | Path, seed: int = 0, head: str | None = None, world_model: bool = True,
                         reasoning: bool = True, trajectory: bool = True, semantic_features: int = 0,
                         reach_anchors: bool = False) -> Path:  # fmt: skip
    """An untrained tiny NavWM saved with save_pretrained; the anchor head gets a spread-out codebook.

    `reach_anchors`: the anchor head's waypoint regressor is set by hand to run straight from the
    robot to each candidate's target (anchor + offset), so the candidates fan out ~1 m ahead like
    a trained model's (an untrained regressor's are ~0 m long: nothing to see in a screenshot).

    `head` ("anchor", "gmm", "diffusion", "regression"), `world_model`, `reasoning` and `trajectory`
    build the baselines as `navwm-train --head / --baseline / --no-*` do (e.g. ViNT-like:
    head="regression", world_model=False, reasoning=False). `semantic_features` > 0 makes the
    reasoning head predict that many feature channels (`semantic_mode="features"`, the real-data
    SAM targets) instead of class logits.
    """
    import dataclasses

    import torch

    from navwm.model.config import preset, without_prior
    from navwm.model.navwm import NavWM

    cfg = preset("tiny")
    tc = cfg.trajectory
    if head is not None:
        tc = dataclasses.replace(tc, head=head, num_anchors=1 if head == "regression" else tc.num_anchors)
    wm = cfg.world_model if reasoning else without_prior(cfg.world_model, cfg.vae.latent_channels)
    cfg = dataclasses.replace(
        cfg, trajectory=dataclasses.replace(tc, enabled=trajectory),
        world_model=dataclasses.replace(wm, enabled=world_model),
        reasoning=dataclasses.replace(cfg.reasoning, enabled=reasoning, **(
            dict(semantic_mode="features", semantic_channels=semantic_features) if semantic_features else {})),
    )  # fmt: skip
    torch.manual_seed(seed)
    model = NavWM(cfg)
    if model.trajectory is not None and model.trajectory.anchors is not None:
        k = model.trajectory.anchors.shape[0]
        ang = np.linspace(-0.8, 0.8, k)
        model.set_anchors(np.stack([4.0 * np.cos(ang), 4.0 * np.sin(ang)], 1))  # (K, 2) fan ahead, spacing units
        if reach_anchors:
            _reach_anchors(model.trajectory)
    return model.save_pretrained(out)


def _reach_anchors(head, bias: float = 10.0) -> None:
    """Make an AnchorTrajectoryHead's `traj` MLP (Linear, GELU, Linear, GELU, Linear) map its target
    input t / s (the last two of its inputs) to waypoints n = 1..N at (n / N) t with heading 0: the
    target rides through both GELUs on a +`bias` offset (GELU(x) = x within 1e-20 there) that the
    last layer takes off again; the scene features get zero weight."""
    import torch

    l1, l2, l3 = head.traj[0], head.traj[2], head.traj[4]
    n, s = head.horizon, head.anchor_scale
    with torch.no_grad():
        for layer in (l1, l2, l3):
            layer.weight.zero_()
            layer.bias.zero_()
        for i in range(2):  # x, y
            l1.weight[i, l1.in_features - 2 + i] = 1.0
            l1.bias[i] = bias
            l2.weight[i, i] = 1.0
            for j in range(n):
                w = (j + 1) / n * s  # feature = (j + 1) / N * target, target = s * (h - bias)
                l3.weight[4 * j + i, i] = w
                l3.bias[4 * j + i] = -w * bias


def make_upstream_folder(out: str | Path, bench: str | Path, dataset: str = "recon", limit: int | None = None,
                         offset: tuple[float, float] = (0.0, 0.0)) -> Path:  # fmt: skip
    """Write the test trajectories of a benchmark root as upstream GNM processing leaves real robot
    data: `<out>/<dataset>/<traj>/{i}.jpg + traj_data.pkl`, through the GNM writer, with no meta.json,
    depth, semantics, data_config.yaml or split files. Poses are shifted by `offset` metres (a robot's
    odometry frame has nothing to do with the scene's). Returns `out`."""
    from navwm.data.gnm import GNMRoot, read_frame, write_trajectory

    src = GNMRoot(bench)
    names = [(ds, n) for ds in src.datasets for n in src.traj_names(ds, "test")][:limit]
    if not names:
        raise ValueError(f"make_upstream_folder: {bench} has no test trajectories")
    for ds, n in names:
        tr = src.load_trajectory(ds, n)
        rgb = np.stack([read_frame(f) for f in tr.frames])
        write_trajectory(out, dataset, f"{ds}_{n}", rgb, tr.position + np.asarray(offset, np.float64), tr.yaw)
    return Path(out)


# A pickle that calls `_codecs.encode` with a codec that does not exist: pickle's own loader raises
# LookupError; navwm.data.safepickle refuses the global.
CODEC_PICKLE = b"\x80\x02c_codecs\nencode\nX\x03\x00\x00\x00abcX\x0b\x00\x00\x00no-such-one\x86R."


def make_hostile_folder(out: str | Path, bench: str | Path, dataset: str = "hostile") -> dict[str, str]:
    """A GNM root `<out>/<dataset>/<traj>` of benchmark trajectories spoiled the ways other people's
    data can be (issue 17) -> {kind: trajectory name}:

        codec    traj_data.pkl is CODEC_PICKLE (refused as unsafe)
        metalist meta.json holds a JSON list instead of an object
        bigcam   meta.json names a 100000 x 100000 camera (would allocate tens of GB of rays)
        pipe     frame 3 is a named pipe (opening it would block until a writer came)
    """
    import os

    from navwm.data.gnm import GNMRoot, read_frame, write_trajectory

    src = GNMRoot(bench)
    ds = src.datasets[0]
    tr = src.load_trajectory(ds, src.traj_names(ds, "test")[0])
    rgb = np.stack([read_frame(f) for f in tr.frames])
    names = {k: f"{k}_0" for k in ("codec", "metalist", "bigcam", "pipe")}
    for kind, name in names.items():
        d = write_trajectory(out, dataset, name, rgb, tr.position, tr.yaw, meta=dict(tr.meta or {}))
        if kind == "codec":
            (d / "traj_data.pkl").write_bytes(CODEC_PICKLE)
        elif kind == "metalist":
            (d / "meta.json").write_text("[1, 2, 3]")
        elif kind == "bigcam":
            meta = dict(tr.meta)
            meta["camera"] = {"width": 100000, "height": 100000, "fx": 5e4, "fy": 5e4, "cx": 5e4, "cy": 5e4}
            (d / "meta.json").write_text(json.dumps(meta))
        else:
            (d / "3.jpg").unlink()
            os.mkfifo(d / "3.jpg")
    return names
