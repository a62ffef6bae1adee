// What the operator console and the annotator page share, loaded by both before their own
// script: the API error, the one way to call the API (bearer token, unreachable server),
// where the token is kept, the status line, signing out, and the display palettes.
//
// The token is kept in sessionStorage only: this tab, until it closes or signs out. It
// never goes to localStorage (every tab and every later visit would find it on disk).
//
// The 401/403 rule, the same on both pages:
//   401: the token is unknown, revoked or malformed: it can never work again, so the page
//        signs out, saying why.
//   403: the token is valid but its role may not do this: the page says so where the call
//        was made and stays signed in (the token works for what its role may do). Whether a
//        role may use the page at all is the page's sign-in check (GET /me), not this rule.
"use strict";

const IPP = (() => {
  class ApiError extends Error {
    constructor(status, body) {
      super((body && body.detail) || `HTTP ${status}`);
      this.status = status;
      this.kind = body && body.error;
    }
  }

  const UNREACHABLE = "the server is unreachable; retrying";
  const FORBIDDEN = "your token's role may not do this";

  // ---- the token: this tab only ----

  let tokenKey = null;
  let onSignOut = () => {};

  const token = () => (tokenKey === null ? null : sessionStorage.getItem(tokenKey));

  function keepToken(value) {
    sessionStorage.setItem(tokenKey, value);
  }

  function forgetToken() {
    sessionStorage.removeItem(tokenKey);
    localStorage.removeItem(tokenKey); // where an older page kept it: not on disk any more
  }

  // ``key``: the page's sessionStorage key; ``signedOut(reason)``: what the page does once
  // the token is forgotten (show its sign-in form, drop what it showed).
  function setUp({ key, signedOut }) {
    tokenKey = key;
    onSignOut = signedOut;
    const old = localStorage.getItem(key);
    localStorage.removeItem(key);
    if (old !== null && sessionStorage.getItem(key) === null) keepToken(old); // moved once
  }

  function signOut(reason = "") {
    forgetToken();
    onSignOut(reason);
  }

  // ---- the status line and the unreachable banner ----

  const byId = (id) => document.getElementById(id);
  let unreachable = false;

  // ``text`` in the page's #status line; an error said while the server is unreachable goes
  // when it answers again.
  function setStatus(text, isError = false) {
    const el = byId("status");
    if (!el) return;
    el.textContent = text;
    el.classList.toggle("error", isError);
    delete el.dataset.unreachable;
    if (isError && unreachable) el.dataset.unreachable = "1";
  }

  function setUnreachable(now) {
    if (unreachable === now) return;
    unreachable = now;
    const banner = byId("unreachable");
    if (banner) banner.hidden = !now;
    const status = byId("status");
    if (!now && status && status.dataset.unreachable) setStatus("");
  }

  // ---- the API ----

  // One call with the tab's token. Resolves to the response when it is OK; throws ApiError:
  // status undefined when no answer came (the server is unreachable), else the server's
  // status and detail. A 401 signs out (see the rule above); a 403 only throws.
  async function api(method, path, { json, body, headers = {}, signal, keepalive = false } = {}) {
    const init = {
      method, signal, keepalive, headers: { Authorization: `Bearer ${token()}`, ...headers },
    };
    if (json !== undefined) {
      init.body = JSON.stringify(json);
      init.headers["Content-Type"] = "application/json";
    } else if (body !== undefined) {
      init.body = body;
    }
    let response;
    try {
      response = await fetch(path, init);
    } catch (error) {
      if (error.name === "AbortError") throw error;
      setUnreachable(true);
      throw new ApiError(undefined, { detail: UNREACHABLE });
    }
    setUnreachable(false);
    if (response.ok) return response;
    let detail = null;
    try { detail = await response.json(); } catch (_) { /* not JSON: keep the status */ }
    const error = new ApiError(response.status, detail);
    if (response.status === 401) signOut(error.message);
    else if (response.status === 403 && !(detail && detail.detail)) error.message = FORBIDDEN;
    throw error;
  }

  // ---- display palettes of the classes ----

  // Two palettes for the classes on the pages. "display" (the default) passes WCAG AA for
  // the labels drawn on it and keeps every pair of classes apart under protanopia,
  // deuteranopia and tritanopia (tests/pages/test_palette.py measures it); it is keyed by
  // the Potsdam class names, ``ink`` the label colour on each. "potsdam" is the area's own
  // class table (the Potsdam colours by default), which exported label PNGs always keep.
  // A class the display palette does not name keeps the area's colour in both.
  const PALETTES = /* palettes: JSON */ {
    "display": {
      "void": { "color": [0, 0, 0], "ink": "#ffffff" },
      "impervious surfaces": { "color": [210, 211, 212], "ink": "#000000" },
      "building": { "color": [31, 122, 187], "ink": "#ffffff" },
      "low vegetation": { "color": [156, 212, 145], "ink": "#000000" },
      "tree": { "color": [26, 93, 40], "ink": "#ffffff" },
      "car": { "color": [207, 130, 22], "ink": "#000000" },
      "clutter": { "color": [157, 53, 105], "ink": "#ffffff" }
    }
  } /* end palettes */;
  const PALETTE_KEY = "ipp.palette"; // a display choice, not a secret: kept for the browser

  const paletteName = () => (localStorage.getItem(PALETTE_KEY) === "potsdam" ? "potsdam" : "display");

  // Relative luminance and contrast as WCAG 2 defines them.
  function luminance([r, g, b]) {
    const lin = (c) => (c / 255 <= 0.04045 ? c / 255 / 12.92 : ((c / 255 + 0.055) / 1.055) ** 2.4);
    return 0.2126 * lin(r) + 0.7152 * lin(g) + 0.0722 * lin(b);
  }
  const contrast = (a, b) => {
    const [hi, lo] = [luminance(a), luminance(b)].sort((x, y) => y - x);
    return (hi + 0.05) / (lo + 0.05);
  };
  // Black or white, whichever reads better on ``rgb`` (at least 4.58:1 on any colour).
  const inkOn = (rgb) => (contrast(rgb, [0, 0, 0]) >= contrast(rgb, [255, 255, 255]) ? "#000000" : "#ffffff");

  // {color, ink} of one of the area's classes ({id, name, color}) in the chosen palette.
  function classStyle(cls, name = paletteName()) {
    const known = name === "display" && PALETTES.display[cls.name.toLowerCase()];
    if (known) return { color: known.color, ink: known.ink };
    return { color: cls.color, ink: inkOn(cls.color) };
  }

  // The palette select in the page's header (#palette): shows the choice, keeps a change,
  // then calls ``changed(name)``.
  function paletteSelect(changed) {
    const select = byId("palette");
    if (!select) return;
    select.value = paletteName();
    select.addEventListener("change", () => {
      localStorage.setItem(PALETTE_KEY, select.value);
      document.documentElement.dataset.palette = paletteName();
      changed(paletteName());
    });
    document.documentElement.dataset.palette = paletteName();
  }

  return {
    ApiError, api, setStatus, setUnreachable, setUp, signOut, token, keepToken, forgetToken,
    PALETTES, paletteName, paletteSelect, classStyle, contrast, inkOn,
  };
})();
