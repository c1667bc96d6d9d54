/* The recorded sessions page: GET /api/sessions, one row per session with its duration,
 * emission time and faults, the report command, the details (configuration, events, audit)
 * and the downloads (CSV, MCAP). Downloads are fetched with the token in the Authorization
 * header and saved from a blob, so the token never appears in a URL. */
import { readToken } from "./state.js"; // api.js needs the console page's DOM

const token = readToken();
const $ = (id) => document.getElementById(id);

function fmtS(s) {
  if (s === null || s === undefined) return "–";
  if (s < 60) return s.toFixed(1) + " s";
  return Math.floor(s / 60) + " min " + Math.round(s % 60) + " s";
}

async function get(url) {
  const r = await fetch(url, { headers: token ? { Authorization: "Bearer " + token } : {} });
  if (!r.ok) {
    let detail = r.statusText;
    try { detail = (await r.json()).detail || detail; } catch (_) { /* not JSON */ }
    throw new Error(`HTTP ${r.status}: ${detail}`);
  }
  return r;
}

async function download(url, filename, button) {
  const label = button.textContent;
  button.disabled = true;
  button.textContent = "preparing…";
  try {
    const blob = await (await get(url)).blob();
    const a = document.createElement("a");
    a.href = URL.createObjectURL(blob);
    a.download = filename;
    a.click();
    setTimeout(() => URL.revokeObjectURL(a.href), 10000);
  } catch (e) {
    $("sessions-status").textContent = `${filename}: ${e.message}`;
  } finally {
    button.disabled = false;
    button.textContent = label;
  }
}

function button(text, onClick, testid) {
  const b = document.createElement("button");
  b.type = "button";
  b.textContent = text;
  if (testid) b.dataset.testid = testid;
  b.addEventListener("click", onClick);
  return b;
}

async function showDetails(id) {
  const info = await (await get(`/api/sessions/${id}?audit_limit=200`)).json();
  $("details-title").hidden = false;
  $("details-title").textContent = `Session ${id}`;
  $("details").hidden = false;
  $("details").textContent = JSON.stringify({
    started_utc: info.started_utc, ended_utc: info.ended_utc, mode: info.mode,
    events: info.events, audit: info.audit, meta: info.meta,
  }, null, 2);
}

function row(s, db, current) {
  const tr = document.createElement("tr");
  if (s.id === current) tr.className = "current";
  const cells = [
    String(s.id) + (s.id === current ? " (recording)" : ""),
    (s.started_utc || "").replace("T", " ").slice(0, 19),
    fmtS(s.duration_s), fmtS(s.emission_s), String(s.n_faults ?? "–"), s.mode || "–",
    s.n_frames ? `${s.n_frames} frames` : "none",
  ];
  for (const [k, text] of cells.entries()) {
    const td = document.createElement("td");
    td.textContent = text;
    if (k >= 2 && k <= 4) td.className = "num";
    tr.append(td);
  }
  const report = document.createElement("td");
  const code = document.createElement("code");
  code.textContent = `python -m servo.report ${s.id} --db ${db}`;
  const replay = document.createElement("a");
  replay.href = `/static/replay.html?session=${s.id}`;
  replay.textContent = "replay";
  replay.dataset.testid = `replay-${s.id}`;
  report.append(replay, " ", code, " ", button("details", () => showDetails(s.id).catch((e) => {
    $("sessions-status").textContent = e.message;
  }), `details-${s.id}`));
  const dl = document.createElement("td");
  dl.append(
    button("CSV", (e) => download(`/api/sessions/${s.id}/telemetry.csv`,
                                  `session-${s.id}-telemetry.csv`, e.target), `csv-${s.id}`),
    " ",
    button("MCAP", (e) => download(`/api/sessions/${s.id}/export.mcap`,
                                   `session-${s.id}.mcap`, e.target), `mcap-${s.id}`));
  tr.append(report, dl);
  return tr;
}

async function load() {
  try {
    const data = await (await get("/api/sessions")).json();
    const body = $("sessions-table").querySelector("tbody");
    body.replaceChildren(...data.sessions.map((s) => row(s, data.db, data.current)));
    $("sessions-table").hidden = false;
    $("sessions-status").textContent = `${data.sessions.length} sessions in ${data.db}`;
  } catch (e) {
    $("sessions-status").textContent = token ? e.message
      : "No access token: open the console's link (http://…/?token=…) first.";
  }
}

load();
