"""Browser-side behaviours viser 1.1.1 does not offer, installed once per tab.

* **Zoom to the cursor.** viser's orbit controls (camera-controls, through drei) dolly toward
  the orbit target, the view centre; camera-controls can dolly toward the pointer instead
  (``dollyToCursor``), but viser exposes no option for it. The script finds the controls
  viser keeps in its React context (walking up the canvas's React fiber to the
  ``ViewerContext`` provider) and switches that on (and a faster wheel, :data:`DOLLY_SPEED`): the zoom then runs in the browser with no
  round trip per wheel step, and the camera still syncs back to the server as before.
* **Hotkeys after a dropdown.** A Mantine dropdown keeps the focus after a choice, so the next
  ``D`` types into it instead of stepping; the script blurs it once an option is chosen.
* **Enter in "Jump to"** presses the Go button (and hands the keyboard back to the hotkeys).
* **Sliders keep their arrow keys** (←/→ would otherwise also step to another image).
* **The app's hotkeys do not drive viser's keyboard camera.** viser moves the camera while
  W/A/S/D/Q/E or an arrow key is held (←/→ orbit it 50° a second) and shows a crosshair; the
  app binds A/D/←/→ (previous/next), S, E and Q to its own actions, so holding → to skim
  images tilted the photo, and every next image started with a burst of frames (a render
  request per key) that the software renderer drew for nothing. Those keys stop at ``<html>``,
  after viser's hotkeys (the command palette listens there) ran.
* **A cheaper photo texture.** viser draws an image node as a blended plane whose texture
  three.js gives a full mipmap chain and trilinear filtering. In a browser without a GPU
  (SwiftShader, headless chromium) that is what a next image waits for: the mipmaps are
  built on the CPU at each upload, and every frame samples 8 texels a screen pixel and
  blends the plane with what is behind it. The photo (:data:`PHOTO_NODES`) is a JPEG with
  no alpha, so its material is made opaque, and its texture gets no mipmaps unless it is
  more than :data:`MIPMAPS_ABOVE` times the canvas (bilinear filtering of a texture up to
  twice the screen shows every texel's detail; beyond that it would alias). The texture is
  still the full-resolution one the server sent.
* **The next photo decoded as it arrives.** viser turns a photo's new bytes into a texture
  only after the frame that applies the message, a React commit, and an ``<img>`` loading a
  blob URL (a hop through the browser process), and then decodes the JPEG on the main thread
  while uploading it. A next image waited for all of that, with the canvas busy drawing frames
  meanwhile. The script reads each in-place update of the photo node as it is queued (it
  changes nothing in viser's queue), decodes the bytes off the main thread
  (``createImageBitmap``) and puts them on the photo's texture at once when the size is
  unchanged (the server swaps the texture in place only then); viser's own texture for the
  same bytes then gets that bitmap instead of decoding the JPEG again. Same bytes, same
  decoder: the pixels are those viser would show, only sooner.

``window.__dfpe.setPhotoTextures("viser")`` restores viser's own path for the last three
("texture": the cheaper texture alone); bench.app times them side by side.

Everything is best effort: when a viser upgrade moves what the script looks for, the app
works as before (centre zoom) and ``window.__dfpe`` says what was found.
"""

from __future__ import annotations

import json
import logging
from typing import Any

log = logging.getLogger("dfpe.app")

#: camera-controls' dolly speed. viser's 0.3 zooms about 2 % a wheel notch (some 40 notches to
#: double the scale); 1.0 is about 10 % a notch (7 to double), measured by
#: tests/test_canvas_browser.py; trackpads send small deltas and stay fine.
DOLLY_SPEED = 1.0
#: The scene nodes that show the photo (app.overlay's and app.detail's image nodes).
PHOTO_NODES = ("/image", "/image_detail")
#: A photo texture gets mipmaps only when it is more than this many times the canvas (at the
#: fitted view it is then minified past 2:1, where bilinear filtering skips texels).
MIPMAPS_ABOVE = 2.0

