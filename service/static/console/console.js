// The operator's console: areas, live maps with the flown path, missions, training runs
// with their val-mIoU curve, the mIoU history and model versions (with rollback), all
// through the same REST API the CLI and the simulator use. Every call sends the bearer
// token; pictures are fetched into blob URLs (an <img> can't send a header), and the live
// events are read with fetch() and parsed here (an EventSource can't send one either).
// The API call, the token (this tab only), the status line and the 401/403 rule are the
// shared script's (/static/ipp.js, loaded first), the same as the annotator page's.
"use strict";

const { api, setStatus } = IPP;

const TOKEN_KEY = "ipp.console.token";
const REASON_KEY = "ipp.console.signed-out"; // why the last sign-out happened, across its reload
const PAGE = 1000;            // list endpoints page at most this many items
const MAP_MIN_MS = 1000;      // maps are fetched at most this often
const POLL_MS = 3000;         // without a live event stream, everything is re-read this often
const RECONNECT_MS = [1000, 2000, 5000, 10000];
const SVG = "http://www.w3.org/2000/svg";
// The maps' fixed scales, the server's (service/maps/render.py): uncertainty 0 to ln K nats
// for K classes on a square-root scale (the bar's middle is ln K / 4), coverage 1 to
// COVERAGE_MAX_HITS views on a log scale.
const COVERAGE_MAX_HITS = 32;
// One colour per mission's flown path (by its number, so it keeps it), drawn over a black
// casing so it shows on every map colour.
const PATH_COLOURS = ["#ff2bd6", "#00e5ff", "#ffea00", "#ff7a00", "#7cff4f", "#ffffff",
  "#b18cff", "#ff5c5c"];

const $ = (id) => document.getElementById(id);

const state = {
  envs: [],
  env: null,          // the selected area
  missions: [],
  runs: [],
  versions: [],
  curves: new Map(),  // finished training run id -> its epochs [{epoch (from 1), val_miou}]
  frames: new Map(),  // mission id -> {frames, final}: a mission done flying keeps its frames
  lastEventId: null,  // resume the stream from here
  stream: null,       // AbortController of the open event stream
  poller: null,
  live: false,
  timers: new Map(),  // debounced refreshes by name
  mapUrls: new Map(), // layer -> blob URL shown
  mapBusy: false,
  mapLast: 0,
};

const getJson = async (path) => (await api("GET", path)).json();
const postJson = async (path, json) => (await api("POST", path, { json })).json();

function el(tag, attrs = {}, ...children) {
  const node = document.createElement(tag);
  for (const [k, v] of Object.entries(attrs)) {
    if (k === "class") node.className = v;
    else if (k.startsWith("on")) node.addEventListener(k.slice(2), v);
    else if (k === "dataset") Object.assign(node.dataset, v);
    else node.setAttribute(k, v);
  }
  for (const child of children) node.append(child instanceof Node ? child : String(child));
  return node;
}

// One row across a table that has nothing to list yet, saying what to do next.
const emptyRow = (columns, kind, ...content) =>
  el("tr", { class: "empty", dataset: { empty: kind } }, el("td", { colspan: String(columns) }, ...content));

const pct = (v) => (v === null || v === undefined ? "–" : `${(100 * v).toFixed(1)} %`);
const when = (iso) => (iso ? new Date(iso).toLocaleTimeString() : "–");

// ---- signing in and out ----

// The token is forgotten (IPP.signOut: the button, or a 401): show the sign-in form.
function signedOut(reason) {
  if (!$("app").hidden) {
    // Signed out, nothing of an area may stay in the page: load it afresh, saying why.
    stopLive();
    sessionStorage.setItem(REASON_KEY, reason || "");
    location.reload();
    return;
  }
  stopLive();
  $("app").hidden = true;
  $("signout").hidden = true;
  $("login").hidden = false;
  $("login-error").textContent = reason || "";
  $("token").focus();
}

async function signIn(token) {
  IPP.keepToken(token);
  try {
    const me = await getJson("/me");
    if (me.role !== "operator") {
      // Refused here, not with an empty list: say which role the console needs.
      IPP.forgetToken();
      $("login-error").textContent =
        `The console needs an operator token; this one is ${me.role} ${me.name}'s.` +
        (me.role === "annotator" ? " Annotators label at /labeling/." : "");
      return;
    }
    await loadAreas();
  } catch (error) {
    if (error.status !== 401) $("login-error").textContent = error.message;
    return;
  }
  $("login").hidden = true;
  $("app").hidden = false;
  $("signout").hidden = false;
  const wanted = Number(new URLSearchParams(location.hash.slice(1)).get("env"));
  const first = state.envs.find((e) => e.id === wanted) || state.envs[0];
  if (first) await selectArea(first.id);
}

$("login-form").addEventListener("submit", (event) => {
  event.preventDefault();
  const token = $("token").value.trim();
  if (token) signIn(token);
});
$("signout").addEventListener("click", () => IPP.signOut(""));

// ---- areas ----

async function loadAreas() {
  state.envs = await getJson(`/environments?limit=${PAGE}`);
  const list = $("areas");
  list.replaceChildren(...state.envs.map((env) => el("li", {},
    el("button", {
      type: "button",
      class: state.env && state.env.id === env.id ? "area current" : "area",
      dataset: { envId: env.id },
      onclick: () => selectArea(env.id),
    }, env.name, el("small", {}, ` #${env.id}`)))));
  if (!state.envs.length) {
    list.replaceChildren(el("li", { class: "empty", dataset: { empty: "no-areas" } },
      "No areas yet: create one below (its size in metres and the size of a map cell)."));
  }
}

