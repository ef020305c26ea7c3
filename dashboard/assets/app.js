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
const pct = (r) => (r === null || r === undefined) ? "–" : (100 * r).toFixed(1) + " %";

// Loss band of one direction of an edge (what the receiving agent counted over the
// recent polls): none (no round in the window), ok (under the threshold), lossy
// (chronically: the dashboard's verdict), bad (lossy and a quarter or more missing).
function lossBand(d) {
  if (!d || d.missing_ratio === null) return "none";
  if (!d.lossy) return "ok";
  return d.missing_ratio >= 0.25 ? "bad" : "lossy";
}
const BAND_COLOUR = { none: "#9ca3af", ok: "#1f9d55", lossy: "#d97706", bad: "#dc2626" };
// Heavier with more loss, so a lossy edge stands out in a dense graph too.
const lossWidth = (d) => 0.012 + 0.05 * Math.min(1, (d && d.missing_ratio) || 0);

function describe(d, polls) {
  if (!d) return "no counts yet";
  const w = d.window;
  return `${d.from} → ${d.to}: ${w.delivered} delivered, ${w.missing} missing (${w.late} of them late) in the last ${polls} polls` +
    ` = ${pct(d.missing_ratio)} missing${d.lossy ? " — LOSSY" : ""}; since start ${d.total.delivered} / ${d.total.late} / ${d.total.missing};` +
    ` wait ${fmt(d.wait_ms, 1)} ms, delay p90 ${fmt(d.delay_p90_ms, 1)} ms`;
}

