// The netmarl live page: polls the dashboard's REST API and draws with plain canvas and
// SVG (no external assets: the field has no network to a CDN).
"use strict";

const COLORS = ["#2563eb", "#dc2626", "#059669", "#d97706", "#7c3aed", "#0891b2", "#db2777"];
const $ = (id) => document.getElementById(id);
const fmt = (x, d = 4) => (x === null || x === undefined || Number.isNaN(x)) ? "–" : Number(x).toFixed(d);
const fmtSci = (x) => (x === null || x === undefined) ? "–" : Number(x).toExponential(2);

async function getJson(path) {
  const r = await fetch(path, { cache: "no-store" });
  if (!r.ok) throw new Error(path + ": HTTP " + r.status);
  return r.json();
}

// "Nice" tick values covering [lo, hi].
function ticks(lo, hi, count) {
  if (!(hi > lo)) { hi = lo + 1; }
  const raw = (hi - lo) / count;
  const mag = Math.pow(10, Math.floor(Math.log10(raw)));
  const step = [1, 2, 2.5, 5, 10].map((m) => m * mag).find((s) => s >= raw) || raw;
  const out = [];
  for (let v = Math.ceil(lo / step) * step; v <= hi + step * 1e-9; v += step) out.push(v);
  return out;
}

function tickLabel(v, log) {
  if (log) return "1e" + Math.round(v);
  const a = Math.abs(v);
  if (a !== 0 && (a >= 1e5 || a < 1e-3)) return v.toExponential(1);
  return String(Math.round(v * 1e6) / 1e6);
}

// Draws line series on a canvas with axes, ticks, labels and a legend.
// opts: {xlabel, ylabel, log, series: [{name, points: [[x, y], ...]}]}
function drawPlot(canvas, opts) {
  const dpr = window.devicePixelRatio || 1;
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.round(w * dpr)) { canvas.width = Math.round(w * dpr); canvas.height = Math.round(h * dpr); }
  const ctx = canvas.getContext("2d");
  ctx.setTransform(dpr, 0, 0, dpr, 0, 0);
  ctx.clearRect(0, 0, w, h);
  const m = { l: 64, r: 12, t: 10, b: 40 };
  const pw = w - m.l - m.r, ph = h - m.t - m.b;
  const tf = (y) => opts.log ? (y > 0 ? Math.log10(y) : null) : y;
  let xs = [], ys = [], total = 0;
  for (const s of opts.series) for (const [x, y] of s.points) {
    const t = tf(y);
    if (t === null || !Number.isFinite(t)) continue;
    xs.push(x); ys.push(t); total++;
  }
  canvas.dataset.points = String(total);
  ctx.font = "11px system-ui, sans-serif";
  ctx.fillStyle = "#6b7280";
  ctx.strokeStyle = "#d9dde5";
  if (total === 0) {
    ctx.strokeRect(m.l, m.t, pw, ph);
    ctx.textAlign = "center";
    ctx.fillText("no data yet", m.l + pw / 2, m.t + ph / 2);
    return;
  }
  let x0 = Math.min(...xs), x1 = Math.max(...xs), y0 = Math.min(...ys), y1 = Math.max(...ys);
  if (x1 === x0) { x1 = x0 + 1; }
  if (y1 === y0) { const d = Math.abs(y0) * 0.05 || 0.5; y0 -= d; y1 += d; }
  const pad = (y1 - y0) * 0.05; y0 -= pad; y1 += pad;
  const X = (x) => m.l + (x - x0) / (x1 - x0) * pw;
  const Y = (y) => m.t + ph - (y - y0) / (y1 - y0) * ph;
  // Grid and ticks.
  ctx.lineWidth = 1;
  ctx.textAlign = "right"; ctx.textBaseline = "middle";
  const yt = opts.log ? ticks(Math.floor(y0), Math.ceil(y1), Math.max(1, Math.min(6, Math.ceil(y1) - Math.floor(y0)))).filter((v) => Number.isInteger(Math.round(v * 1e9) / 1e9)) : ticks(y0, y1, 5);
  for (const v of yt) {
    if (v < y0 || v > y1) continue;
    ctx.beginPath(); ctx.moveTo(m.l, Y(v)); ctx.lineTo(m.l + pw, Y(v)); ctx.stroke();
    ctx.fillText(tickLabel(v, opts.log), m.l - 6, Y(v));
  }
  ctx.textAlign = "center"; ctx.textBaseline = "top";
  for (const v of ticks(x0, x1, 6)) {
    if (v < x0 || v > x1) continue;
    ctx.beginPath(); ctx.moveTo(X(v), m.t); ctx.lineTo(X(v), m.t + ph); ctx.stroke();
    ctx.fillText(tickLabel(v, false), X(v), m.t + ph + 4);
  }
  ctx.strokeStyle = "#6b7280";
  ctx.strokeRect(m.l, m.t, pw, ph);
  // Axis labels.
  ctx.fillStyle = "#1d2330";
  ctx.fillText(opts.xlabel, m.l + pw / 2, h - 16);
  ctx.save(); ctx.translate(12, m.t + ph / 2); ctx.rotate(-Math.PI / 2);
  ctx.textBaseline = "middle"; ctx.fillText(opts.ylabel, 0, 0); ctx.restore();
  // Lines.
  opts.series.forEach((s, k) => {
    ctx.strokeStyle = COLORS[k % COLORS.length]; ctx.lineWidth = 1.6;
    ctx.beginPath(); let pen = false;
    for (const [x, y] of s.points) {
      const t = tf(y);
      if (t === null || !Number.isFinite(t)) { pen = false; continue; }
      if (pen) ctx.lineTo(X(x), Y(t)); else { ctx.moveTo(X(x), Y(t)); pen = true; }
    }
    ctx.stroke();
  });
  // Legend, top right.
  ctx.textAlign = "left"; ctx.textBaseline = "middle";
  const lw = Math.max(...opts.series.map((s) => ctx.measureText(s.name).width)) + 28;
  const lx = m.l + pw - lw - 6, ly = m.t + 6;
  ctx.fillStyle = "rgba(255,255,255,0.85)"; ctx.fillRect(lx, ly, lw, opts.series.length * 15 + 6);
  opts.series.forEach((s, k) => {
    ctx.fillStyle = COLORS[k % COLORS.length];
    ctx.fillRect(lx + 6, ly + 8 + k * 15, 14, 3);
    ctx.fillStyle = "#1d2330";
    ctx.fillText(s.name, lx + 24, ly + 10 + k * 15);
  });
}

