// The annotator page: lease a task, show one queried pixel at a time, send answers in
// batches to the same REST API the oracle annotators use, then lease the next task.
//
// Every answer goes to an outbox in the browser's storage first and leaves it only when the
// server has acknowledged it, so answers survive a pause, a reload and an outage; the server
// acknowledges a re-sent batch it already has, so sending one twice is harmless. Nothing
// says "saved" before the server did.
//
// The API call, the token (this tab only), the status line and the 401/403 rule are the
// shared script's (/static/ipp.js, loaded first), the same as the console's.
"use strict";

const { api, setStatus } = IPP;

const TOKEN_KEY = "ipp.labeling.token";
const OUTBOX_PREFIX = "ipp.labeling.outbox."; // + the annotator's id: {task id: {query id: class}}
const BATCH = 20;            // answers per POST; the end of a task sends the rest
const MAX_BATCH = 500;       // the most answers one request may carry
const IDLE_POLL_MS = 10000;  // how often to look for new tasks when the queue is empty
const SAVE_EVERY_MS = 30000; // unsent answers are sent (and the lease renewed) this often
const RETRY_MS = [2000, 5000, 10000, 30000]; // waits between tries while the server is away
const ZOOM_RADIUS = 15;      // the inset shows (2r+1)² image pixels around the query

// What each class of the ISPRS Potsdam taxonomy covers (the areas' default classes), seen
// from above; an area with other class names shows its names only.
const CLASS_DEFINITIONS = {
  "impervious surfaces": "Sealed ground: roads, pavements, parking lots, paths and squares.",
  "building": "Roofs and walls of buildings, sheds and garages included.",
  "low vegetation": "Grass, lawns, shrubs, hedges and fields: plants below tree height.",
  "tree": "Tree crowns, their shadowed parts included.",
  "car": "Cars, vans, lorries and other vehicles, parked or moving.",
  "clutter": "Anything that is none of the above: water, bare soil, containers, tents, " +
    "sports courts, scaffolding, bins and other small objects.",
};

const $ = (id) => document.getElementById(id);

const state = {
  task: null,        // the leased task as the API returned it
  image: null,       // its frame, decoded
  queue: [],         // the task's open queries, in order
  index: 0,          // the query shown now; everything before it has been answered here
  me: null,          // the token's principal (GET /me): whose outbox this is
  outbox: {},        // task id -> {query id -> class id (null: unsure)}, not acknowledged yet
  sending: Promise.resolve(true),
  buttons: [],       // class buttons in shortcut order
  pollTimer: null,
  retryTimer: null,
  retries: 0,
  leasing: false,
  paused: false,
  pausedTask: null,  // the task Pause is handing back once its answers are acknowledged
  previous: null,    // the task finished last ({task, image, queue}): Undo goes back into it
  given: {},         // task id -> {query id -> class id}: the answers given on this page
  corrections: new Set(), // done tasks whose answers an Undo changes (no lease to renew)
};

function show(section) {
  for (const id of ["login", "idle", "work"]) $(id).hidden = id !== section;
  const signedIn = section !== "login";
  $("signout").hidden = !signedIn;
  $("pause").hidden = section !== "work";
}

function showIdle(title, text, { resume = false } = {}) {
  $("idle-title").textContent = title;
  $("idle-text").textContent = text;
  $("resume").hidden = !resume;
  show("idle");
}

function plural(n, word) { return `${n} ${word}${n === 1 ? "" : "s"}`; }

// ---- the outbox: answers kept in this browser until the server acknowledges them ----

function outboxKey() { return OUTBOX_PREFIX + state.me.id; }

function loadOutbox() {
  try {
    state.outbox = JSON.parse(localStorage.getItem(outboxKey()) || "{}") || {};
  } catch (_) {
    state.outbox = {};
  }
}

function storeOutbox() {
  for (const [taskId, answers] of Object.entries(state.outbox)) {
    if (Object.keys(answers).length === 0) delete state.outbox[taskId];
  }
  try {
    if (Object.keys(state.outbox).length) localStorage.setItem(outboxKey(), JSON.stringify(state.outbox));
    else localStorage.removeItem(outboxKey());
  } catch (_) {
    setStatus("This browser does not keep unsent answers (its storage is full or off).", true);
  }
}

