// The point-and-click page: plain JS over the JSON API of docs/SERVE.md (no build step).
"use strict";

const $ = (id) => document.getElementById(id);
const COLOURS = { red: "rgb(230, 30, 30)", green: "rgb(40, 210, 60)", yellow: "rgb(250, 220, 40)" };
const POLL_MS = 300;
const FRAME_SCALE = 6; // camera frames come enlarged 6x (64 px -> 384 px), markers drawn by the server

const page = {
  config: null,
  scenes: [],
  pixels: [], // clicked designated pixels, [row, col] at the task resolution
  goals: [],
  taskPoints: false, // true: run with the task's own points (the request leaves pixels out)
  episode: null,
  timer: null,
  shown: { frame: -1, predicted: -1 },
};

async function api(method, path, body) {
  const options = { method, headers: {} };
  // The server takes a POST only as JSON (its guard against cross-site requests).
  if (method === "POST") options.headers["Content-Type"] = "application/json";
  if (body !== undefined) options.body = JSON.stringify(body);
  const response = await fetch(path, options);
  const data = await response.json().catch(() => ({ error: `server: HTTP ${response.status}` }));
  if (!response.ok) throw new Error(data.error || `HTTP ${response.status}`);
  return data;
}

function showError(message) {
  $("error").textContent = message || "";
}

function option(value, text) {
  const el = document.createElement("option");
  el.value = value;
  el.textContent = text ?? value;
  return el;
}

// -- scenes and clicks ------------------------------------------------------------------------
function sceneName() {
  const chosen = $("scene").value;
  if (chosen !== "random") return chosen;
  return `random-${$("family").value}-${Math.max(0, parseInt($("random-seed").value, 10) || 0)}`;
}

function currentScene() {
  return page.scenes.find((s) => s.name === $("scene").value) || null;
}

function loadScene() {
  const random = $("scene").value === "random";
  $("random-fields").hidden = !random;
  $("use-task").disabled = random;
  const scene = currentScene();
  $("steps").value = scene ? scene.steps : page.config.default_steps;
  $("scene-image").src = `/api/scenes/${encodeURIComponent(sceneName())}/image.png`;
  clearClicks();
}

function clearClicks() {
  page.pixels = [];
  page.goals = [];
  page.taskPoints = false;
  drawOverlay();
}

function wanted() {
  return parseInt($("points").value, 10);
}

function hint() {
  const n = wanted();
  if (page.pixels.length < n) return `Click designated pixel ${page.pixels.length + 1} of ${n} (on an object).`;
  if (page.goals.length < n) return `Click the goal of pixel ${page.goals.length + 1}.`;
  return "Ready: choose a method and press Run (a new click starts again).";
}

function toCanvas(pixel, scale) {
  // Pixel centres sit on integers: pixel (r, c) covers [c, c+1) x [r, r+1) in image units.
  return [(pixel[1] + 0.5) * scale, (pixel[0] + 0.5) * scale];
}

function drawOverlay() {
  const canvas = $("overlay");
  const ctx = canvas.getContext("2d");
  ctx.clearRect(0, 0, canvas.width, canvas.height);
  const scale = canvas.width / page.config.image_size;
  const radius = Math.max(2, canvas.width / 48);
  page.goals.forEach((goal, i) => {
    const [x, y] = toCanvas(goal, scale);
    if (page.pixels[i]) {
      const [px, py] = toCanvas(page.pixels[i], scale);
      ctx.setLineDash([4, 4]);
      ctx.strokeStyle = "rgba(255, 255, 255, 0.5)";
      ctx.lineWidth = 1;
      ctx.beginPath(); ctx.moveTo(px, py); ctx.lineTo(x, y); ctx.stroke();
      ctx.setLineDash([]);
    }
    ctx.strokeStyle = COLOURS.green;
    ctx.lineWidth = 2;
    ctx.beginPath(); ctx.moveTo(x - 1.5 * radius, y); ctx.lineTo(x + 1.5 * radius, y);
    ctx.moveTo(x, y - 1.5 * radius); ctx.lineTo(x, y + 1.5 * radius); ctx.stroke();
    ctx.lineWidth = 1;
    ctx.beginPath(); ctx.arc(x, y, radius, 0, 2 * Math.PI); ctx.stroke();
  });
  page.pixels.forEach((pixel) => {
    const [x, y] = toCanvas(pixel, scale);
    ctx.fillStyle = COLOURS.red;
    ctx.beginPath(); ctx.arc(x, y, radius, 0, 2 * Math.PI); ctx.fill();
  });
  $("hint").textContent = hint();
}