let history = null;

function series(name, label) {
  const s = history && history.series.find((x) => x.name === name);
  return { name: label || name, points: s ? s.points : [] };
}

function drawPlots() {
  drawPlot($("plot-reward"), { xlabel: "round", ylabel: "averaged reward (per agent per round)",
    series: [series("reward_window", "last 100 rounds"), series("reward_running", "since round 0")] });
  drawPlot($("plot-disagreement"), { xlabel: "round", ylabel: "‖w_i − mean‖ (critic units)", log: true,
    series: [series("disagreement", "network RMS"), series("disagreement_local", "to neighbourhood, mean")] });
  const qs = history ? history.series.filter((s) => s.name.startsWith("q/")).map((s) => ({ name: "agent " + s.name.slice(2), points: s.points })) : [];
  drawPlot($("plot-q"), { xlabel: "round", ylabel: "Q(s*, a*)", series: qs.length ? qs : [{ name: "agents", points: [] }] });
  drawPlot($("plot-rps"), { xlabel: "round", ylabel: "rounds per second", series: [series("rounds_per_second", "rounds/s")] });
}

const SVG = "http://www.w3.org/2000/svg";
function drawGraph(topo) {
  const svg = $("graph");
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const n = topo.nodes.length;
  const pos = topo.nodes.map((i) => [Math.sin(2 * Math.PI * i / n), -Math.cos(2 * Math.PI * i / n)]);
  const alive = new Set(topo.alive);
  for (const e of topo.edges) {
    const l = document.createElementNS(SVG, "line");
    l.setAttribute("x1", pos[e.a][0]); l.setAttribute("y1", pos[e.a][1]);
    l.setAttribute("x2", pos[e.b][0]); l.setAttribute("y2", pos[e.b][1]);
    l.setAttribute("class", "edge " + e.state);
    const style = { live: ["#1f9d55", "none"], partial: ["#d97706", "0.06 0.03"], cut: ["#dc2626", "0.03 0.04"] }[e.state] || ["#999", "none"];
    l.setAttribute("stroke", style[0]); l.setAttribute("stroke-dasharray", style[1]);
    l.setAttribute("stroke-width", e.state === "live" ? 0.018 : 0.014);
    const t = document.createElementNS(SVG, "title");
    t.textContent = `${e.a} – ${e.b}: ${e.state}`;
    l.appendChild(t);
    svg.appendChild(l);
  }
  const r = Math.min(0.12, 1.6 / Math.max(n, 1));
  for (const i of topo.nodes) {
    const g = document.createElementNS(SVG, "g");
    const c = document.createElementNS(SVG, "circle");
    c.setAttribute("cx", pos[i][0]); c.setAttribute("cy", pos[i][1]); c.setAttribute("r", r);
    c.setAttribute("class", "node" + (alive.has(i) ? "" : " dead"));
    c.setAttribute("data-id", i);
    c.setAttribute("fill", alive.has(i) ? "#2563eb" : "#9ca3af");
    const label = document.createElementNS(SVG, "text");
    label.setAttribute("x", pos[i][0]); label.setAttribute("y", pos[i][1]);
    label.setAttribute("font-size", r * 1.1); label.setAttribute("fill", "#fff");
    label.setAttribute("text-anchor", "middle"); label.setAttribute("dominant-baseline", "central");
    label.textContent = i;
    g.appendChild(c); g.appendChild(label);
    svg.appendChild(g);
  }
  svg.dataset.nodes = String(n);
  svg.dataset.edges = String(topo.edges.length);
}