function unsent(taskId) { return Object.keys(state.outbox[taskId] || {}).length; }

function unsentTotal() {
  return Object.values(state.outbox).reduce((n, answers) => n + Object.keys(answers).length, 0);
}

function keep(taskId, queryId, classId) {
  (state.outbox[taskId] ||= {})[queryId] = classId;
  (state.given[taskId] ||= {})[queryId] = classId;
  storeOutbox();
}

// ---- signing in and out ----

// The token is forgotten (IPP.signOut: the button, a 401, a token of another role).
function signedOut(reason) {
  // The outbox stays in storage under the annotator's id: it is sent at their next sign-in.
  const kept = state.me ? unsentTotal() : 0;
  state.me = null;
  state.outbox = {};
  state.task = null;
  state.pausedTask = null;
  state.previous = null;
  state.given = {};
  clearTimeout(state.pollTimer);
  clearTimeout(state.retryTimer);
  state.retryTimer = null;
  const note = kept
    ? ` ${plural(kept, "answer")} not saved yet are kept in this browser; they are sent when you sign in again.`
    : "";
  $("login-error").textContent = ((reason || "") + note).trim();
  $("who").textContent = "";
  show("login");
  $("token").focus();
}

$("login-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const token = $("token").value.trim();
  if (!token) return;
  IPP.keepToken(token);
  $("token").value = "";
  $("login-error").textContent = "";
  start();
});

$("signout").addEventListener("click", async () => {
  await flush();
  IPP.signOut("");
});

// Who the token is (its outbox is theirs), then its unsent answers, then work.
async function start() {
  clearTimeout(state.pollTimer);
  let me;
  try {
    me = await (await api("GET", "/me")).json();
  } catch (error) {
    if (error.status === 401) return; // signed out, saying why
    setStatus(`Could not sign in (${error.message}); trying again in 5 seconds…`, true);
    state.pollTimer = setTimeout(start, 5000);
    return;
  }
  if (me.role !== "annotator") {
    const article = /^[aeiou]/.test(me.role) ? "an" : "a";
    IPP.signOut(`This page needs an annotator token; that token is ${article} ${me.role}'s.`);
    return;
  }
  state.me = me;
  loadOutbox();
  leaseNext();
}

// ---- leasing ----

async function leaseNext() {
  clearTimeout(state.pollTimer);
  if (!state.me || state.paused || state.leasing) return;
  state.leasing = true;
  try {
    // Answers still in the outbox go first; the next task waits until they are acknowledged.
    if (unsentTotal() && !(await flush())) {
      if (state.me && unsentTotal()) {
        state.task = null;
        showIdle("Waiting for the server", waitingText());
      }
      return;
    }
    let response;
    try {
      response = await api("POST", "/labeling/tasks/lease");
    } catch (error) {
      if (error.status === 401) return; // signed out, saying why
      if (error.status === 403) {
        // Valid, but this token may not label: signed in still, and said so.
        state.task = null;
        showIdle("This token may not label", error.message);
        setStatus(error.message, true);
        return;
      }
      setStatus(`Could not lease a task: ${error.message}. Retrying…`, true);
      state.pollTimer = setTimeout(leaseNext, IDLE_POLL_MS);
      return;
    }
    if (response.status === 204) {
      state.task = null;
      showIdle("No open tasks", "Checking again every 10 seconds.");
      setStatus("All caught up.");
      state.pollTimer = setTimeout(leaseNext, IDLE_POLL_MS);
      return;
    }
    await loadTask(await response.json());
  } finally {
    state.leasing = false;
  }
}

function waitingText() {
  return `${plural(unsentTotal(), "answer")} not saved yet: they are kept in this browser and ` +
    "sent as soon as the server answers. The next task comes after that.";
}

