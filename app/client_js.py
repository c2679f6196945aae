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
  (``createImageBitmap``) and puts them on the photo's texture at once (the server swaps
  the texture of the mounted node, and for a photo of another size resizes its plane after
  the bytes, :data:`app.overlay.RESIZE_IN_PLACE`, and the page puts a plane of that size
  on with the texture, before viser's React commit makes its own); viser's own texture for the
  same bytes then gets that bitmap instead of decoding the JPEG again. Same bytes, same
  decoder: the pixels are those viser would show, only sooner.

* **Two stages, and viser's queue held while a photo decodes.** The server sends a next
  photo's preview (app.images.PREVIEW_SIDE) and, after the rest of the switch, the full
  texture, both as in-place updates of the photo node. The page decodes them one at a time,
  in order (one not started yet is skipped when a newer one makes it pointless), and puts
  each on the photo: on its texture when the size is the same, else on a texture of its own
  with a fresh source. From a photo's bytes on, everything the server sends is held back
  from viser's queue (and its render requests with it) until that photo is decoded, at most
  :data:`HOLD_MS`: the frame that applies the switch then draws the new photo with its
  overlays and panel text, instead of frames of the old photo drawn while the new one
  decodes. viser's own texture for the bytes then takes the page's texture's source and
  settings, which three.js treats as the same GPU texture: one upload per stage. A
  reconnect in that window (viser replays the server's scene into a cleared queue) drops
  what was held for the connection before, so it is never applied over the replay.
* **viser's empty background pass left out.** viser draws a plane over the whole view for a
  background image every frame; without one its shader discards every fragment (and writes
  the depth, which turns off early depth tests). While no background image is set the plane
  is hidden: the same pixels, one full-canvas pass fewer per software-rendered frame.

``window.__dfpe.setPhotoTextures("early")`` restores the path before the last two,
``"texture"`` the cheaper texture alone and ``"viser"`` viser's own path; bench.app times
them side by side (with the server's two stages on or off).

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
#: viser's queue is held at most this long for a photo being decoded (then it all goes through:
#: a safety net for a decode that never ends; an overloaded machine may take a few hundred ms).
HOLD_MS = 1000

SCRIPT = r"""
(function () {
  if (window.__dfpe && window.__dfpe.installed) return;
  const state = (window.__dfpe = { installed: true, zoomToCursor: false, controls: null });
  const DOLLY_SPEED = __DOLLY_SPEED__;
  const PHOTO_NODES = __PHOTO_NODES__;
  const MIPMAPS_ABOVE = __MIPMAPS_ABOVE__;
  const PREVIEW_SIDE = __PREVIEW_SIDE__;
  const HOLD_MS = __HOLD_MS__;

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
  // Modes (bench.app alternates them): "auto" the app's path; "early" the path before the
  // hold (decoded as it arrives, same-size swaps only); "texture" the cheaper texture alone;
  // "viser" viser's own.
  state.photoTextures = "auto";
  state.photos = {};  // per node: what its texture is now (the tests read it)
  state.early = { seq: 0, shown: 0, reused: 0, linked: 0, skipped: 0, doneSeq: 0, bitmap: null, bitmapSeq: 0,
    format: "jpeg", jobs: [], busy: false, own: null, retired: [], dispose: [], history: [], bitmaps: new Map(),
    releasedSeq: 0, nodeSeq: 0, kept: 0, plane: null, resized: 0 };
  state.hold = { msgs: [], timer: null, deferred: false, held: 0, timeouts: 0, dropped: 0, sender: null };
  state.mutable = () => viewerMutable();  // viser's mutable viewer state, for the tests
  state.setPhotoTextures = (mode) => {
    state.photoTextures = ["viser", "texture", "early"].includes(mode) ? mode : "auto";
    const m = viewerMutable();
    if (m) { releaseHeld(m, true); m.requestRender(); }  // the shown photo is redrawn with the mode's settings now
  };
  function photoMesh(m) {
    const group = m.nodeRefFromName && m.nodeRefFromName[PHOTO_NODES[0]];
    let mesh = null;
    if (group) group.traverse((o) => { if (!mesh && o.material && o.material.map) mesh = o; });
    return mesh;
  }
  function sizeOf(img) {
    return img ? [img.naturalWidth || img.width, img.naturalHeight || img.height] : [0, 0];
  }
  // viser's background-image plane fills the view every frame and, without a background
  // image, discards every fragment (its shader also writes the depth, which turns off early
  // depth tests): a full-canvas pass that draws nothing, a good part of a software-rendered
  // frame. It is left out of the frame while it is off, and drawn again once viser turns it on.
  function emptyBackground(m) {
    const mat = m.backgroundMaterial;
    if (!mat || !mat.uniforms || !mat.uniforms.enabled) return;
    let mesh = state.background;
    if (!mesh || mesh.material !== mat) {
      mesh = null;
      m.scene.traverse((o) => { if (!mesh && o.material === mat) mesh = o; });
      state.background = mesh;
    }
    if (!mesh) return;
    const skip = state.photoTextures === "auto" && !mat.uniforms.enabled.value;
    mesh.visible = !skip;
    state.backgroundSkipped = skip;
  }
  function tunePhotos(m) {
    emptyBackground(m);
    const pm = state.early.plane && photoMesh(m);
    if (pm && pm.geometry !== state.early.plane) { state.early.plane.dispose(); state.early.plane = null; }
    const canvas = m.canvas;
    const e = state.early;
    // textures of the photo's earlier stages, let go one frame after nothing drew them
    for (const t of e.dispose.splice(0)) t.dispose();
    e.dispose.push(...e.retired.splice(0));
    for (const name of PHOTO_NODES) {
      const group = m.nodeRefFromName && m.nodeRefFromName[name];
      if (!group) { delete state.photos[name]; continue; }
      group.traverse((o) => {
        const mat = o.material;
        let tex = mat && mat.map;
        if (!tex || !tex.image || !tex.image.width) return;
        const mode = state.photoTextures === "viser" ? "viser" : "auto";
        // viser's texture of bytes already decoded: no second decode (and, when the page's own
        // texture holds them, no second upload either: the same source and settings are the
        // same GPU texture to three.js). Its bytes are those of the photo message viser got last.
        const fresh = name === PHOTO_NODES[0] && !tex.__dfpeSeen && !tex.__dfpeOwn && tex.image instanceof HTMLImageElement;
        const bmp = !fresh ? null : state.photoTextures === "auto" ? e.bitmaps.get(e.releasedSeq)
          : state.photoTextures === "early" && e.bitmapSeq === e.seq ? e.bitmap : null;
        const own = e.own;
        if (fresh && state.photoTextures === "auto" && own && own.__dfpeSeq >= e.releasedSeq
            && !(bmp && tex.image.naturalWidth === bmp.width && tex.image.naturalHeight === bmp.height)) {
          // viser's texture of bytes older than the photo on screen (a preview's, loaded after
          // the full photo was decoded): the newer photo stays; viser's next texture takes it
          tex.__dfpeSeen = true;
          mat.map = own;
          tex = own;
          e.kept += 1;
        } else if (bmp && tex.image.naturalWidth === bmp.width && tex.image.naturalHeight === bmp.height) {
          if (state.photoTextures === "auto" && own && own.image === bmp && own.__dfpe !== undefined) {
            tex.source = own.source;
            tex.flipY = false;
            tex.generateMipmaps = own.generateMipmaps;
            tex.minFilter = own.minFilter;
            tex.__dfpe = own.__dfpe;
            e.linked += 1;
          } else {
            tex.image = bmp;
            tex.flipY = false;  // the bitmap is decoded flipped, as three.js flips an <img>
            tex.needsUpdate = true;
            e.reused += 1;
          }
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
          transparent: mat.transparent, uuid: tex.uuid, bitmap: tex.image instanceof ImageBitmap,
          own: !!tex.__dfpeOwn, canvas: canvas ? [canvas.width, canvas.height] : null };
      });
    }
    const mesh = photoMesh(m);
    if (e.own && (!mesh || mesh.material.map !== e.own)) { e.retired.push(e.own); e.own = null; }
  }
  // Width × height of a JPEG from its frame header (null when not found).
  function jpegSize(d) {
    if (!(d instanceof Uint8Array) || d[0] !== 0xff || d[1] !== 0xd8) return null;
    let i = 2;
    while (i + 9 < d.length) {
      if (d[i] !== 0xff) { i += 1; continue; }
      const mk = d[i + 1];
      if (mk === 0xff) { i += 1; continue; }
      if (mk === 0x01 || (mk >= 0xd0 && mk <= 0xd8)) { i += 2; continue; }
      if (mk >= 0xc0 && mk <= 0xcf && mk !== 0xc4 && mk !== 0xc8 && mk !== 0xcc) {
        return [(d[i + 7] << 8) | d[i + 8], (d[i + 5] << 8) | d[i + 6]];
      }
      i += 2 + ((d[i + 2] << 8) | d[i + 3]);
    }
    return null;
  }
  const isPreview = (job) => !!job.size && Math.max(job.size[0], job.size[1]) <= PREVIEW_SIDE;
  // The photo's bytes as they are queued: decoded at once off the main thread. Returns the
  // photo's sequence number when viser's queue is to be held until that photo is on screen.
  function earlyPhoto(m, msg) {
    if (!msg || msg.name !== PHOTO_NODES[0]) return 0;
    const e = state.early;
    if (msg.type === "ImageMessage") {  // a new node (a new size): viser's own path
      e.seq += 1;
      e.nodeSeq = e.seq;  // photos decoded for the node before it are not put on this one
      e.format = (msg.props && msg.props._format) || e.format;
      return 0;
    }
    const u = msg.type === "SceneNodeUpdateMessage" ? msg.updates : null;
    if (!u || !(u._data instanceof Uint8Array)) return 0;
    const seq = (e.seq += 1);
    e.format = u._format || e.format;
    if (state.photoTextures === "early") { earlySameSize(m, seq, u._data); return 0; }
    if (state.photoTextures !== "auto") return 0;
    e.jobs.push({ seq, data: u._data, format: e.format, arrived: performance.now(), size: e.format === "jpeg" ? jpegSize(u._data) : null });
    decodeNext(m);
    return seq;
  }
  // One decode at a time, in order: a preview (long side ≤ PREVIEW_SIDE) first, its full
  // photo after it. One not yet started is skipped when a newer one makes it pointless: a
  // full photo by any newer one, a preview by a newer preview.
  function decodeNext(m) {
    const e = state.early;
    if (e.busy) return;
    while (e.jobs.length > 1 && (!isPreview(e.jobs[0]) || e.jobs.slice(1).some(isPreview))) {
      e.jobs.shift();
      e.skipped += 1;
    }
    const job = e.jobs.shift();
    if (!job) return;
    e.busy = true;
    job.started = performance.now();
    Promise.resolve().then(() => createImageBitmap(new Blob([job.data], { type: "image/" + job.format }),
      { imageOrientation: "flipY", colorSpaceConversion: "none", premultiplyAlpha: "none" })).then((bmp) => {
      try { showBitmap(m, job, bmp); } catch (err) { state.photoError = String(err); }
    }, (err) => { state.photoError = String(err); }).finally(() => {
      e.busy = false;
      e.doneSeq = Math.max(e.doneSeq, job.seq);
      releaseHeld(m, false);
      decodeNext(m);
    });
  }
  // A decoded photo on the photo node, on a texture of its own.
  function showBitmap(m, job, bmp) {
    const e = state.early;
    if (state.photoTextures !== "auto" || job.seq < e.nodeSeq) return;
    const mesh = photoMesh(m);
    const tex = mesh && mesh.material.map;
    e.bitmap = bmp;
    e.bitmapSeq = job.seq;
    e.bitmaps.set(job.seq, bmp);
    for (const k of e.bitmaps.keys()) { if (e.bitmaps.size <= 4) break; e.bitmaps.delete(k); }
    const last = { seq: job.seq, size: [bmp.width, bmp.height], preview: isPreview(job), arrived: job.arrived,
      started: job.started, decoded: performance.now(), swapped: false };
    e.last = last;
    e.history.push(last);
    if (e.history.length > 20) e.history.shift();
    if (!tex || !tex.image) return;  // no photo node yet: viser's own path
    resizePlane(mesh, job.seq);
    // always a texture of its own with a fresh source (viser's texture for the same bytes
    // takes that source later; one shared with an older texture must not change under it)
    const t = new tex.constructor();
    t.copy(tex);
    t.source = new tex.source.constructor(bmp);
    t.flipY = false;
    t.needsUpdate = true;
    t.__dfpeOwn = true;
    t.__dfpeSeen = true;
    t.__dfpeSeq = job.seq;
    mesh.material.map = t;
    if (tex.__dfpeOwn) e.retired.push(tex);
    e.own = t;
    e.shown += 1;
    last.swapped = true;
  }
  // A photo of another size: the server sends the plane's new size right after the bytes,
  // and viser applies it in a React commit after the frame that shows the new texture. The
  // plane of that size is put on the mesh with the texture, so no frame shows the new photo
  // stretched over the old one's plane; viser's own plane of the same size replaces it.
  function resizePlane(mesh, seq) {
    const e = state.early, g = mesh.geometry, p = g && g.parameters;
    if (!p || !p.width || !p.height) return;
    // the size sent after this photo's bytes (and before the next photo's)
    const held = state.hold.msgs, at = held.findIndex((x) => x.seq === seq);
    let w = p.width, h = p.height;  // viser sends only the props that changed
    for (let i = at + 1; at >= 0 && i < held.length && !held[i].seq; i++) {
      const msg = held[i].msg;
      const u = msg && msg.type === "SceneNodeUpdateMessage" && msg.name === PHOTO_NODES[0] ? msg.updates : null;
      if (u && u.render_width) w = u.render_width;
      if (u && u.render_height) h = u.render_height;
    }
    if (w === p.width && h === p.height) return;
    mesh.geometry = new g.constructor(w, h);
    if (e.plane) e.plane.dispose();
    e.plane = mesh.geometry;
    e.resized += 1;
  }
  function earlySameSize(m, seq, data) {  // the "early" path, as it was
    const e = state.early;
    const arrived = performance.now();
    createImageBitmap(new Blob([data], { type: "image/" + e.format }),
      { imageOrientation: "flipY", colorSpaceConversion: "none", premultiplyAlpha: "none" }).then((bmp) => {
      if (seq !== e.seq) return;  // a newer photo is on its way
      e.bitmap = bmp;
      e.bitmapSeq = seq;
      e.last = { arrived, decoded: performance.now(), swapped: false };
      const mesh = photoMesh(m);
      const tex = mesh && mesh.material.map;
      const [w, h] = sizeOf(tex && tex.image);
      if (!tex || w !== bmp.width || h !== bmp.height) return;  // only a same-size swap
      tex.image = bmp;
      tex.flipY = false;
      tex.needsUpdate = true;
      e.shown += 1;
      e.last.swapped = true;
      m.requestRender();
    }, (err) => { state.photoError = String(err); });
  }
  // viser's queue held from a photo's bytes on, until that photo is decoded and on its
  // texture: the frame that applies the messages then draws the new photo (with the new
  // image's overlays and panel text), instead of frames of the old one drawn while the new
  // one decodes. At most HOLD_MS, then everything goes through.
  function armHold(m) {  // from the first photo still held
    const hold = state.hold;
    hold.timer = setTimeout(() => {
      hold.timer = null;
      hold.timeouts += 1;
      const e = state.early;
      hold.lastTimeout = { at: performance.now(), held: hold.msgs.map((h) => h.seq || h.msg.type),
        doneSeq: e.doneSeq, busy: e.busy, jobs: e.jobs.map((j) => j.seq) };
      releaseHeld(m, true);
    }, HOLD_MS);
  }
  // A reconnect: the held messages and the photos still to decode belong to the scene before.
  function dropHeld(m) {
    const hold = state.hold, e = state.early;
    hold.dropped += hold.msgs.length;
    hold.msgs.length = 0;
    if (hold.timer !== null) { clearTimeout(hold.timer); hold.timer = null; }
    hold.deferred = false;
    e.jobs.length = 0;
    e.nodeSeq = e.seq + 1;  // a decode still running is not put on the replayed photo node
  }
  function releaseHeld(m, all) {
    const hold = state.hold, e = state.early;
    let n = 0;
    while (hold.msgs.length) {
      const h = hold.msgs[0];
      if (!all && h.seq && h.seq > e.doneSeq) break;  // that photo is still being decoded
      hold.msgs.shift();
      if (h.seq) e.releasedSeq = h.seq;
      m.messageQueue.__dfpePush.call(m.messageQueue, h.msg);
      n += 1;
    }
    if ((n || !hold.msgs.length) && hold.timer !== null) { clearTimeout(hold.timer); hold.timer = null; }
    if (hold.msgs.length && hold.timer === null) armHold(m);
    if (n || hold.deferred) {
      hold.deferred = false;
      m.requestRender();
    }
  }
  function watchPhotoMessages(m) {
    const hold = state.hold;
    // a frame asked for while everything new is held would draw the old photo again (checked
    // again and again: viser sets requestRender anew when it remounts its canvas)
    const request = m.requestRender;
    if (request && !request.__dfpe) {
      const held = function (...args) {
        if (hold.msgs.length) { hold.deferred = true; return; }
        return request.apply(this, args);
      };
      held.__dfpe = true;
      m.requestRender = held;
    }
    const q = m.messageQueue;
    if (!q || q.__dfpe) return;
    const push = q.push;
    q.__dfpePush = push;
    q.push = function (...msgs) {
      // viser gives each connection a sendMessage of its own (WebsocketInterface.tsx) and
      // replays the server's scene into a cleared queue: what was held for the connection
      // before is older than that replay and must not be applied over it
      if (hold.msgs.length && hold.sender !== m.sendMessage) dropHeld(m);
      for (const msg of msgs) {
        let seq = 0;
        try { seq = earlyPhoto(m, msg); } catch (err) { state.photoError = String(err); }
        if (seq || hold.msgs.length) {
          if (!hold.msgs.length) hold.sender = m.sendMessage;
          hold.msgs.push({ msg, seq });
          hold.held += 1;
          if (hold.timer === null) armHold(m);
          continue;
        }
        push.call(this, msg);
      }
      return this.length;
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
    if (state.photoTextures === "viser" || state.photoTextures === "texture") return;  // bench.app's older paths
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

        from .images import PREVIEW_SIDE

        source = (SCRIPT.replace("__DOLLY_SPEED__", repr(float(DOLLY_SPEED)))
                  .replace("__PHOTO_NODES__", json.dumps(list(PHOTO_NODES)))
                  .replace("__MIPMAPS_ABOVE__", repr(float(MIPMAPS_ABOVE)))
                  .replace("__PREVIEW_SIDE__", str(int(PREVIEW_SIDE)))
                  .replace("__HOLD_MS__", str(int(HOLD_MS)))
                  .replace("__APP_CAMERA_KEYS__", json.dumps(app_camera_keys())))
        client.scene._websock_interface.queue_message(_messages.RunJavascriptMessage(source=source))
    except Exception:  # noqa: BLE001 - a viser without this message: centre zoom, as before
        log.warning("client %s: browser helpers not installed", getattr(client, "client_id", "?"), exc_info=True)