$("area-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  $("area-error").textContent = "";
  try {
    const env = await postJson("/environments", {
      name: $("area-name").value.trim(),
      width_m: Number($("area-width").value),
      height_m: Number($("area-height").value),
      resolution_m: Number($("area-res").value),
    });
    $("area-name").value = "";
    await loadAreas();
    await selectArea(env.id);
    setStatus(`Created area ${env.name} (#${env.id}).`);
  } catch (error) {
    $("area-error").textContent = error.message;
  }
});

async function selectArea(envId) {
  stopLive();
  state.env = state.envs.find((e) => e.id === envId) || (await getJson(`/environments/${envId}`));
  state.curves = new Map();
  state.frames = new Map();
  state.lastEventId = null;
  history.replaceState(null, "", `#env=${envId}`);
  $("area").hidden = false;
  await loadAreas();
  await refreshAll();
  startLive();
}

async function refreshArea() {
  const env = await getJson(`/environments/${state.env.id}`);
  state.env = env;
  $("area-title").textContent = `${env.name} (#${env.id})`;
  const model = env.current_model_version === null
    ? "no model yet (Pretrain or upload a model: see Model versions)"
    : `model v${env.current_model_version}`;
  const m = (v) => Number(v.toFixed(3));
  $("area-info").textContent = `${m(env.width_m)} × ${m(env.height_m)} m, ${env.rows} × ${env.cols} cells ` +
    `of ${m(env.resolution_m)} m, ${env.classes.length} classes; ${model}` +
    (env.model_error ? ` — ${env.model_error}` : "");
  $("area-info").dataset.modelVersion = env.current_model_version ?? "";
}

async function refreshAll() {
  if (!state.env) return;
  try {
    await Promise.all([refreshArea(), refreshMissions(), refreshRuns(), refreshHistory(),
      refreshVersions()]);
    await refreshMaps(true);
  } catch (error) {
    if (error.name !== "AbortError") setStatus(error.message, true);
  }
}

// ---- maps with the flown path ----

async function refreshMaps(force = false) {
  if (!state.env) return;
  const wait = MAP_MIN_MS - (Date.now() - state.mapLast);
  if (state.mapBusy || (!force && wait > 0)) {
    schedule("maps", () => refreshMaps(), Math.max(wait, 200));
    return;
  }
  state.mapBusy = true;
  state.mapLast = Date.now();
  const env = state.env;
  try {
    const drawn = drawnMissions();
    const [paths, ...blobs] = await Promise.all([
      Promise.all(drawn.map(async (mission) => ({ mission, frames: await missionFrames(mission) }))),
      ...["semantics", "uncertainty", "coverage"].map(async (layer) =>
        (await api("GET", `/environments/${env.id}/maps/${layer}.png?paths=false`)).blob()),
    ]);
    if (!state.env || state.env.id !== env.id) return;
    showMapsOrWhatToDo(env);
    blobs[0] = await inPalette(blobs[0], env);
    if (!state.env || state.env.id !== env.id) return;
    drawMapKeys(env);
    drawPathKey(paths);
    const frames = paths.reduce((n, p) => n + p.frames.length, 0);
    ["semantics", "uncertainty", "coverage"].forEach((layer, i) => {
      const figure = document.querySelector(`figure[data-layer="${layer}"]`);
      const img = figure.querySelector("img");
      const url = URL.createObjectURL(blobs[i]);
      if (layer === "semantics") figure.dataset.palette = IPP.paletteName();
      const old = state.mapUrls.get(layer);
      img.onload = () => {
        if (old) URL.revokeObjectURL(old);
        drawPaths(figure.querySelector("canvas"), env, paths);
      };
      img.src = url;
      state.mapUrls.set(layer, url);
      figure.dataset.frames = frames;
      figure.dataset.updated = String(Date.now());
    });
  } finally {
    state.mapBusy = false;
  }
}

// ---- what the maps mean: class key, colour bars, scale bars, flown paths ----

// The missions whose paths the selector asks for (all of them unless one is chosen).
function drawnMissions() {
  const choice = $("path-mission").value;
  if (choice === "none") return [];
  const chosen = state.missions.filter((m) => String(m.id) === choice);
  return chosen.length ? chosen : state.missions;
}

async function missionFrames(mission) {
  const kept = state.frames.get(mission.id);
  if (kept && kept.final) return kept.frames;
  const frames = await getJson(`/missions/${mission.id}/frames?limit=${PAGE}`);
  const final = !["flying", "completing"].includes(mission.status);
  state.frames.set(mission.id, { frames, final });
  return frames;
}

// The selector's options follow the area's missions; the choice stays while it exists.
function updatePathSelect() {
  const select = $("path-mission");
  const was = select.value || "all";
  select.replaceChildren(el("option", { value: "all" }, "all missions"),
    ...[...state.missions].reverse().map((m) =>
      el("option", { value: String(m.id) }, `mission ${m.index} (#${m.id})`)),
    el("option", { value: "none" }, "none"));
  select.value = [...select.options].some((o) => o.value === was) ? was : "all";
}

const pathColour = (mission) => PATH_COLOURS[(mission.index - 1) % PATH_COLOURS.length];

// A round length (1, 2 or 5 × 10^k m) about a quarter of the area's width.
function scaleBarMetres(widthM) {
  const target = widthM / 4;
  const step = 10 ** Math.floor(Math.log10(target));
  return [5, 2, 1].map((f) => f * step).find((m) => m <= target) || step;
}