async function loadTask(task) {
  const blob = await (await api("GET", task.image_url)).blob();
  state.image = await createImageBitmap(blob);
  state.task = task;
  state.queue = task.queries;
  state.index = 0;
  $("who").textContent = `task ${task.id} · mission ${task.mission_id} · frame ${task.frame_id}`;
  buildClassButtons(task);
  const dense = task.kind === "dense";
  $("sparse-controls").hidden = dense;
  $("dense-controls").hidden = !dense;
  $("dense-size").textContent = `${task.width_px}×${task.height_px}`;
  show("work");
  setStatus(dense ? "Upload the mask for this frame." : "");
  if (!dense && state.queue.length === 0) {
    await finishTask(); // answered elsewhere already; the server will close it on the next lease
    return;
  }
  render();
  refreshMission();
}

// ---- drawing ----

function buildClassButtons(task) {
  const box = $("classes");
  box.replaceChildren();
  $("glossary").replaceChildren();
  state.buttons = [];
  const classes = task.classes.filter((c) => c.id !== task.void_id);
  classes.forEach((cls, i) => {
    const button = document.createElement("button");
    button.type = "button";
    button.dataset.classId = String(cls.id);
    // The chosen palette's colour, and its label colour (at least 4.5:1 on it).
    const { color: [r, g, b], ink } = IPP.classStyle(cls);
    button.style.background = `rgb(${r}, ${g}, ${b})`;
    button.style.color = ink;
    const key = i < 9 ? `<kbd>${i + 1}</kbd> ` : "";
    button.innerHTML = `${key}<span></span>`;
    button.querySelector("span").textContent = cls.name;
    const definition = CLASS_DEFINITIONS[cls.name.toLowerCase()];
    if (definition) {
      button.title = definition;
      const term = document.createElement("dt");
      term.textContent = cls.name;
      const said = document.createElement("dd");
      said.textContent = definition;
      $("glossary").append(term, said);
    }
    button.addEventListener("click", () => answer(cls.id));
    box.appendChild(button);
    state.buttons.push(button);
  });
  $("glossary-box").hidden = $("glossary").childElementCount === 0;
}

// The answer given to a query on this page before an Undo went back to it, if any.
function givenAnswer(task, query) {
  const given = state.given[task.id] || {};
  return query.id in given ? { classId: given[query.id] } : null;
}

function className(task, classId) {
  if (classId === null) return "unsure";
  const cls = task.classes.find((c) => c.id === classId);
  return cls ? cls.name : `class ${classId}`;
}

function render() {
  const task = state.task;
  const query = state.queue[state.index];
  if (!task || !query) return;
  const image = state.image;
  const view = $("view");
  const maxSide = Math.min(640, window.innerWidth - 420);
  const scale = Math.max(1, Math.min(maxSide / image.width, maxSide / image.height));
  view.width = Math.round(image.width * scale);
  view.height = Math.round(image.height * scale);
  const ctx = view.getContext("2d");
  ctx.imageSmoothingEnabled = false;
  ctx.drawImage(image, 0, 0, view.width, view.height);
  drawCrosshair(ctx, (query.col + 0.5) * scale, (query.row + 0.5) * scale, Math.max(6, scale * 2), view);

  const zoom = $("zoom");
  const zctx = zoom.getContext("2d");
  const side = 2 * ZOOM_RADIUS + 1;
  const cell = zoom.width / side;
  zctx.imageSmoothingEnabled = false;
  zctx.fillStyle = "#222";
  zctx.fillRect(0, 0, zoom.width, zoom.height);
  zctx.drawImage(image, query.col - ZOOM_RADIUS, query.row - ZOOM_RADIUS, side, side, 0, 0, zoom.width, zoom.height);
  const centre = ZOOM_RADIUS * cell;
  zctx.lineWidth = 3;
  zctx.strokeStyle = "#000";
  zctx.strokeRect(centre - 1.5, centre - 1.5, cell + 3, cell + 3);
  zctx.lineWidth = 1.5;
  zctx.strokeStyle = "#ffeb3b";
  zctx.strokeRect(centre - 1.5, centre - 1.5, cell + 3, cell + 3);

  $("where").textContent =
    `query ${state.index + 1} of ${state.queue.length} open · pixel row ${query.row}, col ${query.col}`;
  const answered = task.answered + state.index;
  $("task-progress").max = Math.max(1, task.total);
  $("task-progress").value = answered;
  $("task-count").textContent = `${answered} / ${task.total}`;
  $("undo").disabled = state.index === 0 && !state.previous;
  // A query gone back to by Undo: its earlier answer is marked, and said.
  const had = givenAnswer(task, query);
  for (const button of state.buttons) {
    button.classList.toggle("was", had !== null && Number(button.dataset.classId) === had.classId);
  }
  $("unsure").classList.toggle("was", had !== null && had.classId === null);
  $("had").textContent = had ? `your answer was: ${className(task, had.classId)}` : "";
}

