/* kites: a CAVE wall, the scene drawn off-axis from the tracked head (viewer/walls.py) */
(() => {
  // The viewer sets this page's camera at the head, looking straight at the screen (along its
  // normal, its up up); then it stores the screen's edges as seen from the head under KEY
  // (viser's localStorage message, in the same batch, which viser's page writes with its own
  // prefix). Here three.js's renderer (viser's page is react-three-fiber's) draws that camera
  // through Kooima's frustum instead of its symmetric one: the screen's edges at the near plane
  // (cave/projection.py's off_axis_matrix, in the camera's own axes). The canvas is the window,
  // of the screen's shape (a window of another shape stretches it across), so it is never
  // resized for a pose and draws no pixel that is not shown.
  const KEY = "viser-user:kites-wall";
  const wall = (window.kitesWall = Object.assign(window.kitesWall || {}, {
    extents: null, // {left, right, bottom, top, distance} m, in the screen's plane from the eye's foot; fov rad
    // [the pose's time at its source, the first frame after it, the next frame, its arrival (unix s), and
    // whether the canvas was resized for it (then it is drawn in the next frame, else in the first)]
    log: [],
    applied: 0, // how many poses were applied
  }));
  const nowS = () => Date.now() / 1000; // the system clock, as the pose's source stamps it (same machine: the same clock)

  // A wall draws in software on a machine without a GPU: its canvas has no multisampling (four
  // samples a pixel took half of each frame's time in Mesa's llvmpipe), and its drawing buffer is
  // not kept between frames (the page redraws it whole every frame it changes).
  const getContext = HTMLCanvasElement.prototype.getContext;
  HTMLCanvasElement.prototype.getContext = function (kind, attributes) {
    if (kind === "webgl2" || kind === "webgl") {
      attributes = Object.assign({}, attributes, { antialias: false, preserveDrawingBuffer: false });
    }
    return getContext.call(this, kind, attributes);
  };

  // three.js announces each renderer it makes to its developer tools' hook, if one is there.
  const hook = (window.__THREE_DEVTOOLS__ = window.__THREE_DEVTOOLS__ || new EventTarget());
  hook.addEventListener("observe", (event) => {
    const renderer = event.detail;
    if (!renderer || !renderer.isWebGLRenderer || renderer.kitesWall) return;
    renderer.kitesWall = true;
    const render = renderer.render;
    renderer.render = function (scene, camera) {
      // the page's own picture (not a render target's: an environment map's faces, a shadow)
      if (camera.isPerspectiveCamera && this.getRenderTarget() === null) adopt(camera);
      // viser's grids (the room's floor and the ground: a shader over every pixel they cover) took half
      // of a wall's frame in software rendering, and the 50 ms from head to redraw needs it: a wall
      // draws the kites, the room's edges and the world, not the grids.
      scene.traverse(hideGrid);
      return render.call(this, scene, camera);
    };
    // viser lowers the pixel ratio when frames are slow: each change is a drawing buffer resized
    // and a picture blurred, and a wall's frame is cheap enough at the window's own ratio.
    const setPixelRatio = renderer.setPixelRatio;
    renderer.setPixelRatio = function () {
      return setPixelRatio.call(this, window.devicePixelRatio);
    };
  });

  function hideGrid(o) {
    if (o.isMesh && o.visible && o.material && o.material.type === "ShaderMaterial") o.visible = false;
  }

  // The page's camera keeps Kooima's frustum whenever anything updates its projection (viser does at
  // every field of view it is sent, react-three-fiber at every resize), so that whatever reads it
  // before the frame is drawn reads the frustum that is drawn.
  let adopted = null; // three.js's camera of the page's picture
  function adopt(camera) {
    if (adopted === camera) return;
    adopted = camera;
    const update = camera.updateProjectionMatrix;
    camera.updateProjectionMatrix = function () {
      update.call(this);
      if (wall.extents) offAxis(this, wall.extents);
    };
    camera.updateProjectionMatrix();
  }

  function offAxis(camera, e) {
    const k = camera.near / e.distance;
    // in the renderer's depth convention, as three.js's own update writes it (a reversed depth buffer)
    camera.projectionMatrix.makePerspective(e.left * k, e.right * k, e.top * k, e.bottom * k, camera.near, camera.far,
                                            camera.coordinateSystem, camera.reversedDepth);
    camera.projectionMatrixInverse.copy(camera.projectionMatrix).invert();
  }

  // viser's scene canvas (the largest) and the box react-three-fiber measures to size it: its nearest
  // ancestor placed absolutely, found once (then it is placed fixed, here) while the canvas stays
  let found = null;
  function parts() {
    if (found && found.canvas.isConnected) return found;
    const canvases = [...document.querySelectorAll("canvas")];
    if (!canvases.length) return null;
    const canvas = canvases.reduce((a, b) => (b.width * b.height > a.width * a.height ? b : a));
    let box = canvas.parentElement;
    while (box && !box.classList.contains("kites-wall-box") && getComputedStyle(box).position !== "absolute") {
      box = box.parentElement;
    }
    found = box ? { canvas, box } : null;
    if (found) {
      // viser's page restyles these as it renders: whatever it changes of ours is put back
      const again = new MutationObserver(() => {
        if (wall.extents && (canvas.style.transform !== wall.transform || box.style.position !== "fixed")) apply();
      });
      again.observe(canvas, { attributes: true, attributeFilter: ["style"] });
      again.observe(box, { attributes: true, attributeFilter: ["style"] });
    }
    return found;
  }

  function apply() {
    const e = wall.extents;
    if (!e) return;
    const got = parts();
    if (!got || got.canvas.width === 0) {
      requestAnimationFrame(apply); // viser's page has not drawn its canvas yet
      return;
    }
    const { canvas, box } = got;
    box.classList.add("kites-wall-box");
    box.style.transition = "none"; // viser eases this box's left and right: a wall moves at once
    const w = window.innerWidth;
    const h = window.innerHeight;
    // the window's height, and as wide as the screen is at that scale; stretched across to the window
    const width = (h * (e.right - e.left)) / (e.top - e.bottom);
    const size = `${width}px x ${h}px`;
    wall.resized = size !== wall.size;
    wall.size = size;
    Object.assign(box.style, {
      position: "fixed",
      inset: "auto",
      left: "0px",
      top: "0px",
      width: `${width}px`,
      height: `${h}px`,
    });
    for (let el = canvas.parentElement; el && el !== box; el = el.parentElement) el.style.overflow = "visible";
    const stretch = w / width; // 1 when the window has the screen's aspect
    wall.transform = Math.abs(stretch - 1) < 1e-6 ? "" : `scaleX(${stretch})`;
    if (canvas.style.transformOrigin !== "0px 0px") canvas.style.transformOrigin = "0 0";
    if (canvas.style.transform !== wall.transform) canvas.style.transform = wall.transform;
  }

  const setItem = Storage.prototype.setItem;
  Storage.prototype.setItem = function (key, value) {
    const out = setItem.call(this, key, value);
    if (key === KEY) {
      try {
        const pose = JSON.parse(value);
        wall.extents = pose;
        wall.applied += 1;
        if (adopted) adopted.updateProjectionMatrix(); // for this frame (viser applies messages before it draws)
        const arrived = nowS();
        apply();
        const resized = wall.resized;
        requestAnimationFrame(() => {
          const first = nowS();
          requestAnimationFrame(() => {
            wall.log.push([pose.time, first, nowS(), arrived, resized]);
            if (wall.log.length > 10000) wall.log.splice(0, 5000);
          });
        });
      } catch (error) {
        console.warn("kites wall: screen edges it cannot read", error);
      }
    }
    return out;
  };
  window.addEventListener("resize", apply);
  // A wall shows the scene only: everything of viser's page but the canvases is hidden (its panel,
  // notices, buttons and logo, and whatever it adds later), and nothing scrolls.
  const style = document.createElement("style");
  style.textContent =
    "html, body { overflow: hidden !important; }" +
    "body * { visibility: hidden !important; }" +
    ".kites-wall-box canvas { visibility: visible !important; }"; // not viser's logo in the box's corner
  document.head.appendChild(style);
})();