SCRIPT = r"""
(function () {
  if (window.__dfpe && window.__dfpe.installed) return;
  const state = (window.__dfpe = { installed: true, zoomToCursor: false, controls: null });
  const DOLLY_SPEED = __DOLLY_SPEED__;
  const PHOTO_NODES = __PHOTO_NODES__;
  const MIPMAPS_ABOVE = __MIPMAPS_ABOVE__;

  function viewerMutable() {
    const canvases = Array.from(document.querySelectorAll("canvas"));
    for (const c of canvases) {
      const key = Object.keys(c).find((k) => k.startsWith("__reactFiber$"));
      let f = key ? c[key] : null;
      while (f) {
        const v = f.memoizedProps && f.memoizedProps.value;
        if (v && v.mutable && v.mutable.current && "cameraControl" in v.mutable.current) return v.mutable.current;
        f = f.return;
      }
    }
    return null;
  }

  state.wanted = true;  // bench.zoom turns it off to time viser's own centre zoom
  state.setZoomToCursor = (on) => { state.wanted = !!on; applyZoomToCursor(); };
  function applyZoomToCursor() {
    const m = viewerMutable();
    const ctl = m && m.cameraControl;
    if (!ctl) return false;
    if (ctl.dollyToCursor !== state.wanted) ctl.dollyToCursor = state.wanted;
    if (ctl.dollySpeed !== DOLLY_SPEED) ctl.dollySpeed = DOLLY_SPEED;
    state.controls = ctl;
    state.zoomToCursor = ctl.dollyToCursor === true;
    return state.zoomToCursor;
  }
  // The controls are created after the first render and again if React remounts them.
  setInterval(() => { applyZoomToCursor(); hookPhotoTextures(); }, 500);
  applyZoomToCursor();

  // The photo's texture and material, set before three.js first uploads or draws them: the
  // check runs at the start of every render (scene.onBeforeRender), so a new texture never
  // reaches the GPU with viser's settings. three.js constants: LinearFilter 1006,
  // LinearMipmapLinearFilter 1008 (its Texture default).
  state.photoTextures = "auto";
  state.photos = {};  // per node: what its texture is now (the tests read it)
  state.early = { seq: 0, shown: 0, reused: 0, bitmap: null, bitmapSeq: 0, format: "jpeg" };
  state.setPhotoTextures = (mode) => {
    state.photoTextures = ["viser", "texture"].includes(mode) ? mode : "auto";
    const m = viewerMutable();
    if (m) m.requestRender();  // the shown photo is redrawn with the mode's settings now
  };
  function tunePhotos(m) {
    const canvas = m.canvas;
    for (const name of PHOTO_NODES) {
      const group = m.nodeRefFromName && m.nodeRefFromName[name];
      if (!group) { delete state.photos[name]; continue; }
      group.traverse((o) => {
        const mat = o.material, tex = mat && mat.map;
        if (!tex || !tex.image || !tex.image.width) return;
        const mode = state.photoTextures === "viser" ? "viser" : "auto";
        const e = state.early;
        if (name === PHOTO_NODES[0] && !tex.__dfpeSeen && state.photoTextures === "auto" && e.bitmap
            && e.bitmapSeq === e.seq && tex.image instanceof HTMLImageElement
            && tex.image.naturalWidth === e.bitmap.width && tex.image.naturalHeight === e.bitmap.height) {
          tex.image = e.bitmap;  // viser's texture of the bytes already decoded: no second decode
          tex.flipY = false;  // the bitmap is decoded flipped, as three.js flips an <img>
          tex.needsUpdate = true;
          e.reused += 1;
        }
        tex.__dfpeSeen = true;
        if (tex.__dfpe !== mode) {
          const big = !canvas || tex.image.width > MIPMAPS_ABOVE * canvas.width
            || tex.image.height > MIPMAPS_ABOVE * canvas.height;
          const mip = mode === "viser" || (big && name === PHOTO_NODES[0]);
          tex.generateMipmaps = mip;
          tex.minFilter = mip ? 1008 : 1006;
          tex.needsUpdate = true;  // a fresh texture is uploaded once either way
          tex.__dfpe = mode;
        }
        if (mat.__dfpe !== mode) {
          mat.transparent = mode === "viser";
          mat.needsUpdate = true;
          mat.__dfpe = mode;
        }
        state.photos[name] = { width: tex.image.width, height: tex.image.height, mipmaps: tex.generateMipmaps,
          transparent: mat.transparent, uuid: tex.uuid, bitmap: tex.image instanceof ImageBitmap, canvas: canvas ? [canvas.width, canvas.height] : null };
      });
    }
  }
  // The photo's bytes as they are queued: decoded at once, shown on the current texture.
  function earlyPhoto(m, msg) {
    if (!msg || msg.name !== PHOTO_NODES[0]) return;
    const e = state.early;
    if (msg.type === "ImageMessage") {  // a new node (a new size): viser's own path
      e.seq += 1;
      e.format = (msg.props && msg.props._format) || e.format;
      return;
    }
    const u = msg.type === "SceneNodeUpdateMessage" ? msg.updates : null;
    if (!u || !(u._data instanceof Uint8Array)) return;
    const seq = (e.seq += 1);
    e.format = u._format || e.format;
    if (state.photoTextures !== "auto") return;
    const arrived = performance.now();
    createImageBitmap(new Blob([u._data], { type: "image/" + e.format }),
      { imageOrientation: "flipY", colorSpaceConversion: "none", premultiplyAlpha: "none" }).then((bmp) => {
      if (seq !== e.seq) return;  // a newer photo is on its way
      e.bitmap = bmp;
      e.bitmapSeq = seq;
      e.last = { arrived, decoded: performance.now(), swapped: false };
      const group = m.nodeRefFromName && m.nodeRefFromName[PHOTO_NODES[0]];
      let mesh = null;
      if (group) group.traverse((o) => { if (!mesh && o.material && o.material.map) mesh = o; });
      const tex = mesh && mesh.material.map;
      const w = tex && tex.image && (tex.image.naturalWidth || tex.image.width);
      const h = tex && tex.image && (tex.image.naturalHeight || tex.image.height);
      if (!tex || w !== bmp.width || h !== bmp.height) return;  // only a same-size swap
      tex.image = bmp;
      tex.flipY = false;
      tex.needsUpdate = true;
      e.shown += 1;
      e.last.swapped = true;
      m.requestRender();
    }, (err) => { state.photoError = String(err); });
  }
  function watchPhotoMessages(m) {
    const q = m.messageQueue;
    if (!q || q.__dfpe) return;
    const push = q.push;
    q.push = function (...msgs) {
      for (const msg of msgs) {
        try { earlyPhoto(m, msg); } catch (err) { state.photoError = String(err); }
      }
      return push.apply(this, msgs);
    };
    q.__dfpe = true;
  }
  function hookPhotoTextures() {
    const m = viewerMutable();
    if (m) watchPhotoMessages(m);
    const scene = m && m.scene;
    if (!scene || scene.__dfpeHooked) return;
    const before = scene.onBeforeRender;
    scene.onBeforeRender = function (...args) {
      try { tunePhotos(m); } catch (e) { state.photoError = String(e); }
      return before.apply(this, args);
    };
    scene.__dfpeHooked = true;
    state.photoHook = true;
  }
  hookPhotoTextures();

  // A chosen dropdown option hands the keyboard back to the hotkeys: Mantine keeps (and may
  // take back) the focus after a choice, so blur it for a moment after the click ...
  function isClosedDropdown(el) {
    return el && el.tagName === "INPUT" && el.getAttribute("role") === "combobox" &&
      el.getAttribute("aria-expanded") !== "true";
  }
  document.addEventListener("click", (e) => {
    const opt = e.target && e.target.closest && e.target.closest("[role='option']");
    if (!opt) return;
    for (const ms of [30, 120, 300, 600]) {
      setTimeout(() => {
        const a = document.activeElement;
        if (isClosedDropdown(a)) a.blur();
      }, ms);
    }
  }, true);
  // ... and a hotkey letter typed into a closed dropdown anyway is handed on to the hotkeys.
  document.addEventListener("keydown", (e) => {
    if (!isClosedDropdown(e.target) || e.ctrlKey || e.metaKey || e.altKey || e.key.length !== 1) return;
    e.preventDefault();
    e.stopPropagation();
    e.target.blur();
    document.body.dispatchEvent(new KeyboardEvent("keydown", {
      key: e.key, code: e.code, shiftKey: e.shiftKey, bubbles: true, cancelable: true }));
  }, true);

  // Arrow keys on a focused slider move the slider, not the image (the hotkeys listen on
  // <html>; React's slider handler runs at #root, below <body>, so stopping here is between).
  document.body.addEventListener("keydown", (e) => {
    if (e.target && e.target.closest && e.target.closest("[role='slider']")) e.stopPropagation();
  });

  // The app's hotkeys among viser's camera keys end at <html> (viser's hotkeys listen there,
  // its keyboard camera on the document below): this listener is added after viser's.
  const APP_CAMERA_KEYS = new Set(__APP_CAMERA_KEYS__);
  function stopCameraKey(e) {
    if (e.ctrlKey || e.metaKey || e.altKey || !APP_CAMERA_KEYS.has(e.code)) return;
    if (state.photoTextures !== "auto") return;  // bench.app's other paths (set below)
    const t = e.target;
    if (t && (t.tagName === "INPUT" || t.tagName === "TEXTAREA" || t.isContentEditable)) return;
    e.stopPropagation();
    state.cameraKeysStopped = (state.cameraKeysStopped || 0) + 1;
  }
  document.documentElement.addEventListener("keydown", stopCameraKey);
  document.documentElement.addEventListener("keyup", stopCameraKey);

  // Enter in the "Jump to" box presses Go (after viser's 50 ms input throttle has sent the text).
  document.addEventListener("keydown", (e) => {
    if (e.key !== "Enter" || !e.target || e.target.tagName !== "INPUT") return;
    let node = e.target, label = null;
    for (let i = 0; i < 8 && node && !label; i++) {
      node = node.parentElement;
      label = node && Array.from(node.querySelectorAll("label")).find((l) => l.textContent.trim() === "Jump to");
    }
    if (!label) return;
    e.preventDefault();
    const input = e.target;
    setTimeout(() => input.blur(), 130);  // and the hotkeys work at once on the new image
    const go = Array.from(document.querySelectorAll("button")).find((b) => b.textContent.trim() === "Go");
    if (go) setTimeout(() => go.click(), 120);
  }, true);
})();
"""


