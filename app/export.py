"""A recorded rollout as one standalone HTML page, through viser's own scene serialization (issue 16 item 4).

    standalone_page(draw_steps, title) -> bytes

`draw_steps(scene)` yields once per recorded step after drawing it into `scene` (a viser SceneApi);
each step lasts STEP_S in the playback. The scene is drawn into a private, loopback-only ViserServer
whose `get_scene_serializer()` records it as a .viser file (viser 1.1.1's format for offline
playback). The page is viser's own client build (viser/client/build/index.html) with the recording
embedded as base64 and a small script placed before the client's: it points the client at
`?playbackPath=embedded.viser` and answers that one fetch from the embedded bytes, so the page plays
from file:// (or any static host) with no server behind it.
"""

from __future__ import annotations

import base64
from collections.abc import Callable, Iterator
from pathlib import Path

STEP_S = 0.6  # seconds per recorded step in the playback
EMBED_NAME = "embedded.viser"

_BOOT = """<script>
(function () {
  var b64 = document.getElementById("navwm-recording").textContent.trim();
  var raw = atob(b64), bytes = new Uint8Array(raw.length);
  for (var i = 0; i < raw.length; i++) bytes[i] = raw.charCodeAt(i);
  if (!new URLSearchParams(window.location.search).get("playbackPath")) {
    try { history.replaceState(null, "", "?playbackPath=%(name)s"); } catch (e) {}
  }
  var realFetch = window.fetch.bind(window);
  window.fetch = function (input, init) {
    var url = typeof input === "string" ? input : (input && input.url) || "";
    if (url.indexOf("%(name)s") >= 0) {
      return Promise.resolve(new Response(bytes, {status: 200, headers: {"Content-Type": "application/octet-stream"}}));
    }
    return realFetch(input, init);
  };
})();
</script>"""


def client_html() -> str:
    import viser

    page = Path(viser.__file__).parent / "client" / "build" / "index.html"
    if not page.is_file():
        raise FileNotFoundError(f"{page}: viser's client build is missing (reinstall viser)")
    return page.read_text(encoding="utf-8")


def embed(recording: bytes, title: str = "NavWM recording") -> bytes:
    """viser's client page with `recording` (.viser bytes) embedded and played on load."""
    html = client_html()
    head = (f"<title>{title}</title>" + f'<script id="navwm-recording" type="application/octet-stream">'
            f"{base64.b64encode(recording).decode()}</script>" + _BOOT % {"name": EMBED_NAME})  # fmt: skip
    if "<head>" not in html:
        raise ValueError("viser's client page has no <head>: cannot embed the recording")
    html = html.replace("<title>Viser</title>", "").replace("<head>", "<head>" + head, 1)
    return html.encode("utf-8")


def record_scene(draw_steps: Callable[[object], Iterator[None]], up: str = "+z") -> bytes:
    """Draw into a private loopback ViserServer and return its scene serialization (.viser bytes)."""
    import viser

    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        server.scene.set_up_direction(up)
        ser = server.get_scene_serializer()
        for _ in draw_steps(server.scene):
            ser.insert_sleep(STEP_S)
        return ser.serialize()
    finally:
        server.stop()


def standalone_page(draw_steps: Callable[[object], Iterator[None]], title: str = "NavWM recording") -> bytes:
    return embed(record_scene(draw_steps), title)
