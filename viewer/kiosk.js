/* kites: a page that finds its viewer again by itself (viewer/page.py) */
(() => {
  // 1. Retry without focus. viser's page retries a lost connection only while
  // document.hasFocus() is true, and calls it nowhere else: a kiosk, a CAVE wall or a
  // second monitor would stay dark after the viewer restarts. The browser's own answer
  // stays as document.kitesHasFocus().
  Document.prototype.kitesHasFocus = Document.prototype.hasFocus;
  Document.prototype.hasFocus = function () {
    return true;
  };

  // 2. One try at a time, made when the viewer answers. While disconnected, viser's
  // page asks its websocket worker for a new socket every second, and the worker closes
  // the one before, opened or not. Chromium counts each closed try as failed, and once
  // they outnumber the opened ones sixteen to one holds every new socket back one to five
  // seconds (services/network/websocket_throttler.cc, CalculateDelay), so each was closed
  // before it opened: a page whose viewer was gone 35 s stayed dark for 167 s beside a
  // viewer that served. Here a retry reaches the worker only when no try is out and a
  // plain request to the viewer was answered (its folder serves PROBE); requests are not
  // counted against sockets.
  const PROBE = "kites-alive"; // viewer/page.py PROBE
  const PROBE_MS = 3000; // a request unanswered this long: the viewer is not there
  const TRY_MS = 10000; // a try with no word this long is taken for lost (the worker gives up at 5 s)
  const Native = window.Worker;
  window.Worker = class extends Native {
    constructor(...args) {
      super(...args);
      this.kitesTryAt = null; // performance.now() of the try that is out
      this.kitesProbing = false;
      this.addEventListener("message", (event) => {
        const type = event.data && event.data.type;
        if (type === "connected" || type === "closed") this.kitesTryAt = null;
      });
    }

    postMessage(message, ...rest) {
      if (!message || message.type !== "retry") return super.postMessage(message, ...rest);
      const out = this.kitesTryAt !== null && performance.now() - this.kitesTryAt < TRY_MS;
      if (this.kitesProbing || out) return undefined;
      this.kitesProbing = true;
      // (a browser without AbortSignal.timeout, an older phone's, asks without a time limit)
      const signal = AbortSignal.timeout ? AbortSignal.timeout(PROBE_MS) : undefined;
      fetch(`${PROBE}?t=${Date.now()}`, { cache: "no-store", signal })
        .then((answer) => {
          if (answer.ok) {
            this.kitesTryAt = performance.now();
            super.postMessage(message, ...rest);
          }
        })
        .catch(() => {})
        .finally(() => {
          this.kitesProbing = false;
        });
      return undefined;
    }
  };
})();
