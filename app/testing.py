"""Helpers for tests and the bench: a headless websocket client and tiny fixtures (no browser).

`HeadlessClient` connects to the viser server exactly as a browser tab's websocket does (same
subprotocol), so `on_client_connect` builds a real `Session`; it reads and counts the messages the
server sends and discards them. Tests then drive that session's GUI handles from Python.

`make_tiny_checkpoint` / `make_tiny_benchmark` build an untrained tiny NavWM and a one-scene
benchmark in seconds, for tests and benches that must not depend on a trained checkpoint.
"""

from __future__ import annotations

import asyncio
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

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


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


def make_tiny_checkpoint(out: str | Path, seed: int = 0) -> Path:
    """An untrained tiny NavWM with a spread-out anchor codebook, saved with save_pretrained."""
    import torch

    from navwm.model.config import preset
    from navwm.model.navwm import NavWM

    torch.manual_seed(seed)
    model = NavWM(preset("tiny"))
    k = model.trajectory.anchors.shape[0]
    ang = np.linspace(-0.8, 0.8, k)
    model.set_anchors(np.stack([4.0 * np.cos(ang), 4.0 * np.sin(ang)], 1))  # (K, 2) fan ahead, spacing units
    return model.save_pretrained(out)
