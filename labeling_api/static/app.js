// The annotator page: lease a task, show one queried pixel at a time, send answers in
// batches to the same REST API the oracle annotators use, then lease the next task.
"use strict";

const TOKEN_KEY = "ipp.labeling.token";
const BATCH = 20;            // answers per POST; the end of a task sends the rest
const IDLE_POLL_MS = 10000;  // how often to look for new tasks when the queue is empty
const SAVE_EVERY_MS = 30000; // pending answers are saved (and the lease renewed) this often
const ZOOM_RADIUS = 15;      // the inset shows (2r+1)² image pixels around the query

const $ = (id) => document.getElementById(id);

const state = {
  token: localStorage.getItem(TOKEN_KEY),
  task: null,        // the leased task as the API returned it
  image: null,       // its frame, decoded
  queue: [],         // the task's open queries, in order
  index: 0,          // the query shown now; everything before it has been answered here
  pending: new Map(),// query id -> class id (null: unsure), not yet sent
  sending: Promise.resolve(),
  buttons: [],       // class buttons in shortcut order
  pollTimer: null,
  paused: false,
};

class ApiError extends Error {
  constructor(status, body) {
    super((body && body.detail) || `HTTP ${status}`);
    this.status = status;
    this.kind = body && body.error;
  }
}

async function api(method, path, { json, body, headers = {}, keepalive = false } = {}) {
  const init = { method, headers: { Authorization: `Bearer ${state.token}`, ...headers }, keepalive };
  if (json !== undefined) {
    init.body = JSON.stringify(json);
    init.headers["Content-Type"] = "application/json";
  } else if (body !== undefined) {
    init.body = body;
  }
  const response = await fetch(path, init);
  if (response.ok) return response;
  let detail = null;
  try { detail = await response.json(); } catch (_) { /* not JSON: keep the status */ }
  const error = new ApiError(response.status, detail);
  if (response.status === 401 || response.status === 403) signOut(error.message);
  throw error;
}

function setStatus(text, isError = false) {
  const el = $("status");
  el.textContent = text;
  el.classList.toggle("error", isError);
}

function show(section) {
  for (const id of ["login", "idle", "work"]) $(id).hidden = id !== section;
  const signedIn = section !== "login";
  $("signout").hidden = !signedIn;
  $("pause").hidden = section !== "work";
}

// ---- signing in and out ----

function signOut(reason) {
  localStorage.removeItem(TOKEN_KEY);
  state.token = null;
  state.task = null;
  clearTimeout(state.pollTimer);
  $("login-error").textContent = reason || "";
  $("who").textContent = "";
  show("login");
  $("token").focus();
}

$("login-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const token = $("token").value.trim();
  if (!token) return;
  state.token = token;
  localStorage.setItem(TOKEN_KEY, token);
  $("token").value = "";
  $("login-error").textContent = "";
  leaseNext();
});

$("signout").addEventListener("click", async () => {
  await saveNow();
  signOut("");
});

// ---- leasing ----

async function leaseNext() {
  clearTimeout(state.pollTimer);
  if (!state.token || state.paused) return;
  let response;
  try {
    response = await api("POST", "/labeling/tasks/lease");
  } catch (error) {
    if (error.status === 401 || error.status === 403) return;
    setStatus(`Could not lease a task: ${error.message}. Retrying…`, true);
    state.pollTimer = setTimeout(leaseNext, IDLE_POLL_MS);
    return;
  }
  if (response.status === 204) {
    state.task = null;
    $("idle-title").textContent = "No open tasks";
    $("idle-text").textContent = "Checking again every 10 seconds.";
    $("resume").hidden = true;
    show("idle");
    setStatus("All caught up.");
    state.pollTimer = setTimeout(leaseNext, IDLE_POLL_MS);
    return;
  }
  await loadTask(await response.json());
}