function drawCrosshair(ctx, x, y, gap, view) {
  // Lines stop short of the pixel so it stays visible; black under yellow reads on any image.
  const segments = [[0, y, x - gap, y], [x + gap, y, view.width, y], [x, 0, x, y - gap], [x, y + gap, x, view.height]];
  for (const [width, colour] of [[3, "#000"], [1.5, "#ffeb3b"]]) {
    ctx.lineWidth = width;
    ctx.strokeStyle = colour;
    ctx.beginPath();
    for (const [x0, y0, x1, y1] of segments) { ctx.moveTo(x0, y0); ctx.lineTo(x1, y1); }
    ctx.stroke();
    ctx.beginPath();
    ctx.arc(x, y, gap, 0, 2 * Math.PI);
    ctx.stroke();
  }
}

async function refreshMission() {
  const task = state.task;
  if (!task) return;
  try {
    const response = await api("GET", `/labeling/progress?mission_id=${task.mission_id}`);
    const mission = (await response.json()).missions[0];
    if (!mission) return;
    $("mission-progress").max = Math.max(1, mission.queries || mission.tasks);
    $("mission-progress").value = mission.queries ? mission.answered : mission.tasks_done;
    $("mission-count").textContent =
      `${mission.answered} / ${mission.queries} queries · ${mission.tasks_done} / ${mission.tasks} tasks`;
  } catch (_) { /* progress is a nicety; labelling goes on without it */ }
}

// ---- answering ----

function answer(classId) {
  const task = state.task;
  const query = state.queue[state.index];
  if (!task || !query || task.kind !== "sparse") return;
  keep(task.id, query.id, classId);
  state.index += 1;
  if (state.index >= state.queue.length) {
    finishTask();
    return;
  }
  if (unsent(task.id) >= BATCH) flush();
  render();
}

function undo() {
  let task = state.task;
  if (!task) return;
  if (state.index === 0) {
    // Back across the task boundary: into the task finished last (the server takes a change
    // to it for a while); this task stays leased, and comes back after it.
    const previous = state.previous;
    if (!previous) return;
    state.previous = null;
    state.corrections.add(String(previous.task.id));
    Object.assign(state, { task: previous.task, image: previous.image, queue: previous.queue,
      index: previous.queue.length });
    task = previous.task;
    $("who").textContent = `task ${task.id} · mission ${task.mission_id} · frame ${task.frame_id}`;
  }
  state.index -= 1;
  const query = state.queue[state.index];
  // Not sent yet: forget it. Sent already: the next answer replaces it (history keeps both).
  const kept = state.outbox[task.id];
  if (kept && query.id in kept) {
    delete kept[query.id];
    storeOutbox();
  }
  const had = givenAnswer(task, query);
  setStatus(`Undone: pixel row ${query.row}, col ${query.col}` +
    (had ? ` (it was ${className(task, had.classId)})` : "") + " — answer it again.");
  render();
}

// Sends the outbox, the shown task's answers first; one send at a time, so batches arrive in
// order. Resolves true once nothing is left unsent.
function flush({ keepalive = false } = {}) {
  // A send that threw must not stop every later one (nor reject a caller): "not sent".
  state.sending = state.sending.then(() => sendOutbox(keepalive)).catch((error) => {
    setStatus(`Could not send answers (${error.message}); they are kept in this browser.`, true);
    return false;
  });
  return state.sending;
}