function drawMapKeys(env) {
  const metres = scaleBarMetres(env.width_m);
  for (const bar of document.querySelectorAll(".maps .scale-bar")) {
    bar.style.width = `${(100 * metres) / env.width_m}%`;
    bar.dataset.metres = String(metres);
    bar.querySelector(".label").textContent = `${metres} m`;
  }
  const key = document.querySelector('figure[data-layer="semantics"] .class-key');
  key.replaceChildren(...env.classes.filter((c) => c.id !== env.void_id).map((c) => {
    const [r, g, b] = IPP.classStyle(c).color;
    const swatch = el("span", { class: "swatch" });
    swatch.style.background = `rgb(${r}, ${g}, ${b})`;
    return el("li", { dataset: { classId: c.id, rgb: `${r},${g},${b}` } }, swatch, c.name);
  }));
  const bound = Math.log(env.classes.length);
  const uncertainty = document.querySelector('figure[data-layer="uncertainty"] .colour-bar');
  uncertainty.dataset.min = "0";
  uncertainty.dataset.max = bound.toFixed(4);
  setTicks(uncertainty, ["0", (bound / 4).toFixed(2),
    `${bound.toFixed(2)} nats (ln ${env.classes.length})`]);
  const coverage = document.querySelector('figure[data-layer="coverage"] .colour-bar');
  coverage.dataset.min = "1";
  coverage.dataset.max = String(COVERAGE_MAX_HITS);
  setTicks(coverage, ["1 view", Math.sqrt(COVERAGE_MAX_HITS).toFixed(1),
    `≥ ${COVERAGE_MAX_HITS} views`]);
}

function setTicks(bar, labels) {
  [...bar.querySelectorAll(".ticks span")].forEach((span, i) => { span.textContent = labels[i]; });
}

function drawPathKey(paths) {
  const items = paths.map(({ mission, frames }) => {
    const line = el("span", { class: "line" });
    line.style.background = pathColour(mission);
    return el("li", { dataset: { missionId: mission.id, colour: pathColour(mission) } }, line,
      `mission ${mission.index} (#${mission.id}): ${frames.length} ` +
      `frame${frames.length === 1 ? "" : "s"}, ${mission.status}`);
  });
  if (paths.some(({ mission }) => mission.status === "flying")) {
    items.push(el("li", { class: "next" }, "◎ next waypoint of a flying mission"));
  }
  $("path-key").replaceChildren(...items);
}

// The semantic map in the chosen palette: the server draws the area's class colours (the
// PNG is lossless, so each cell is exactly one of them); the display palette swaps each for
// its own.
async function inPalette(blob, env) {
  if (IPP.paletteName() !== "display") return blob;
  const rgbKey = (r, g, b) => (r << 16) | (g << 8) | b;
  const swap = new Map(env.classes.map((c) =>
    [rgbKey(...c.color), IPP.classStyle(c, "display").color]));
  const bitmap = await createImageBitmap(blob, { colorSpaceConversion: "none",
    premultiplyAlpha: "none" });
  const canvas = document.createElement("canvas");
  canvas.width = bitmap.width;
  canvas.height = bitmap.height;
  const ctx = canvas.getContext("2d", { willReadFrequently: true });
  ctx.drawImage(bitmap, 0, 0);
  const image = ctx.getImageData(0, 0, canvas.width, canvas.height);
  const d = image.data;
  for (let i = 0; i < d.length; i += 4) {
    const to = swap.get(rgbKey(d[i], d[i + 1], d[i + 2]));
    if (to) [d[i], d[i + 1], d[i + 2]] = to;
  }
  ctx.putImageData(image, 0, 0);
  return new Promise((resolve) => canvas.toBlob(resolve, "image/png"));
}

// Until a frame is stored the maps are one flat colour: say what fills them instead.
function showMapsOrWhatToDo(env) {
  const frames = state.missions.reduce((sum, m) => sum + m.frames, 0);
  const empty = $("maps-empty");
  document.querySelector(".maps").hidden = frames === 0;
  empty.hidden = frames > 0;
  if (frames > 0) return;
  const noModel = env.current_model_version === null;
  empty.dataset.empty = noModel ? "no-model" : "no-frames";
  empty.textContent = (noModel
    ? "No model yet: Pretrain or upload a model (see Model versions), then start a mission. "
    : "") + "No frames yet: Start a mission (under Missions) and fly it " +
    "(`mission-sim fly --mission ID`, or any vehicle on the REST API); the semantic, " +
    "uncertainty and coverage maps fill in as its frames arrive.";
}

function drawPaths(canvas, env, paths) {
  const scale = Math.max(1, Math.floor(480 / Math.max(env.cols, env.rows)));
  canvas.width = env.cols * scale;
  canvas.height = env.rows * scale;
  canvas.parentElement.style.aspectRatio = `${env.cols} / ${env.rows}`;
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const px = (pose) => [pose.x / env.width_m * canvas.width, pose.y / env.height_m * canvas.height];
  delete canvas.dataset.next;
  canvas.dataset.paths = paths.map(({ mission }) => mission.id).join(",");
  for (const { mission, frames } of paths) {
    const colour = pathColour(mission);
    for (const [width, stroke] of [[4, "#000"], [2, colour]]) {
      ctx.lineWidth = width;
      ctx.strokeStyle = stroke;
      ctx.beginPath();
      frames.forEach((f, i) => (i ? ctx.lineTo(...px(f.pose)) : ctx.moveTo(...px(f.pose))));
      ctx.stroke();
    }
    for (const f of frames) {
      const [x, y] = px(f.pose);
      ctx.fillStyle = colour;
      ctx.strokeStyle = "#000";
      ctx.lineWidth = 1;
      ctx.beginPath();
      ctx.arc(x, y, f.kind === "waypoint" ? 4 : 2, 0, 2 * Math.PI);
      ctx.fill();
      ctx.stroke();
    }
    // The next waypoint: granted to the vehicle, not reached yet (no frame there).
    const granted = mission.waypoints[mission.waypoints.length - 1];
    const last = frames[frames.length - 1];
    if (mission.status === "flying" && granted &&
        (!last || Math.hypot(granted.x - last.pose.x, granted.y - last.pose.y) > 1e-6)) {
      const [x, y] = px(granted);
      for (const [width, stroke] of [[5, "#000"], [3, colour]]) {
        ctx.strokeStyle = stroke;
        ctx.lineWidth = width;
        ctx.beginPath();
        ctx.arc(x, y, 9, 0, 2 * Math.PI);
        ctx.moveTo(x - 13, y); ctx.lineTo(x + 13, y);
        ctx.moveTo(x, y - 13); ctx.lineTo(x, y + 13);
        ctx.stroke();
      }
      canvas.dataset.next = `${granted.x.toFixed(1)},${granted.y.toFixed(1)}`;
    }
  }
}

