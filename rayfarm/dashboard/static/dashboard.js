// rayfarm dashboard: shared helpers. Pages poll the JSON API every POLL_MS.
"use strict";
const POLL_MS = 1000;

function esc(s) {
  return String(s === null || s === undefined ? "" : s).replace(/[&<>"']/g,
    c => ({"&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;", "'": "&#39;"}[c]));
}

function duration(s) {
  if (s === null || s === undefined) return "—";
  s = Math.round(s);
  const h = Math.floor(s / 3600), m = Math.floor(s % 3600 / 60), r = s % 60;
  return h ? `${h}h${String(m).padStart(2, "0")}m` : m ? `${m}m${String(r).padStart(2, "0")}s` : `${r}s`;
}

async function getJSON(path) {
  const r = await fetch(path, {cache: "no-store"});
  if (!r.ok) throw new Error(`${path}: ${r.status}`);
  return r.json();
}

// The token lives in this browser's localStorage; every action sends it as a bearer token.
function token() { return localStorage.getItem("rayfarm-token") || ""; }

function setupToken() {
  const input = document.getElementById("token");
  input.value = token();
  input.addEventListener("input", () => localStorage.setItem("rayfarm-token", input.value.trim()));
}

async function act(job, action, body) {
  const msg = document.getElementById("message");
  msg.textContent = `${action}: sending…`;
  msg.dataset.status = "";  // set synchronously, before the request: a wait sees only this reply
  const headers = {"Content-Type": "application/json"};
  if (token()) headers["Authorization"] = "Bearer " + token();
  const r = await fetch(`/api/jobs/${encodeURIComponent(job)}/${action}`,
                        {method: "POST", headers, body: JSON.stringify(body || {})});
  const reply = await r.json().catch(() => ({}));
  msg.textContent = r.ok ? `${action}: done (${reply.state || reply.priority || ""})`
                         : `${action} refused (${r.status}): ${reply.error || ""}`;
  msg.dataset.status = String(r.status);
  return r.ok;
}

function progressBar(done, total) {
  const pct = total ? Math.round(100 * done / total) : 0;
  return `<span class="bar"><span style="width:${pct}%"></span></span> ${pct}%`;
}

function workerRow(w) {
  const rates = w.cache_hit_rates ? Object.entries(w.cache_hit_rates)
    .map(([t, r]) => `${t} ${Math.round(100 * r)}%`).join(", ") : "—";
  return `<tr data-worker="${esc(w.id)}"><td>${esc(w.id)}</td><td class="activity">${esc(w.activity)}</td>
    <td>${esc(w.current || "")}</td><td>${w.heartbeat_age_s.toFixed(1)}s</td><td>${esc(w.tiles_done || 0)}</td>
    <td>${esc(rates)}</td></tr>`;
}

function poll(draw) {
  const tick = async () => {
    try { await draw(); document.getElementById("error").textContent = ""; }
    catch (e) { document.getElementById("error").textContent = String(e); }
    setTimeout(tick, POLL_MS);
  };
  tick();
}