function drawGraph(topo, loss) {
  const svg = $("graph");
  while (svg.firstChild) svg.removeChild(svg.firstChild);
  const n = topo.nodes.length;
  const pos = topo.nodes.map((i) => [Math.sin(2 * Math.PI * i / n), -Math.cos(2 * Math.PI * i / n)]);
  const alive = new Set(topo.alive);
  const dir = new Map(loss.edges.map((d) => [d.from + ">" + d.to, d]));
  // Last round's edges, then every chronically lossy pair that is not among them.
  const pairs = new Map(topo.edges.map((e) => [e.a + "-" + e.b, { a: e.a, b: e.b, state: e.state }]));
  for (const d of loss.edges) {
    if (!d.lossy) continue;
    const a = Math.min(d.from, d.to), b = Math.max(d.from, d.to);
    if (!pairs.has(a + "-" + b)) pairs.set(a + "-" + b, { a, b, state: "earlier" });
  }
  const dash = { live: "none", partial: "0.06 0.03", cut: "0.03 0.04", earlier: "0.01 0.03" };
  let lossy = 0;
  for (const e of pairs.values()) {
    const g = document.createElementNS(SVG, "g");
    g.setAttribute("class", "edge " + e.state);
    g.dataset.a = e.a; g.dataset.b = e.b;
    const mid = [(pos[e.a][0] + pos[e.b][0]) / 2, (pos[e.a][1] + pos[e.b][1]) / 2];
    // Each half shows what the agent at its end received from the other one.
    const lines = [];
    for (const [to, from] of [[e.a, e.b], [e.b, e.a]]) {
      const d = dir.get(from + ">" + to);
      const band = lossBand(d);
      if (d && d.lossy) lossy++;
      const l = document.createElementNS(SVG, "line");
      l.setAttribute("x1", pos[to][0]); l.setAttribute("y1", pos[to][1]);
      l.setAttribute("x2", mid[0]); l.setAttribute("y2", mid[1]);
      l.setAttribute("class", "half " + band);
      l.dataset.from = from; l.dataset.to = to;
      l.dataset.missingRatio = d && d.missing_ratio !== null ? String(d.missing_ratio) : "";
      l.setAttribute("stroke", BAND_COLOUR[band]);
      l.setAttribute("stroke-width", lossWidth(d));
      l.setAttribute("stroke-dasharray", dash[e.state] || "none");
      if (e.state === "earlier") l.setAttribute("stroke-opacity", "0.6");
      g.appendChild(l);
      lines.push(describe(d, loss.window_polls));
    }
    const t = document.createElementNS(SVG, "title");
    const state = { live: "both heard", partial: "heard one way", cut: "intended, neither heard", earlier: "not in last round's graph" }[e.state] || e.state;
    t.textContent = `${e.a} – ${e.b} (last round: ${state})\n` + lines.join("\n");
    g.appendChild(t);
    svg.appendChild(g);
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
  svg.dataset.edges = String(pairs.size);
  svg.dataset.lossy = String(lossy);
  $("loss-window").textContent = `${loss.window_polls} state polls`;
  $("loss-threshold").textContent = pct(loss.lossy_ratio);
}

// The directed edges, worst first (the lossy ones, then by missing ratio).
const EDGE_ROWS = 12;
function drawEdgeTable(loss) {
  const body = $("edges").querySelector("tbody");
  body.textContent = "";
  const sorted = loss.edges.slice().sort((x, y) =>
    (y.lossy - x.lossy) || ((y.missing_ratio ?? -1) - (x.missing_ratio ?? -1)) || (x.to - y.to) || (x.from - y.from));
  for (const d of sorted.slice(0, EDGE_ROWS)) {
    const tr = document.createElement("tr");
    tr.className = lossBand(d);
    tr.dataset.from = d.from; tr.dataset.to = d.to;
    const cells = [`${d.from} → ${d.to}`, d.window.delivered + d.window.missing, d.window.delivered,
      d.window.late, d.window.missing, pct(d.missing_ratio), d.lossy ? "lossy" : "",
      `${d.total.delivered} / ${d.total.late} / ${d.total.missing}`, fmt(d.wait_ms, 1), fmt(d.delay_p90_ms, 1)];
    cells.forEach((v) => {
      const td = document.createElement("td");
      td.textContent = String(v);
      tr.appendChild(td);
    });
    body.appendChild(tr);
  }
  const lossy = loss.edges.filter((d) => d.lossy).length;
  const more = Math.max(0, sorted.length - EDGE_ROWS);
  $("edges-caption").textContent = `Gossip per edge, from → to as the receiving agent counted it over the last ${loss.window_polls} state polls: ` +
    `${lossy} of ${loss.edges.length} directed edges lossy (≥ ${pct(loss.lossy_ratio)} of at least ${loss.min_rounds} rounds missing)` +
    (more ? `; ${more} more not shown` : "");
}

function drawClock(clock) {
  $("st-clock").hidden = !clock;
  if (!clock) return;
  $("st-period").textContent = String(clock.period_ms);
  $("st-tps").textContent = fmt(clock.ticks_per_second, 1);
  $("st-p50").textContent = fmt(clock.tick_p50_ms, 1);
  $("st-p99").textContent = fmt(clock.tick_p99_ms, 1);
}

function drawTable(rows) {
  const body = $("agents").querySelector("tbody");
  body.textContent = "";
  for (const a of rows) {
    const tr = document.createElement("tr");
    const rejected = Object.entries(a.rejected).map(([k, v]) => `${k} ${v}`).join(", ") || "0";
    const state = a.alive ? "yes" : (a.unreachable ? "unreachable" : "DOWN");
    const cells = [a.id, state, a.round ?? "–",
      a.last_seen_s === null ? "never" : fmt(a.last_seen_s, 1) + " s", a.degree ?? "–",
      a.neighbours.length + (a.missing.length ? ` (−${a.missing.length})` : ""),
      fmt(a.mu), fmt(a.td_error), fmtSci(a.disagreement), fmt(a.q_probe),
      `${a.gossip_sent ?? "–"} / ${a.gossip_received ?? "–"}`, rejected, a.checkpoint_round ?? "–",
      a.unreachable_neighbours.length ? a.unreachable_neighbours.join(", ") : "–"];
    cells.forEach((v, k) => {
      const td = document.createElement("td");
      td.textContent = String(v);
      if ((k === 1 && !a.alive) || (k === cells.length - 1 && a.unreachable_neighbours.length)) td.className = "down";
      tr.appendChild(td);
    });
    body.appendChild(tr);
  }
}

async function refresh() {
  try {
    const [run, agents, topo, loss] = await Promise.all([getJson("/api/v1/run"), getJson("/api/v1/agents"),
      getJson("/api/v1/topology"), getJson("/api/v1/edges")]);
    $("st-conn").hidden = true;
    $("run-id").textContent = `run ${run.run} · N = ${run.n} · ${run.spec.agents.critic} critic · ${run.spec.agents.actor} actor · ${run.spec.agents.weights} weights · topology ${run.spec.agents.topology}`;
    $("st-round").textContent = run.round ?? "–";
    $("st-rps").textContent = fmt(run.rounds_per_second, 0);
    $("st-s").textContent = fmt(run.s);
    $("st-reward").textContent = fmt(run.reward.window);
    $("st-running").textContent = fmt(run.reward.running);
    $("st-alive").textContent = `${run.agents_alive}/${run.agents_expected}`;
    $("st-dis").textContent = fmtSci(run.disagreement);
    $("st-paused").hidden = !run.paused;
    $("st-edges").textContent = run.edges_intended === null ? "–" : `${run.edges_heard}/${run.edges_intended}`;
    $("st-silent").hidden = !(run.edges_intended > 0 && run.edges_heard === 0);
    $("st-unreachable").hidden = run.unreachable.length === 0;
    $("st-unreachable-list").textContent = run.unreachable.join(", ");
    drawClock(run.clock);
    drawGraph(topo, loss);
    drawEdgeTable(loss);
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