// ---- missions ----

async function refreshMissions() {
  state.missions = await getJson(`/environments/${state.env.id}/missions?limit=${PAGE}`);
  // "Mission N is still flying" goes once no mission of the area flies any more.
  const blocking = state.missions.some((m) => m.status === "flying" || m.status === "completing");
  if ($("mission-error").dataset.flying && !blocking) {
    $("mission-error").textContent = "";
    delete $("mission-error").dataset.flying;
  }
  $("missions").tBodies[0].replaceChildren(...[...state.missions].reverse().map((m) => {
    const done = m.tasks ? m.tasks_done / m.tasks : 0;
    return el("tr", { dataset: { missionId: m.id, status: m.status } },
      el("td", {}, m.index), el("td", {}, m.id),
      el("td", {}, el("span", { class: `badge ${m.status}` }, m.status)),
      el("td", {}, m.planner),
      el("td", {}, `${m.budget_used_s.toFixed(0)} / ${m.budget_s.toFixed(0)} s`),
      el("td", {}, `${m.frames} (${m.waypoint_frames} waypoint)`),
      el("td", {}, el("progress", { max: "1", value: String(done) }),
        ` ${m.tasks_done} / ${m.tasks} tasks`),
      el("td", {}, `${m.human_strategy} (${m.human_alpha}, ${m.human_beta}), ` +
        `${m.pseudo_strategy} (${m.pseudo_alpha}, ${m.pseudo_beta})`),
      el("td", { class: "ended" }, endedText(m)),
      el("td", {}, ...(m.status === "flying" ? [
        el("button", { type: "button", class: "small complete", onclick: () => endMission(m, "complete") },
          "Complete"),
        el("button", { type: "button", class: "small secondary abort", onclick: () => endMission(m, "abort") },
          "Abort"),
      ] : [])));
  }));
  if (!state.missions.length) {
    $("missions").tBodies[0].replaceChildren(emptyRow(10, "no-missions", "No missions yet: ",
      el("button", { type: "button", class: "small start-first", onclick: openMissionForm },
        "Start a mission"),
      " (then fly it with `mission-sim fly --mission ID`, or any vehicle on the REST API)."));
  }
  updatePathSelect();
  showMapsOrWhatToDo(state.env);
}

function openMissionForm() {
  $("mission-details").open = true;
  $("m-budget").focus();
}

// Why a mission's flight ended: the service's reason, or the error it failed with.
function endedText(m) {
  if (m.status === "failed" && m.error) return `error: ${m.error.slice(0, 120)}`;
  return m.end_reason || "";
}

const END_WORDS = {
  complete: "Its flight ends here: its waypoint frames get labelling tasks, and the model " +
    "re-trains once they are answered.",
  abort: "Its flight ends without labelling or training (its frames stay in the map), and the " +
    "area can fly the next mission.",
};

// Complete or abort a flying mission, after the operator confirms.
async function endMission(m, action) {
  const verb = action === "complete" ? "Complete" : "Abort";
  if (!window.confirm(`${verb} mission ${m.index} (#${m.id})? ${END_WORDS[action]}`)) return;
  $("mission-error").textContent = "";
  for (const button of $("missions").querySelectorAll(`tr[data-mission-id="${m.id}"] button`)) {
    button.disabled = true;
  }
  setStatus(`${verb === "Complete" ? "Completing" : "Aborting"} mission ${m.index} (#${m.id})…`);
  try {
    const done = await postJson(`/missions/${m.id}/${action}`);
    setStatus(`Mission ${done.index} (#${done.id}) is ${done.status}: ${done.end_reason}.`);
  } catch (error) {
    $("mission-error").textContent = error.message;
  }
  await refreshMissions();
  refreshMaps(true);
}

$("mission-form").addEventListener("submit", async (event) => {
  event.preventDefault();
  $("mission-error").textContent = "";
  const alpha = $("m-alpha").value ? Number($("m-alpha").value) : null;
  const beta = Number($("m-beta").value);
  const spec = {
    budget_s: Number($("m-budget").value),
    altitude_m: Number($("m-altitude").value),
    camera_px: Number($("m-camera").value),
    planner: $("m-planner").value,
    human_strategy: $("m-human").value,
    pseudo_strategy: $("m-pseudo").value,
    human_beta: beta,
    pseudo_beta: beta,
  };
  if (alpha !== null) Object.assign(spec, { human_alpha: alpha, pseudo_alpha: alpha });
  try {
    const mission = await postJson(`/environments/${state.env.id}/missions`, spec);
    setStatus(`Mission ${mission.index} (#${mission.id}) created; a vehicle can fly it now.`);
    await refreshMissions();
    refreshMaps(true);
  } catch (error) {
    $("mission-error").textContent = error.message;
    if (error.status === 409) $("mission-error").dataset.flying = "1";
  }
});

// ---- training runs and their val-mIoU line ----

const JOB_NAMES = { train: "training", pretrain: "pretraining", rebuild_maps: "map rebuild" };
const CANCEL_PATHS = { train: "training-runs", pretrain: "pretraining-runs" };