function drawTable(rows) {
  const body = $("agents").querySelector("tbody");
  body.textContent = "";
  for (const a of rows) {
    const tr = document.createElement("tr");
    const rejected = Object.entries(a.rejected).map(([k, v]) => `${k} ${v}`).join(", ") || "0";
    const cells = [a.id, a.alive ? "yes" : "DOWN", a.round ?? "–",
      a.last_seen_s === null ? "never" : fmt(a.last_seen_s, 1) + " s", a.degree ?? "–",
      a.neighbours.length + (a.missing.length ? ` (−${a.missing.length})` : ""),
      fmt(a.mu), fmt(a.td_error), fmtSci(a.disagreement), fmt(a.q_probe),
      `${a.gossip_sent ?? "–"} / ${a.gossip_received ?? "–"}`, rejected, a.checkpoint_round ?? "–"];
    cells.forEach((v, k) => {
      const td = document.createElement("td");
      td.textContent = String(v);
      if (k === 1 && !a.alive) td.className = "down";
      tr.appendChild(td);
    });
    body.appendChild(tr);
  }
}

async function refresh() {
  try {
    const [run, agents, topo] = await Promise.all([getJson("/api/v1/run"), getJson("/api/v1/agents"), getJson("/api/v1/topology")]);
    $("st-conn").hidden = true;
    $("run-id").textContent = `run ${run.run} · N = ${run.n} · ${run.spec.config.critic} critic · ${run.spec.config.actor} actor · ${run.spec.config.weights} weights · topology ${run.spec.config.topology}`;
    $("st-round").textContent = run.round ?? "–";
    $("st-rps").textContent = fmt(run.rounds_per_second, 0);
    $("st-s").textContent = fmt(run.s);
    $("st-reward").textContent = fmt(run.reward.window);
    $("st-running").textContent = fmt(run.reward.running);
    $("st-alive").textContent = `${run.agents_alive}/${run.agents_expected}`;
    $("st-dis").textContent = fmtSci(run.disagreement);
    $("st-paused").hidden = !run.paused;
    drawGraph(topo);
    drawTable(agents);
  } catch (e) {
    $("st-conn").hidden = false;
  }
}

async function refreshHistory() {
  try {
    history = await getJson("/api/v1/history?points=400");
    drawPlots();
  } catch (e) {
    $("st-conn").hidden = false;
  }
}

window.addEventListener("resize", drawPlots);
drawPlots();
refresh(); refreshHistory();
setInterval(refresh, 1000);
setInterval(refreshHistory, 2000);
