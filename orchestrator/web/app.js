// The control panel: start/stop tasks through the REST API, follow one task live over server-sent events.
"use strict";

const $ = (id) => document.getElementById(id);
const TOKEN_KEY = "trisystem-token";
const FRAME_PERIOD_MS = 250;
const STATUS_PERIOD_MS = 500;
const LIST_PERIOD_MS = 2000;
const LOG_LIMIT = 400;

const panel = {
  options: null, chart: null, task: null, source: null, lastSubtask: null, lastSeq: 0, statusTimer: null,
};

const token = () => sessionStorage.getItem(TOKEN_KEY) || "";

function describeError(status, data) {
  const detail = data && data.detail;
  if (Array.isArray(detail)) {
    return `${status}: ` + detail.map((e) => `${(e.loc || []).slice(1).join(".") || "body"}: ${e.msg}`).join("; ");
  }
  return `${status}: ${detail || "request failed"}`;
}

async function api(method, path, body) {
  const headers = {};
  if (body !== undefined) headers["Content-Type"] = "application/json";
  if (method !== "GET") headers.Authorization = `Bearer ${token()}`;
  const response = await fetch(path, { method, headers, body: body === undefined ? undefined : JSON.stringify(body) });
  const isJson = (response.headers.get("content-type") || "").includes("json");
  const data = isJson ? await response.json() : null;
  if (!response.ok) throw new Error(describeError(response.status, data));
  return data;
}

function showError(message) { $("error").textContent = message || ""; }

function fillSelect(select, values, keep) {
  const previous = keep ? select.value : null;
  select.replaceChildren(...values.map((v) => new Option(v, v)));
  if (previous && values.includes(previous)) select.value = previous;
}

function fmt(value, digits = 3) { return value === null || value === undefined ? "–" : Number(value).toFixed(digits); }

function fmtCounts(counts) {
  const entries = Object.entries(counts || {});
  return entries.length ? entries.map(([k, v]) => `${k}: ${v}`).join(", ") : "0";
}

function log(event) {
  const li = document.createElement("li");
  const t = event.t === undefined || event.t === null ? "" : `${Number(event.t).toFixed(2)}s `;
  const { type, task, robot, t: _t, ...rest } = event;
  li.textContent = `${t}${type} ${JSON.stringify(rest)}`;
  li.title = li.textContent;
  li.className = `ev-${type}`;
  const list = $("log");
  list.prepend(li);
  while (list.children.length > LOG_LIMIT) list.lastChild.remove();
}

// Events that are too frequent for the log are shown only when something went wrong.
function worthLogging(event) {
  if (event.type === "verdict") return event.kind !== "progress";
  if (event.type === "chunk") return Boolean(event.reason);
  if (event.type === "rpc") return Boolean(event.error);
  return true;
}

function onEvent(event) {
  // The stream replays what the snapshot may have missed; a reconnect can repeat an event.
  if (event.seq <= panel.lastSeq) return;
  panel.lastSeq = event.seq;
  const chart = panel.chart;
  if (event.type === "verdict" && event.kind === "progress" && event.value !== null && event.value !== undefined) {
    chart.addValue(event.t, event.value);
    $("s-value").textContent = fmt(event.value);
  }
  if (event.type === "brain") {
    chart.addBrainCall(event.t, event.reason || "");
    if (event.subtask && event.subtask !== panel.lastSubtask) {
      panel.lastSubtask = event.subtask;
      chart.addSubtask(event.t, event.subtask);
      $("s-subtask").textContent = event.subtask;
    }
  }
  if (worthLogging(event)) log(event);
  scheduleDraw();
}

let drawPending = false;
function scheduleDraw() {
  if (drawPending) return;
  drawPending = true;
  requestAnimationFrame(() => { drawPending = false; panel.chart.draw(); });
}

function showStatus(task) {
  $("s-id").textContent = task.id;
  $("s-state").textContent = task.reason ? `${task.state} (${task.reason})` : task.state;
  $("s-state").dataset.state = task.state;
  $("s-subtask").textContent = task.current_subtask || "–";
  $("s-value").textContent = fmt(task.critic_value);
  $("s-epoch").textContent = task.epoch;
  $("s-brain").textContent = fmtCounts(task.brain_calls);
  $("s-preempt").textContent = fmtCounts(task.preemptions);
  $("s-success").textContent = task.twin_success === null ? "–" : String(task.twin_success);
  $("stop").disabled = task.done;
  $("start").disabled = !task.done;
}

function detach() {
  if (panel.source) panel.source.close();
  panel.source = null;
  clearInterval(panel.statusTimer);
  panel.statusTimer = null;
}