async function sendOutbox(keepalive) {
  if (!state.me) return false;
  const current = state.task ? String(state.task.id) : null;
  const order = Object.keys(state.outbox).sort((a, b) => (b === current) - (a === current));
  const leasedAgain = new Set(); // tasks leased again for their answers in this send
  for (const taskId of order) {
    while (unsent(taskId)) {
      const entries = Object.entries(state.outbox[taskId]).slice(0, MAX_BATCH);
      const batch = entries.map(([q, c]) => ({ query_id: Number(q), class_id: c }));
      let result;
      try {
        const response = await api("POST", `/labeling/tasks/${taskId}/answers`, { json: batch, keepalive });
        result = await response.json();
      } catch (error) {
        if (error.status === 401) return false; // signed out; kept for the next sign-in
        if (error.status === 403) {
          setStatus(`${error.message.replace(/\.$/, "")}: the answers are kept in this ` +
            "browser.", true);
          return false;
        }
        if (error.status === undefined || error.status >= 500 || error.status === 429) {
          retrySoon(error);
          return false;
        }
        // The lease ran out during an outage: if nobody took the task since, take it back.
        if (error.status === 409 && !leasedAgain.has(taskId) && !state.corrections.has(taskId)) {
          leasedAgain.add(taskId);
          const back = await leaseAgain(taskId);
          if (back === null) { retrySoon(error); return false; }
          if (back) continue;
        }
        // Refused for good (the lease went to someone else, the task is gone): say so.
        dropRefused(taskId, entries, error);
        break;
      }
      const kept = state.outbox[taskId] || {};
      for (const [q, c] of entries) if (kept[q] === c) delete kept[q]; // unless changed since
      storeOutbox();
      setStatus(`Saved ${result.answered} / ${result.total} answers of task ${taskId}.`);
      if (state.task && String(state.task.id) === taskId) refreshMission();
    }
  }
  state.retries = 0;
  return unsentTotal() === 0;
}

// True when leasing gives ``taskId`` back (an annotator holds one lease: the lease call
// returns the task they hold, else the oldest open one, which is handed back if not it);
// null when the server could not be reached.
async function leaseAgain(taskId) {
  try {
    const response = await api("POST", "/labeling/tasks/lease?queries_limit=1");
    if (response.status !== 200) return false;
    const task = await response.json();
    if (String(task.id) === taskId) return true;
    if (!state.task || state.task.id !== task.id) {
      await api("POST", `/labeling/tasks/${task.id}/release`);
    }
  } catch (error) {
    if (error.status === undefined || error.status >= 500) return null;
  }
  return false;
}

function dropRefused(taskId, entries, error) {
  const kept = state.outbox[taskId] || {};
  for (const [q] of entries) delete kept[q];
  storeOutbox();
  setStatus(`${plural(entries.length, "answer")} to task ${taskId} could not be saved: ${error.message}`, true);
  if (state.task && String(state.task.id) === taskId) {
    state.task = null; // the lease is gone: start over with whatever is open
    if (!state.paused) setTimeout(leaseNext, 0);
  }
}

function retrySoon(error) {
  const wait = RETRY_MS[Math.min(state.retries, RETRY_MS.length - 1)];
  setStatus(
    `The server did not take the answers (${error.message}): ` +
    `${plural(unsentTotal(), "answer")} not saved yet, kept in this browser. ` +
    `Trying again in ${wait / 1000} s.`, true);
  if (state.retryTimer) return;
  state.retries += 1;
  state.retryTimer = setTimeout(async () => {
    state.retryTimer = null;
    if (await flush()) afterFlush();
  }, wait);
}

// Everything is acknowledged: finish what was waiting for it.
function afterFlush() {
  if (state.paused) finishPause();
  else if (!state.task) leaseNext();
}

