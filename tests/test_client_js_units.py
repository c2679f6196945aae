"""What app/client_js.py relies on in viser's client is still there (viser is pinned to 1.1.1;
an upgrade that moves it fails here rather than silently in the browser)."""

from __future__ import annotations

import re
from pathlib import Path

import viser

from app.client_js import SCRIPT, VISER_CAMERA_KEYS, app_camera_keys

SRC = Path(viser.__file__).parent / "client" / "src"


def _src(name: str) -> str:
    path = SRC / name
    assert path.exists(), f"viser's client source {name} is gone (viser {viser.__version__})"
    return path.read_text()


def test_viser_camera_keys_are_the_ones_the_script_stops():
    block = re.search(r"CAMERA_MOVEMENT_KEYS = new Set\(\[(.*?)\]\)", _src("CameraControls.tsx"), re.S)
    assert block is not None
    assert set(re.findall(r'"(\w+)"', block.group(1))) == set(VISER_CAMERA_KEYS)
    # the camera's key listener is on the document, below <html> where the script stops the keys
    assert 'document.addEventListener("keydown", onKeyDown)' in _src("CameraControls.tsx")
    assert set(app_camera_keys()) >= {"KeyA", "KeyD", "ArrowLeft", "ArrowRight"}


def test_viser_image_path_is_the_one_the_script_reads():
    # messages are queued one by one on viewerMutable.messageQueue (the script peeks at push)
    assert "queue.push(message)" in _src("messageQueue.ts")
    # an in-place image swap is a SceneNodeUpdateMessage carrying _data (and _format)
    msgs = _src("WebsocketMessages.ts")
    assert "interface SceneNodeUpdateMessage" in msgs and "_data: Uint8Array" in msgs
    # the image node's material is the plane's map, from useAsyncTexture's TextureLoader
    assert "map={imageTexture}" in _src("ThreeAssets.tsx")
    assert "new THREE.TextureLoader().load(" in _src("utils/useAsyncTexture.ts")
    for name in ("__PHOTO_NODES__", "__MIPMAPS_ABOVE__", "__APP_CAMERA_KEYS__"):
        assert name in SCRIPT