// Follow one task: its recent events seed the chart, then the live stream and a status poll take over.
function attach(task) {
  detach();
  panel.task = task.id;
  panel.lastSubtask = null;
  panel.lastSeq = 0;
  panel.chart.clear();
  $("log").replaceChildren();
  task.events.forEach(onEvent);
  showStatus(task);
  if (task.done) return;
  panel.source = new EventSource(`/api/tasks/${encodeURIComponent(task.id)}/events?after=${panel.lastSeq}`);
  panel.source.onmessage = (message) => onEvent(JSON.parse(message.data));
  panel.statusTimer = setInterval(refreshStatus, STATUS_PERIOD_MS);
}

async function refreshStatus() {
  if (!panel.task) return;
  try {
    const task = await api("GET", `/api/tasks/${encodeURIComponent(panel.task)}`);
    showStatus(task);
    if (task.done) { detach(); refreshTasks(); }
  } catch (error) { showError(error.message); }
}

async function refreshTasks() {
  const tasks = await api("GET", "/api/tasks");
  $("tasks").tBodies[0].replaceChildren(...tasks.map((t) => {
    const tr = document.createElement("tr");
    for (const v of [t.id, t.robot, t.mode, t.scenario, t.seed, t.state, t.twin_success ?? "–"]) {
      const td = document.createElement("td"); td.textContent = v; tr.append(td);
    }
    tr.addEventListener("click", () => attach(t));
    return tr;
  }));
  const live = tasks.find((t) => !t.done);
  if (live && live.id !== panel.task) attach(live);
}

async function refreshRobots() {
  const robots = await api("GET", "/api/robots");
  fillSelect($("robot"), robots.map((r) => r.id), true);
}

async function refreshHealth() {
  const pill = $("health");
  try {
    const health = await api("GET", "/api/health");
    pill.textContent = health.status || "ok";
    pill.className = "pill ok";
  } catch (error) {
    pill.textContent = "unreachable";
    pill.className = "pill bad";
  }
}

function refreshFrame() {
  const robot = $("robot").value;
  const img = $("frame");
  if (!robot) { setTimeout(refreshFrame, FRAME_PERIOD_MS); return; }
  // The next frame is requested only once the previous one has loaded or failed, so requests never pile up.
  img.onload = () => { $("frame-note").textContent = `${robot}, ${new Date().toLocaleTimeString()}`; later(); };
  img.onerror = () => { $("frame-note").textContent = "no frame yet"; later(); };
  img.src = `/api/robots/${encodeURIComponent(robot)}/frame.jpg?t=${Date.now()}`;
  function later() { setTimeout(refreshFrame, FRAME_PERIOD_MS); }
}

function showTokenState() {
  $("token-state").textContent = token() ? "token set for this tab" : "no token: start/stop will be refused";
}

async function start(event) {
  event.preventDefault();
  showError("");
  const body = {
    robot: $("robot").value,
    mode: $("mode").value,
    scenario: $("scenario").value,
    seed: Number($("seed").value),
    instruction: $("instruction").value,
  };
  try {
    const { id } = await api("POST", "/api/tasks", body);
    attach(await api("GET", `/api/tasks/${encodeURIComponent(id)}`));
    refreshTasks();
  } catch (error) { showError(error.message); }
}

async function stop() {
  showError("");
  if (!panel.task) return;
  try {
    showStatus(await api("POST", `/api/tasks/${encodeURIComponent(panel.task)}/stop`));
  } catch (error) { showError(error.message); }
}

async function main() {
  $("token-form").addEventListener("submit", (event) => {
    event.preventDefault();
    sessionStorage.setItem(TOKEN_KEY, $("token").value.trim());
    $("token").value = "";
    showTokenState();
  });
  $("start-form").addEventListener("submit", start);
  $("stop").addEventListener("click", stop);
  showTokenState();
  try {
    panel.options = await api("GET", "/api/options");
  } catch (error) { showError(`cannot load options: ${error.message}`); return; }
  fillSelect($("mode"), panel.options.modes);
  fillSelect($("scenario"), panel.options.scenarios);
  $("instruction").value = panel.options.instruction;
  panel.chart = new window.CriticChart($("chart"), panel.options.tau_succ);
  window.addEventListener("resize", scheduleDraw);
  const every = (fn, ms) => { const run = () => fn().catch((e) => showError(e.message)); run(); setInterval(run, ms); };
  every(refreshHealth, 3000);
  every(refreshRobots, 3000);
  every(refreshTasks, LIST_PERIOD_MS);
  refreshFrame();
}

document.addEventListener("DOMContentLoaded", main);