#: viser 1.1.1's keyboard camera keys (``event.code``; CameraControls.tsx CAMERA_MOVEMENT_KEYS).
VISER_CAMERA_KEYS = ("KeyW", "KeyA", "KeyS", "KeyD", "KeyQ", "KeyE", "ArrowUp", "ArrowDown", "ArrowLeft", "ArrowRight")


def app_camera_keys() -> list[str]:
    """The ``event.code`` of every plain app hotkey that viser would also take for the camera."""
    from .actions import ACTIONS

    codes = set()
    for action in ACTIONS.values():
        for key, mod in action.keys:
            if mod is not None:
                continue
            code = f"Key{key.upper()}" if len(key) == 1 and key.isalpha() else \
                {"arrowleft": "ArrowLeft", "arrowright": "ArrowRight", "arrowup": "ArrowUp", "arrowdown": "ArrowDown"}.get(key)
            if code in VISER_CAMERA_KEYS:
                codes.add(code)
    return sorted(codes)


def install(client: Any) -> None:
    """Send the script to one browser tab (viser runs it with ``new Function``)."""
    try:
        from viser import _messages

        source = (SCRIPT.replace("__DOLLY_SPEED__", repr(float(DOLLY_SPEED)))
                  .replace("__PHOTO_NODES__", json.dumps(list(PHOTO_NODES)))
                  .replace("__MIPMAPS_ABOVE__", repr(float(MIPMAPS_ABOVE)))
                  .replace("__APP_CAMERA_KEYS__", json.dumps(app_camera_keys())))
        client.scene._websock_interface.queue_message(_messages.RunJavascriptMessage(source=source))
    except Exception:  # noqa: BLE001 - a viser without this message: centre zoom, as before
        log.warning("client %s: browser helpers not installed", getattr(client, "client_id", "?"), exc_info=True)