async function loadTask(task) {
  const blob = await (await api("GET", task.image_url)).blob();
  state.image = await createImageBitmap(blob);
  state.task = task;
  state.queue = task.queries;
  state.index = 0;
  state.pending.clear();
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
  state.buttons = [];
  const classes = task.classes.filter((c) => c.id !== task.void_id);
  classes.forEach((cls, i) => {
    const button = document.createElement("button");
    button.type = "button";
    button.dataset.classId = String(cls.id);
    const [r, g, b] = cls.color;
    button.style.background = `rgb(${r}, ${g}, ${b})`;
    // Dark text on light class colours, light text on dark ones.
    button.style.color = 0.299 * r + 0.587 * g + 0.114 * b > 150 ? "#111" : "#fff";
    const key = i < 9 ? `<kbd>${i + 1}</kbd> ` : "";
    button.innerHTML = `${key}<span></span>`;
    button.querySelector("span").textContent = cls.name;
    button.addEventListener("click", () => answer(cls.id));
    box.appendChild(button);
    state.buttons.push(button);
  });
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
  $("undo").disabled = state.index === 0;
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
  const query = state.queue[state.index];
  if (!state.task || !query || state.task.kind !== "sparse") return;
  state.pending.set(query.id, classId);
  state.index += 1;
  if (state.index >= state.queue.length) {
    finishTask();
    return;
  }
  if (state.pending.size >= BATCH) saveNow();
  render();
}

function undo() {
  if (!state.task || state.index === 0) return;
  state.index -= 1;
  const query = state.queue[state.index];
  // Not sent yet: forget it. Sent already: the next answer replaces it (history keeps both).
  state.pending.delete(query.id);
  setStatus(`Undone: pixel row ${query.row}, col ${query.col} — answer it again.`);
  render();
}

// Sends the pending answers; batches go out one after another so they arrive in order.
function saveNow({ keepalive = false } = {}) {
  const task = state.task;
  if (!task || state.pending.size === 0) return state.sending;
  const batch = [...state.pending].map(([query_id, class_id]) => ({ query_id, class_id }));
  state.pending.clear();
  state.sending = state.sending.then(async () => {
    try {
      const response = await api("POST", `/labeling/tasks/${task.id}/answers`, { json: batch, keepalive });
      const result = await response.json();
      setStatus(`Saved ${result.answered} / ${result.total} answers of task ${task.id}.`);
      refreshMission();
      return result;
    } catch (error) {
      if (error.status === 409) {
        // The lease is gone (expired or taken over): what was saved stays saved; start over.
        setStatus(`Lease lost: ${error.message}`, true);
        if (state.task === task) {
          state.task = null;
          leaseNext();
        }
      } else if (error.status !== 401 && error.status !== 403) {
        // A network hiccup or a 5xx: put the answers back unless they were changed since.
        for (const { query_id, class_id } of batch) {
          if (!state.pending.has(query_id)) state.pending.set(query_id, class_id);
        }
        setStatus(`Could not save answers (${error.message}); will retry.`, true);
      }
      return null;
    }
  });
  return state.sending;
}

async function finishTask() {
  const task = state.task;
  setStatus(`Saving task ${task.id}…`);
  const result = await saveNow();
  if (state.task !== task) return; // the lease was lost meanwhile and a new task is loading
  if (result && result.done) setStatus(`Task ${task.id} done. Next one…`);
  // Not done (answers failed to save, or queries still open): leasing again returns the same
  // task with whatever is left open.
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
  const task = state.task;
  state.paused = true;
  await saveNow();
  if (task) {
    try { await api("POST", `/labeling/tasks/${task.id}/release`); } catch (_) { /* expired */ }
  }
  state.task = null;
  $("idle-title").textContent = "Paused";
  $("idle-text").textContent = "Your answers are saved and the task is back in the queue.";
  $("resume").hidden = false;
  show("idle");
  setStatus("");
});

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
setInterval(() => { if (state.pending.size) saveNow(); }, SAVE_EVERY_MS);
// Leaving the tab: send what is pending (keepalive lets the request outlive the page).
document.addEventListener("visibilitychange", () => {
  if (document.visibilityState === "hidden") saveNow({ keepalive: true });
});

if (state.token) leaseNext(); else signOut("");