function onClick(event) {
  const canvas = $("overlay");
  const rect = canvas.getBoundingClientRect();
  const size = page.config.image_size;
  const col = Math.floor(((event.clientX - rect.left) / rect.width) * size);
  const row = Math.floor(((event.clientY - rect.top) / rect.height) * size);
  if (row < 0 || col < 0 || row >= size || col >= size) return;
  const n = wanted();
  if (page.taskPoints || page.goals.length >= n) clearClicks();
  if (page.pixels.length < n) page.pixels.push([row, col]);
  else page.goals.push([row, col]);
  drawOverlay();
}

function useTaskPoints() {
  const scene = currentScene();
  if (!scene) return;
  page.pixels = scene.pixels.map((p) => p.slice());
  page.goals = scene.goals.map((g) => g.slice());
  $("points").value = String(Math.min(scene.pixels.length, page.config.max_points));
  page.taskPoints = true;
  drawOverlay();
}

function parseOptions(text) {
  // "key=value; key=value", the method language of `vfmpc eval` (values stay text).
  const options = {};
  for (const part of text.split(";").map((s) => s.trim()).filter(Boolean)) {
    const at = part.indexOf("=");
    if (at < 1) throw new Error(`options: ${JSON.stringify(part)} is not key=value`);
    options[part.slice(0, at).trim()] = part.slice(at + 1).trim();
  }
  return options;
}

// -- an episode -------------------------------------------------------------------------------
async function run() {
  showError("");
  let body;
  try {
    body = {
      scene: sceneName(),
      method: $("method").value,
      options: parseOptions($("options").value),
    };
    // An empty steps box leaves steps out: the scene's own length.
    const steps = $("steps").value.trim();
    if (steps !== "") body.steps = Number(steps);
    if (!page.taskPoints) {
      body.pixels = page.pixels;
      body.goals = page.goals;
    }
  } catch (err) {
    showError(err.message);
    return;
  }
  $("run").disabled = true;
  $("status").textContent = body.method === "visual_mpc" ? "starting (the first visual_mpc run loads the model)…" : "starting…";
  try {
    const { id } = await api("POST", "/api/episodes", body);
    startWatching(id);
  } catch (err) {
    $("run").disabled = false;
    $("status").textContent = "";
    showError(err.message);
  }
}

function startWatching(id) {
  page.episode = id;
  page.shown = { frame: -1, predicted: -1 };
  $("steps-table").querySelector("tbody").innerHTML = "";
  $("predicted").removeAttribute("src");
  $("predicted").hidden = true;
  $("download-json").hidden = true;
  $("download-gif").hidden = true;
  $("run").disabled = true;
  $("stop").disabled = false;
  clearTimeout(page.timer);
  poll();
}

async function stop() {
  if (!page.episode) return;
  try {
    await api("POST", `/api/episodes/${page.episode}/stop`);
  } catch (err) {
    showError(err.message);
  }
}

// One request at a time: the next poll is scheduled when this one's answer is in, so a slow
// answer never piles requests up behind it.
async function poll() {
  const id = page.episode;
  let state;
  try {
    state = await api("GET", `/api/episodes/${id}`);
  } catch (err) {
    if (id === page.episode) {
      showError(err.message);
      $("run").disabled = false;
    }
    return;
  }
  if (id !== page.episode) return;
  render(state);
  if (!["done", "failed", "stopped"].includes(state.status)) {
    page.timer = setTimeout(poll, POLL_MS);
  } else {
    $("run").disabled = false;
    $("stop").disabled = true;
    for (const [link, file] of [["download-json", "episode.json"], ["download-gif", "episode.gif"]]) {
      $(link).href = `/api/episodes/${id}/${file}`;
      $(link).hidden = state.truth.length === 0;
    }
  }
}

function render(state) {
  const status = $("status");
  const queued = state.status === "queued" && state.queue_position !== null ? ` (place ${state.queue_position + 1})` : "";
  status.textContent = `${state.method} on ${state.scene}: ${state.status}${queued}, step ${state.step} of ${state.steps}`;
  status.dataset.status = state.status;
  if (state.error) showError(`episode: ${state.error}`);
  const last = state.truth.length - 1;
  if (last >= 0 && last !== page.shown.frame) {
    $("frame").src = `/api/episodes/${state.id}/frames/${last}.png?scale=${FRAME_SCALE}`;
    $("t").textContent = String(last);
    page.shown.frame = last;
  }
  const planned = state.predicted.length ? state.predicted[state.predicted.length - 1] : -1;
  if (planned >= 0 && planned !== page.shown.predicted) {
    $("predicted").src = `/api/episodes/${state.id}/predicted/${planned}.png`;
    $("predicted").hidden = false;
    $("predicted-caption").textContent = `the plan chosen at t=${planned}: its predicted frames and P(pixel) after H steps`;
    page.shown.predicted = planned;
  } else if (planned < 0 && last >= 0) {
    $("predicted-caption").textContent = `${state.method} makes no video predictions (only visual_mpc does)`;
  }
  const d = state.distance_per_step;
  $("distance").textContent = d.length ? `${fixed(d[d.length - 1], 2)} px` : "–";
  plot(d, state.steps);
  table(state);
}