// How far a job is, in its own unit: pretraining steps, training epochs, fused frames.
function jobProgress(job) {
  const p = job.progress || {};
  if (p.step !== undefined && p.max_steps) return `step ${p.step} / ${p.max_steps}`;
  if (p.epoch !== undefined) return `epoch ${p.epoch + 1}${p.max_epochs ? ` / ${p.max_epochs}` : ""}`;
  if (p.frames !== undefined) return `${p.frames} frames fused`;
  if (job.result && job.result.epochs) return `${job.result.epochs} epochs`;
  return p.stage || "–";
}

// The time left of a running job at its rate so far (training: at most; it may stop early).
function jobTimeLeft(job) {
  if (job.status !== "running") return "–";
  const p = job.progress || {};
  let left = null;
  if (p.step && p.max_steps && p.elapsed_s) left = (p.elapsed_s / p.step) * (p.max_steps - p.step);
  else if (p.epoch !== undefined && p.max_epochs && job.started_at) {
    const elapsed = (Date.now() - Date.parse(job.started_at)) / 1000;
    left = (elapsed / (p.epoch + 1)) * (p.max_epochs - p.epoch - 1);
  }
  if (left === null || !Number.isFinite(left)) return "–";
  const text = left < 90 ? `${Math.round(left)} s` : `${Math.round(left / 60)} min`;
  return job.kind === "train" ? `≤ ${text}` : text;
}

async function refreshRuns() {
  state.jobs = await getJson(`/environments/${state.env.id}/jobs?limit=${PAGE}`);
  state.runs = state.jobs.filter((j) => j.kind === "train");
  const cancelled = state.jobs.find((r) => r.id === state.cancelling && r.status !== "running");
  if (cancelled) {
    setStatus(`${JOB_NAMES[cancelled.kind]} ${cancelled.number}: ${cancelled.status}.`);
    state.cancelling = null;
  }
  $("runs").tBodies[0].replaceChildren(...[...state.jobs].reverse().slice(0, 12).map((job) => {
    const active = job.status === "queued" || job.status === "running";
    const p = job.progress || {};
    const cancellable = active && CANCEL_PATHS[job.kind];
    return el("tr", { dataset: { jobId: job.id, kind: job.kind, status: job.status,
                                 ...(job.kind === "train" ? { runId: job.id } : {}) } },
      el("td", { title: `job ${job.id}` }, `${JOB_NAMES[job.kind] || job.kind} ${job.number}`),
      el("td", {}, job.mission_id ?? (job.kind === "train" ? "by hand" : "–")),
      el("td", {}, el("span", { class: `badge ${job.status}` }, job.status), job.error ? ` ${job.error.slice(0, 80)}` : ""),
      el("td", { class: "progress" }, jobProgress(job)),
      el("td", {}, pct(p.val_miou ?? (job.result && (job.result.best_val_miou ?? job.result.test_miou)))),
      el("td", { class: "left" }, jobTimeLeft(job)),
      el("td", {}, cancellable ? el("button", {
        type: "button", class: "small secondary cancel", onclick: () => cancelRun(job),
      }, "Cancel") : ""));
  }));
  if (!state.jobs.length) {
    $("runs").tBodies[0].replaceChildren(emptyRow(7, "no-jobs", "No jobs yet: " +
      (state.env.current_model_version === null ? "Pretrain or upload a model first " +
        `(\`ipp pretrain --env ${state.env.id}\`); ` : "") +
      "a training runs by itself once a mission's labels are in, or now with Queue training."));
  }
  await refreshEpochs();
}

$("train-queue").addEventListener("click", async () => {
  $("train-error").textContent = "";
  try {
    const run = await postJson(`/environments/${state.env.id}/training-runs`);
    setStatus(`Training ${run.number} queued (job ${run.id}).`);
    await refreshRuns();
  } catch (error) {
    $("train-error").textContent = error.message;
  }
});

async function cancelRun(job) {
  const name = `${JOB_NAMES[job.kind]} ${job.number}`;
  const lost = job.status === "running" ? " It stops at its next step and its work so far is " +
    "lost." : " It never runs.";
  if (!window.confirm(`Cancel ${name} (job ${job.id})?${lost}`)) return;
  try {
    const run = await postJson(`/${CANCEL_PATHS[job.kind]}/${job.id}/cancel`);
    // A running job stops at its next step: until then it is running, cancel requested.
    setStatus(run.status === "running"
      ? `${name}: cancel requested; it stops at its next step.`
      : `${name}: ${run.status}.`);
    if (run.status === "running") state.cancelling = job.id;
  } catch (error) {
    $("train-error").textContent = error.message;
  }
  await refreshRuns();
}

function svg(tag, attrs = {}, text) {
  const node = document.createElementNS(SVG, tag);
  for (const [k, v] of Object.entries(attrs)) node.setAttribute(k, v);
  if (text !== undefined) node.textContent = text;
  return node;
}

// The newest training run that has started, with its own epoch curve (the server's, so
// as many points as its row's epochs whenever the page was opened).
async function refreshEpochs() {
  const envId = state.env.id;
  const started = state.runs.filter((r) => r.status !== "queued");
  const run = started[started.length - 1];
  let points = [];
  if (run) {
    points = state.curves.get(run.id);
    if (!points) {
      points = await getJson(`/training-runs/${run.id}/epochs`);
      if (run.status !== "running") state.curves.set(run.id, points);
    }
  }
  if (state.env && state.env.id === envId) drawEpochChart(run, points); // not another area's
}