async function finishTask() {
  const task = state.task;
  setStatus(`Saving task ${task.id}…`);
  const flushed = await flush();
  if (state.task !== task) return; // the lease was lost meanwhile and a new task is loading
  if (!flushed) {
    // Kept in the outbox; the retry leases the next task once they are acknowledged.
    state.task = null;
    if (!state.paused) showIdle("Waiting for the server", waitingText());
    return;
  }
  setStatus(`Task ${task.id}: answers saved. Next one…`);
  state.corrections.delete(String(task.id));
  if (task.kind === "sparse") state.previous = { task, image: state.image, queue: state.queue };
  // Leasing again returns the same task if queries are still open, or the next one (or the
  // one left for an Undo into this one).
  state.task = null;
  await leaseNext();
}

// ---- dense tasks ----

$("mask-upload").addEventListener("click", async () => {
  const task = state.task;
  const file = $("mask-file").files[0];
  if (!task || !file) { setStatus("Choose a PNG first.", true); return; }
  try {
    await api("PUT", `/labeling/tasks/${task.id}/mask`, { body: file, headers: { "Content-Type": "image/png" } });
    $("mask-file").value = "";
    setStatus(`Mask of task ${task.id} saved.`);
    await leaseNext();
  } catch (error) {
    setStatus(`Mask refused: ${error.message}`, true);
  }
});

// ---- pausing ----

$("pause").addEventListener("click", async () => {
  state.paused = true;
  state.pausedTask = state.task || state.pausedTask;
  state.task = null;
  clearTimeout(state.pollTimer);
  showIdle("Paused", "Saving your answers…", { resume: true });
  if (await flush()) finishPause();
  else if (state.paused) $("idle-text").textContent = waitingText().replace(" The next task comes after that.", "");
});

// The answers are acknowledged: hand the task back.
async function finishPause() {
  const task = state.pausedTask;
  state.pausedTask = null;
  let text = "Your answers are saved.";
  if (task) {
    try {
      await api("POST", `/labeling/tasks/${task.id}/release`);
      text = "Your answers are saved and the task is back in the queue.";
    } catch (error) {
      if (error.status === 401) return;
      text = error.status === undefined
        ? "Your answers are saved; the task could not be handed back (the server is " +
          "unreachable), so it goes back to the queue when its lease runs out."
        : "Your answers are saved.";
    }
  }
  if (state.paused) {
    $("idle-text").textContent = text;
    setStatus("");
  }
}

$("resume").addEventListener("click", () => {
  state.paused = false;
  $("resume").hidden = true;
  leaseNext();
});

// ---- keys ----

document.addEventListener("keydown", (event) => {
  if (event.target instanceof HTMLInputElement || event.ctrlKey || event.metaKey || event.altKey) return;
  if ($("work").hidden || !state.task || state.task.kind !== "sparse") return;
  const key = event.key.toLowerCase();
  if (key >= "1" && key <= "9") {
    const button = state.buttons[Number(key) - 1];
    if (button) { event.preventDefault(); answer(Number(button.dataset.classId)); }
  } else if (key === "0" || key === "u") {
    event.preventDefault();
    answer(null);
  } else if (key === "z" || key === "backspace") {
    event.preventDefault();
    undo();
  }
});

$("unsure").addEventListener("click", () => answer(null));
$("undo").addEventListener("click", undo);
window.addEventListener("resize", render);
setInterval(() => { if (unsentTotal() && !state.retryTimer) flush(); }, SAVE_EVERY_MS);
// Leaving the tab: send what is unsent (keepalive lets the request outlive the page; the
// outbox keeps the answers until the next visit if it does not arrive).
document.addEventListener("visibilitychange", () => {
  if (document.visibilityState === "hidden" && unsentTotal()) flush({ keepalive: true });
});
window.addEventListener("online", async () => {
  if (unsentTotal() && (await flush())) afterFlush();
});

IPP.setUp({ key: TOKEN_KEY, signedOut });
IPP.paletteSelect(() => {
  if (!state.task) return;
  buildClassButtons(state.task);
  render();
});
if (IPP.token()) start(); else signedOut("");