// The API writes a number it could not compute (NaN) as null.
function fixed(value, digits) {
  return value === null || value === undefined ? "–" : Number(value).toFixed(digits);
}

function table(state) {
  const body = $("steps-table").querySelector("tbody");
  const d = state.distance_per_step;
  for (let t = body.rows.length; t < d.length; t++) {
    const timing = t > 0 ? state.timings[t - 1] || {} : {};
    const action = t > 0 && state.actions[t - 1] ? state.actions[t - 1].map((a) => fixed(a, 2)).join(", ") : "";
    const cell = (v) => (v === undefined ? "" : fixed(v, 3));
    const row = body.insertRow();
    row.dataset.t = String(t);
    row.dataset.distance = String(d[t]);
    row.innerHTML = `<td>${t}</td><td class="distance">${fixed(d[t], 2)}</td><td>${cell(timing.total_s)}</td>` +
      `<td>${cell(timing.model_s)}</td><td>${cell(timing.flow_s)}</td><td>${cell(timing.step_wall_s)}</td><td>${action}</td>`;
  }
}

function plot(distances, steps) {
  const canvas = $("plot");
  const ctx = canvas.getContext("2d");
  const w = canvas.width, h = canvas.height, left = 40, right = 12, top = 12, bottom = 28;
  ctx.clearRect(0, 0, w, h);
  const xmax = Math.max(steps, distances.length - 1, 1);
  const ymax = Math.max(1, ...distances.filter(Number.isFinite)) * 1.1;
  const x = (t) => left + (t / xmax) * (w - left - right);
  const y = (v) => top + (1 - v / ymax) * (h - top - bottom);
  ctx.strokeStyle = "#555";
  ctx.fillStyle = "#aaa";
  ctx.font = "11px system-ui, sans-serif";
  ctx.beginPath(); ctx.moveTo(left, top); ctx.lineTo(left, h - bottom); ctx.lineTo(w - right, h - bottom); ctx.stroke();
  for (let i = 0; i <= 4; i++) {
    const v = (ymax * i) / 4;
    ctx.fillText(v.toFixed(1), 4, y(v) + 4);
  }
  for (let t = 0; t <= xmax; t += Math.max(1, Math.ceil(xmax / 10))) ctx.fillText(String(t), x(t) - 3, h - bottom + 14);
  ctx.fillText("step", w - right - 26, h - 4);
  if (!distances.length) return;
  ctx.strokeStyle = COLOURS.green;
  ctx.lineWidth = 2;
  ctx.beginPath();
  let drawing = false; // a null distance (not computable) breaks the line
  distances.forEach((v, t) => {
    if (!Number.isFinite(v)) { drawing = false; return; }
    if (drawing) ctx.lineTo(x(t), y(v)); else ctx.moveTo(x(t), y(v));
    drawing = true;
  });
  ctx.stroke();
  ctx.fillStyle = COLOURS.green;
  distances.forEach((v, t) => {
    if (Number.isFinite(v)) { ctx.beginPath(); ctx.arc(x(t), y(v), 3, 0, 2 * Math.PI); ctx.fill(); }
  });
}

// -- start ------------------------------------------------------------------------------------
async function init() {
  try {
    page.config = await api("GET", "/api/config");
    page.scenes = await api("GET", "/api/scenes");
  } catch (err) {
    showError(err.message);
    return;
  }
  const c = page.config;
  $("server-info").textContent = `Scenes: suite '${c.suite}' (${c.image_size}x${c.image_size}); checkpoint '${c.checkpoint}'.`;
  for (const scene of page.scenes) $("scene").appendChild(option(scene.name));
  $("scene").appendChild(option("random", "random…"));
  for (const family of c.families) $("family").appendChild(option(family));
  for (const method of c.methods) $("method").appendChild(option(method));
  $("method").value = c.methods.includes("visual_mpc") ? "visual_mpc" : c.methods[0];
  $("steps").max = String(c.max_steps);
  $("points").innerHTML = "";
  for (let n = 1; n <= c.max_points; n++) $("points").appendChild(option(String(n)));
  $("scene").addEventListener("change", loadScene);
  $("random-seed").addEventListener("change", loadScene);
  $("family").addEventListener("change", loadScene);
  $("points").addEventListener("change", clearClicks);
  $("overlay").addEventListener("click", onClick);
  $("clear").addEventListener("click", clearClicks);
  $("use-task").addEventListener("click", useTaskPoints);
  $("run").addEventListener("click", run);
  $("stop").addEventListener("click", stop);
  $("scene-image").addEventListener("error", () => showError(`scene: cannot load ${sceneName()}`));
  loadScene();
  plot([], 1);
  document.body.dataset.ready = "true";
}

init();