function drawEpochChart(run, curve) {
  const chart = $("epoch-chart");
  const [W, H, L, B] = [360, 180, 48, 32];
  chart.replaceChildren(svg("line", { x1: L, y1: H - B, x2: W - 10, y2: H - B, class: "axis" }),
    svg("line", { x1: L, y1: 6, x2: L, y2: H - B, class: "axis" }),
    svg("text", { x: 12, y: (H - B) / 2, class: "tick", "text-anchor": "middle",
      transform: `rotate(-90 12 ${(H - B) / 2})` }, "val mIoU (%)"),
    svg("text", { x: (L + W) / 2, y: H - 4, class: "tick", "text-anchor": "middle" }, "epoch"));
  delete chart.dataset.runId;
  chart.dataset.epochs = "0";
  if (!run) {
    $("epoch-caption").textContent = "val mIoU per epoch (no training run yet: one runs " +
      "after each labelled mission)";
    return;
  }
  const points = curve.filter((p) => p.val_miou !== null);
  const last = curve.length ? curve[curve.length - 1].epoch : 0;
  // A running run's axis reaches its most epochs; a finished one's the epochs it ran.
  const maxEpoch = Math.max(1, last, run.status === "running" ? run.progress.max_epochs || 0
    : (run.result && run.result.epochs) || 0);
  const top = Math.max(0.1, Math.ceil(10 * Math.max(0, ...points.map((p) => p.val_miou))) / 10);
  const x = (e) => L + (maxEpoch === 1 ? 0.5 : (e - 1) / (maxEpoch - 1)) * (W - L - 16);
  const y = (v) => H - B - (v / top) * (H - B - 10);
  for (const frac of [0, 0.5, 1]) {
    chart.append(svg("text", { x: L - 4, y: y(top * frac) + 4, class: "tick", "text-anchor": "end" },
      `${(100 * top * frac).toFixed(0)} %`));
  }
  for (const e of new Set([1, maxEpoch])) {
    chart.append(svg("text", { x: x(e), y: H - B + 13, class: "tick xtick", "text-anchor": "middle" },
      String(e)));
  }
  chart.append(svg("polyline", {
    class: "line", points: points.map((p) => `${x(p.epoch)},${y(p.val_miou)}`).join(" "),
  }));
  for (const p of points) {
    const dot = svg("circle", { cx: x(p.epoch), cy: y(p.val_miou), r: 3, class: "dot epoch" });
    dot.append(svg("title", {}, `epoch ${p.epoch}: val mIoU ${pct(p.val_miou)}`));
    chart.append(dot);
  }
  const best = points.length ? Math.max(...points.map((p) => p.val_miou)) : null;
  $("epoch-caption").textContent = `training ${run.number} (${run.status}): ${curve.length} of ` +
    `${maxEpoch} epoch(s), best val mIoU ${pct(best)}`;
  chart.dataset.runId = run.id;
  chart.dataset.epochs = curve.length;
}

// ---- the mIoU history per mission ----

async function refreshHistory() {
  const rows = await getJson(`/environments/${state.env.id}/history?limit=${PAGE}`);
  const chart = $("history-chart");
  const [W, H, L, R, B] = [720, 220, 48, 76, 34];
  chart.replaceChildren(svg("line", { x1: L, y1: H - B, x2: W - R, y2: H - B, class: "axis" }),
    svg("line", { x1: L, y1: 8, x2: L, y2: H - B, class: "axis" }),
    svg("line", { x1: W - R, y1: 8, x2: W - R, y2: H - B, class: "axis" }));
  chart.dataset.rows = rows.length;
  drawPerClass(rows);
  if (!rows.length) {
    chart.append(svg("text", { x: W / 2, y: H / 2, class: "tick", "text-anchor": "middle" },
      "no evaluations yet: fly a mission and label it"));
    return;
  }
  const slot = (W - L - R) / rows.length;
  const topPx = Math.max(1, ...rows.map((r) => Math.max(r.human_pixels, r.pseudo_pixels)));
  const topMiou = Math.max(0.1, ...rows.map((r) => Math.max(r.miou, r.miou_ci_high ?? 0)));
  const yPx = (v) => H - B - (v / topPx) * (H - B - 14);
  const yMiou = (v) => H - B - (v / topMiou) * (H - B - 14);
  const cx = (i) => L + slot * (i + 0.5);
  // The pretrained model's score, across the chart: what each mission's labels add to it.
  const baseline = rows.find((r) => r.mission_index === null);
  if (baseline) {
    chart.append(svg("line", { x1: L, x2: W - R, y1: yMiou(baseline.miou), y2: yMiou(baseline.miou),
      class: "baseline" }),
    svg("text", { x: W - R - 4, y: yMiou(baseline.miou) - 4, class: "tick baseline-label",
      "text-anchor": "end" }, `pretrained ${pct(baseline.miou)}`));
  }
  rows.forEach((r, i) => {
    const bw = Math.min(18, slot / 3);
    chart.append(svg("rect", { x: cx(i) - bw - 1, y: yPx(r.human_pixels), width: bw,
      height: H - B - yPx(r.human_pixels), class: "bar human" }),
    svg("rect", { x: cx(i) + 1, y: yPx(r.pseudo_pixels), width: bw,
      height: H - B - yPx(r.pseudo_pixels), class: "bar pseudo" }),
    svg("text", { x: cx(i), y: H - B + 14, class: "tick", "text-anchor": "middle" },
      r.mission_index === null ? "pre" : `m${r.mission_index}`),
    svg("text", { x: cx(i), y: H - B + 27, class: "tick", "text-anchor": "middle" }, `v${r.model_version}`));
  });
  chart.append(svg("polyline", { class: "line", points: rows.map((r, i) => `${cx(i)},${yMiou(r.miou)}`).join(" ") }));
  rows.forEach((r, i) => {
    // The bootstrap 95 % interval over the test images, where the service has one.
    if (r.miou_ci_low !== null && r.miou_ci_high !== null) {
      const [lo, hi] = [yMiou(r.miou_ci_low), yMiou(r.miou_ci_high)];
      chart.append(svg("path", { class: "ci", d: `M${cx(i) - 4},${lo}H${cx(i) + 4}M${cx(i)},${lo}` +
        `V${hi}M${cx(i) - 4},${hi}H${cx(i) + 4}` }));
    }
  });
  rows.forEach((r, i) => {
    const dot = svg("circle", { cx: cx(i), cy: yMiou(r.miou), r: 4, class: "dot miou" });
    // The wait from the mission's last answer to this model (what delays the next mission).
    const w = r.wait;
    const wait = w && w.promoted_s !== null ? `; ${w.promoted_s.toFixed(0)} s from its last answer ` +
      `to this model (job started ${w.started_s?.toFixed(1) ?? "–"} s, first epoch ` +
      `${w.first_epoch_s?.toFixed(1) ?? "–"} s` +
      (w.maps_rebuilt_s != null ? `; maps rebuilt with it ${w.maps_rebuilt_s.toFixed(0)} s)` : ")")
      : "";
    const ci = r.miou_ci_low !== null && r.miou_ci_high !== null
      ? ` (95 % interval ${pct(r.miou_ci_low)} – ${pct(r.miou_ci_high)})` : "";
    dot.append(svg("title", {}, `mission ${r.mission_index ?? "–"}, v${r.model_version}: mIoU ` +
      `${pct(r.miou)}${ci}, ${r.human_pixels} human px, ${r.pseudo_pixels} pseudo px so far` + wait));
    chart.append(dot, svg("text", { x: cx(i) + 6, y: yMiou(r.miou) - 6, class: "tick" },
      pct(r.miou)));
  });
  for (const frac of [0, 0.5, 1]) {
    chart.append(svg("text", { x: L - 4, y: yMiou(topMiou * frac) + 4, class: "tick", "text-anchor": "end" },
      `${(100 * topMiou * frac).toFixed(0)} %`),
    svg("text", { x: W - R + 4, y: yPx(topPx * frac) + 4, class: "tick" },
      `${Math.round(topPx * frac)} px`));
  }
}

