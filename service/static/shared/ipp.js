// What the operator console and the annotator page share, loaded by both before their own
// script: the API error, the one way to call the API (bearer token, unreachable server),
// where the token is kept, the status line and signing out.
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

  return {
    ApiError, api, setStatus, setUnreachable, setUp, signOut, token, keepToken, forgetToken,
  };
})();
