/* kites: a CAVE wall, the scene drawn off-axis from the tracked head (viewer/walls.py) */
(() => {
  // The viewer sets this page's camera at the head, looking straight at the screen (along its
  // normal), with a vertical field of view that holds the whole screen; then it stores the
  // screen's edges as seen from the head under KEY (viser's localStorage message, which viser's
  // page writes with its own prefix). Here the canvas is made larger than the window and moved so
  // that the screen's part of the camera's picture fills the window exactly: the generalized
  // perspective projection (cave/projection.py, Crop: the same arithmetic, tested against it).
  const KEY = "viser-user:kites-wall";
  const wall = (window.kitesWall = Object.assign(window.kitesWall || {}, {
    extents: null, // {left, right, bottom, top, distance, half_width, half_height} m, in the screen's plane; fov rad
    // [the pose's time at its source, the first frame after it, the next frame, its arrival (unix s), and
    // whether the canvas was resized for it (then it is drawn in the next frame, else in the first)]
    log: [],
    applied: 0, // how many poses were applied
  }));
  const nowS = () => Date.now() / 1000; // the system clock, as the pose's source stamps it (same machine: the same clock)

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
    const sx = w / (e.right - e.left); // px a metre across the screen
    const sy = h / (e.top - e.bottom);
    // the camera's picture, in the screen's plane: the screen and a margin past it (cave.projection.picture)
    const halfW = e.half_width;
    const halfH = e.half_height;
    const stretch = sx / sy; // 1 when the window has the screen's aspect
    const size = `${2 * halfW * sy}px x ${2 * halfH * sy}px`;
    wall.resized = size !== wall.size;
    wall.size = size;
    Object.assign(box.style, {
      position: "fixed",
      inset: "auto",
      left: `${-(e.left + halfW) * sx}px`,
      top: `${-(halfH - e.top) * sy}px`,
      width: `${2 * halfW * sy}px`,
      height: `${2 * halfH * sy}px`,
    });
    for (let el = canvas.parentElement; el && el !== box; el = el.parentElement) el.style.overflow = "visible";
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
        console.warn("kites wall: a crop it cannot read", error);
      }
    }
    return out;
  };
  window.addEventListener("resize", apply);
  // A wall shows the scene only: everything of viser's page but the canvas's box is hidden (its
  // panel, notices and buttons, and whatever it adds later), and nothing scrolls.
  const style = document.createElement("style");
  style.textContent =
    "html, body { overflow: hidden !important; }" +
    "body * { visibility: hidden !important; }" +
    ".kites-wall-box, .kites-wall-box * { visibility: visible !important; }";
  document.head.appendChild(style);
})();