// Each evaluation's IoU per class, in percent (the classes the test images score).
function drawPerClass(rows) {
  const table = $("per-class");
  table.hidden = $("per-class-title").hidden = !rows.length;
  const ids = [...new Set(rows.flatMap((r) => Object.keys(r.per_class_iou)))]
    .sort((a, b) => Number(a) - Number(b));
  const name = (id) => (state.env.classes.find((c) => String(c.id) === id) || { name: `class ${id}` }).name;
  table.tHead.replaceChildren(el("tr", {}, el("th", {}, "mission"), el("th", {}, "model"),
    ...ids.map((id) => el("th", { dataset: { classId: id } }, name(id))), el("th", {}, "mIoU")));
  table.tBodies[0].replaceChildren(...rows.map((r) => el("tr", {},
    el("td", {}, r.mission_index === null ? "pretrained" : r.mission_index),
    el("td", {}, `v${r.model_version}`),
    ...ids.map((id) => el("td", {}, pct(r.per_class_iou[id]))), el("td", {}, pct(r.miou)))));
}

// ---- model versions and rollback ----

async function refreshVersions() {
  const [versions, activations] = await Promise.all([
    getJson(`/environments/${state.env.id}/model-versions?limit=${PAGE}`),
    getJson(`/environments/${state.env.id}/model-activations?limit=${PAGE}`),
  ]);
  state.versions = versions;
  const current = versions.find((v) => v.current);
  const madeBy = (jobId) => {
    const job = (state.jobs || []).find((j) => j.id === jobId);
    return job ? `${JOB_NAMES[job.kind] || job.kind} ${job.number}` : `job ${jobId}`;
  };
  $("versions").tBodies[0].replaceChildren(...[...versions].reverse().map((v) => {
    const label = current && v.version < current.version ? "Roll back" : "Activate";
    return el("tr", { dataset: { versionId: v.id, version: v.version, current: v.current } },
      el("td", { title: `model version id ${v.id}` }, `v${v.version}`),
      el("td", { class: "parent" }, v.parent_version === null ? "–" : `v${v.parent_version}`),
      el("td", { title: v.job_id === null ? "" : `job ${v.job_id}` },
        v.job_id === null ? "–" : madeBy(v.job_id)),
      el("td", {}, pct(v.val_miou)),
      el("td", { class: "why", dataset: { rule: v.promotion_rule } }, v.promoted_because),
      el("td", {}, when(v.created_at)),
      el("td", {}, v.current ? el("span", { class: "badge current" }, "current")
        : el("button", { type: "button", class: "small activate", onclick: () => activate(v) }, label)));
  }));
  if (!versions.length) {
    const id = state.env.id;
    $("versions").tBodies[0].replaceChildren(emptyRow(7, "no-model", "No model yet: Pretrain " +
      `or upload a model: \`ipp pretrain --env ${id}\` on a labelled dataset (yours, or one ` +
      `uploaded to POST /environments/${id}/pretraining-images), or \`--init random\`.`));
  }
  // Rolled back (or activated) below the newest version: the next training replaces it.
  const newest = versions.reduce((a, v) => (a && a.version > v.version ? a : v), null);
  const note = $("versions-note");
  note.hidden = !(current && newest && current.version < newest.version);
  note.textContent = note.hidden ? "" : `v${current.version} is current, not the newest ` +
    `(v${newest.version}): the next training (after the next mission, or Queue training) ` +
    `replaces it with v${newest.version + 1}, since every training's model is promoted.`;
  $("activations").replaceChildren(...[...activations].reverse().slice(0, 20).map((a) =>
    el("li", { dataset: { reason: a.reason } },
      `${when(a.created_at)}: v${a.version} ${a.reason}` +
      (a.previous_version !== null ? ` (was v${a.previous_version})` : "") +
      (a.principal ? ` by ${a.principal}` : "") + (a.job_id ? `, job ${a.job_id}` : ""))));
}

async function activate(version) {
  const current = state.versions.find((v) => v.current);
  const verb = current && version.version < current.version ? "Roll back to" : "Activate";
  if (!window.confirm(`${verb} v${version.version}` +
      (current ? ` (current: v${current.version})` : "") + "? It is served at once and the " +
      "maps are rebuilt with it; the next training replaces it with a new version.")) return;
  try {
    const a = await postJson(`/environments/${state.env.id}/model-versions/${version.id}/activate`);
    setStatus(`v${a.version} is current (${a.reason} from v${a.previous_version}); ` +
      `maps are rebuilt by job ${a.job_id}; the next training replaces it.`);
  } catch (error) {
    setStatus(error.message, true);
  }
  await Promise.all([refreshArea(), refreshVersions()]);
  refreshMaps(true);
}

// ---- live events (fetch + ReadableStream: the request carries the token) ----

function schedule(name, fn, ms = 150) {
  if (state.timers.has(name)) return;
  state.timers.set(name, setTimeout(() => {
    state.timers.delete(name);
    Promise.resolve(fn()).catch((error) => setStatus(error.message, true));
  }, ms));
}

const REFRESH_ON = {
  "frame.stored": ["missions"],
  "frame.fused": ["maps"],
  "waypoint.planned": ["missions", "maps"],
  "mission.status": ["missions", "maps"],
  "tasks.created": ["missions"],
  "labeling.progress": ["missions"],
  "job.queued": ["runs"],
  "job.started": ["runs"],
  "job.epoch": ["runs"],
  "job.finished": ["runs", "history", "versions", "area"],
  "job.failed": ["runs"],
  "job.cancelled": ["runs"],
  "model.promoted": ["versions", "history", "area"],
  "model.activated": ["versions", "area", "maps"],
  "maps.rebuilt": ["maps", "missions"],
  "maps.superseded": ["missions"],
};
const REFRESHERS = {
  missions: refreshMissions, maps: () => refreshMaps(), runs: refreshRuns,
  history: refreshHistory, versions: refreshVersions, area: refreshArea,
};

function onEvent(kind, event) {
  for (const name of REFRESH_ON[kind] || []) schedule(name, REFRESHERS[name], name === "maps" ? 300 : 150);
}

function setLive(text, live) {
  $("live").textContent = text;
  $("live").classList.toggle("on", live);
  state.live = live;
}

function stopLive() {
  if (state.stream) state.stream.abort();
  state.stream = null;
  clearInterval(state.poller);
  state.poller = null;
  for (const timer of state.timers.values()) clearTimeout(timer);
  state.timers.clear();
  setLive("offline", false);
}

function startPolling() {
  setLive("polling", false);
  clearInterval(state.poller);
  state.poller = setInterval(() => refreshAll(), POLL_MS);
}

function startLive() {
  const controller = new AbortController();
  state.stream = controller;
  const envId = state.env.id;
  (async () => {
    let attempt = 0;
    while (!controller.signal.aborted) {
      try {
        const headers = { Accept: "text/event-stream" };
        if (state.lastEventId !== null) headers["Last-Event-ID"] = state.lastEventId;
        const response = await api("GET", `/events?environment_id=${envId}`, { signal: controller.signal, headers });
        attempt = 0;
        setLive("live", true);
        clearInterval(state.poller);
        await readStream(response.body, controller.signal);
      } catch (error) {
        if (controller.signal.aborted) return;
        if (error.status === 404 || error.status === 405) {
          startPolling(); // a service without the event stream: re-read every few seconds
          return;
        }
        if (error.status === 401 || error.status === 403) return;
      }
      if (controller.signal.aborted) return;
      setLive("reconnecting", false);
      refreshAll(); // what changed while the stream was down
      await new Promise((r) => setTimeout(r, RECONNECT_MS[Math.min(attempt++, RECONNECT_MS.length - 1)]));
    }
  })();
}

async function readStream(body, signal) {
  const reader = body.getReader();
  const decoder = new TextDecoder();
  let buffer = "";
  signal.addEventListener("abort", () => reader.cancel().catch(() => {}));
  for (;;) {
    const { value, done } = await reader.read();
    if (done) return;
    buffer += decoder.decode(value, { stream: true }).replace(/\r\n?/g, "\n");
    let end;
    while ((end = buffer.indexOf("\n\n")) >= 0) {
      const block = buffer.slice(0, end);
      buffer = buffer.slice(end + 2);
      dispatchBlock(block);
    }
  }
}

function dispatchBlock(block) {
  let id = null, kind = "message";
  const data = [];
  for (const line of block.split("\n")) {
    if (!line || line.startsWith(":")) continue;
    const colon = line.indexOf(":");
    const field = colon < 0 ? line : line.slice(0, colon);
    let value = colon < 0 ? "" : line.slice(colon + 1);
    if (value.startsWith(" ")) value = value.slice(1);
    if (field === "id") id = value;
    else if (field === "event") kind = value;
    else if (field === "data") data.push(value);
  }
  if (id !== null) state.lastEventId = id;
  if (!data.length) return;
  let event;
  try { event = JSON.parse(data.join("\n")); } catch (_) { return; }
  onEvent(kind, event);
}

// ---- start ----

IPP.setUp({ key: TOKEN_KEY, signedOut });
IPP.paletteSelect(() => refreshMaps(true));
$("path-mission").addEventListener("change", () => refreshMaps(true));
const reason = sessionStorage.getItem(REASON_KEY);
sessionStorage.removeItem(REASON_KEY);
if (IPP.token()) signIn(IPP.token());
else signedOut(reason || "");
