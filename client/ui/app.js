// ciql's dashboard: the live parts of the server-rendered pages. Charts are uPlot (vendored,
// served by `ciql ui`); live updates are Server-Sent Events; nothing is fetched from
// anywhere but the dashboard itself.
"use strict";

const $ = (sel, root = document) => root.querySelector(sel);
const $$ = (sel, root = document) => Array.from(root.querySelectorAll(sel));

function liveStatus(text) {
  const el = $("#live");
  if (el) el.textContent = text;
}

async function post(url, body) {
  const r = await fetch(url, {
    method: "POST",
    credentials: "same-origin",
    headers: body === undefined ? {} : { "Content-Type": "application/json" },
    body: body === undefined ? undefined : JSON.stringify(body),
  });
  const text = await r.text();
  if (!r.ok) throw new Error(text || r.statusText);
  return JSON.parse(text);
}

// The colour of confidence w, as the CLI's figures: red (noise, 0) through yellow to green
// (1); blue above 1 (the actuator stage's weights).
function confidenceColour(w) {
  if (w > 1) return "rgb(40,90,220)";
  w = Math.min(Math.max(w, 0), 1);
  const [r, g] = w < 0.5 ? [220, 40 + 360 * w] : [220 - 400 * (w - 0.5), 220];
  return `rgb(${r | 0},${g | 0},40)`;
}

const PALETTE = ["#1f77b4", "#d62728", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2"];

function chartWidth(el) {
  return Math.max(320, Math.min(el.clientWidth || 560, 560));
}

function lineChart(el, title, labels, data, extra = {}) {
  const series = [{ label: "update" }].concat(
    labels.map((l, i) => ({ label: l, stroke: PALETTE[i % PALETTE.length], width: 1.5, spanGaps: true, points: { show: false } })),
  );
  const opts = Object.assign({ title, width: chartWidth(el), height: 220, scales: { x: { time: false } }, series }, extra);
  return new uPlot(opts, data, el);
}

// A job's row as the server rendered it again: only the cells that changed are replaced,
// so a button is never swapped under the pointer while its row's numbers move.
function updateRow(tr, html) {
  const body = document.createElement("tbody");
  body.innerHTML = html;
  const fresh = body.firstElementChild;
  const [old, now] = [Array.from(tr.children), Array.from(fresh.children)];
  if (old.length !== now.length) {
    tr.replaceWith(fresh);
    return;
  }
  now.forEach((td, i) => {
    if (old[i].innerHTML !== td.innerHTML) old[i].innerHTML = td.innerHTML;
  });
}

// An event stream that is opened again when the browser gives up on it (EventSource
// retries a dropped connection by itself, but not a refused one, e.g. while ciqld is down):
// `url()` says where to resume; `handlers` maps event names to functions.
function follow(url, handlers) {
  let source = null;
  let wait = 1000;
  const open = () => {
    source = new EventSource(url());
    source.addEventListener("open", () => {
      wait = 1000;
      liveStatus("live");
    });
    source.addEventListener("error", () => {
      liveStatus("reconnecting…");
      if (source.readyState === EventSource.CLOSED) {
        setTimeout(open, wait);
        wait = Math.min(wait * 2, 30000);
      }
    });
    source.addEventListener("trouble", (e) => liveStatus(e.data));
    for (const [name, f] of Object.entries(handlers)) {
      source.addEventListener(name, (e) => f(e, source));
    }
  };
  open();
}

// ----- buttons that change a job (jobs page and job page) -----

document.addEventListener("click", async (ev) => {
  const b = ev.target.closest("button.act");
  if (!b) return;
  b.disabled = true;
  try {
    const row = await post(`/jobs/${b.dataset.job}/${b.dataset.action}`);
    const tr = document.getElementById(`job-${row.id}`);
    if (tr) updateRow(tr, row.html);
  } catch (e) {
    alert(e.message);
  } finally {
    b.disabled = false;
  }
});

// ----- the jobs table -----

function jobsPage() {
  const table = $("#jobs");
  if (!table) return;
  const params = new URLSearchParams({ limit: table.dataset.limit });
  if (table.dataset.state) params.set("state", table.dataset.state);
  follow(() => `/jobs/events?${params}`, {
    rows: (e) => {
      liveStatus("live");
      const body = $("tbody", table);
      const update = JSON.parse(e.data);
      for (const row of update.changed) {
        const tr = document.getElementById(`job-${row.id}`);
        if (tr) {
          updateRow(tr, row.html);
        } else {
          body.insertAdjacentHTML("afterbegin", row.html);
        }
      }
      // Jobs no longer listed (another state now, or older than the newest `limit`).
      const listed = new Set(update.ids.map(String));
      for (const tr of $$("tr[data-job]", body)) {
        if (!listed.has(tr.dataset.job)) tr.remove();
      }
    },
  });
}

// ----- a job's learning curves -----

const LOSS_CHARTS = [
  ["Losses", ["critic_loss", "actor_loss"]],
  ["The critic's terms", ["expert_term", "value_term", "chi2_term", "noise_term", "bc_term", "penalty_term", "policy_chi2_term"]],
  ["Mean Q", ["q_expert", "q_agent"]],
  ["Implied reward r = Q - γV(s')", ["reward_expert", "reward_agent"]],
  ["The policy's mean log std", ["log_std"]],
  ["Gradient norms", ["critic_grad_norm", "actor_grad_norm"]],
];

class JobCurves {
  constructor(el) {
    this.el = el;
    this.progress = new Map(); // step -> losses
    this.screens = new Map(); // step -> evaluation
    this.tests = new Map(); // step -> evaluation
    this.charts = [];
  }

  add(e) {
    const b = e.body;
    if (e.type === "progress" && b.losses) this.progress.set(b.step, b.losses);
    else if ((e.type === "screened" || e.type === "evaluated") && b.evaluation) this.screens.set(b.step, b.evaluation);
    else if (e.type === "tested" && b.evaluation) this.tests.set(b.step, b.evaluation);
    else return false;
    return true;
  }

  lossData(names) {
    const steps = Array.from(this.progress.keys()).sort((a, b) => a - b);
    return [steps].concat(names.map((n) => steps.map((s) => this.progress.get(s)[n])));
  }

  successData() {
    const steps = Array.from(new Set([...this.screens.keys(), ...this.tests.keys()])).sort((a, b) => a - b);
    const pick = (m, f) => steps.map((s) => (m.has(s) ? 100 * f(m.get(s)) : null));
    return [
      steps,
      pick(this.screens, (e) => e.lift_success_rate),
      pick(this.screens, (e) => e.grasp_success_rate),
      pick(this.tests, (e) => e.grasp_success_rate),
      pick(this.tests, (e) => e.grasp_ci95[0]),
      pick(this.tests, (e) => e.grasp_ci95[1]),
    ];
  }

  // Charts of the terms that are used (a lever's term that stays 0 is left out).
  usedNames(names) {
    const used = names.filter((n) => Array.from(this.progress.values()).some((l) => l[n] !== 0));
    return used.length ? used : names.slice(0, 1);
  }

  draw() {
    this.el.dataset.points = String(this.progress.size);
    this.el.dataset.screenings = String(this.screens.size);
    if (this.charts.length === 0) {
      for (const [title, names] of LOSS_CHARTS) {
        const box = document.createElement("div");
        box.className = "chart-box";
        this.el.appendChild(box);
        const used = this.usedNames(names);
        this.charts.push({ title, box, all: names, names: used, plot: lineChart(box, title, used, this.lossData(used)) });
      }
      const box = document.createElement("div");
      box.className = "chart-box";
      this.el.appendChild(box);
      const dots = (colour, size) => ({ stroke: colour, paths: () => null, points: { show: true, size, fill: colour } });
      this.success = new uPlot(
        {
          title: "Success (%)",
          width: chartWidth(box),
          height: 220,
          scales: { x: { time: false }, y: { range: [0, 100] } },
          series: [
            { label: "update" },
            { label: "screening lift", stroke: PALETTE[0], spanGaps: true, points: { show: false } },
            { label: "screening grasp", stroke: PALETTE[2], spanGaps: true, points: { show: false }, dash: [4, 4] },
            Object.assign({ label: "re-test grasp" }, dots(PALETTE[1], 8)),
            Object.assign({ label: "95% low" }, dots("#e8a0a0", 4)),
            Object.assign({ label: "95% high" }, dots("#e8a0a0", 4)),
          ],
        },
        this.successData(),
        box,
      );
      return;
    }
    for (const c of this.charts) {
      // A lever's term that was 0 (or no progress yet) may be in use now: redraw with it.
      const used = this.usedNames(c.all);
      if (used.join() !== c.names.join()) {
        c.plot.destroy();
        c.names = used;
        c.plot = lineChart(c.box, c.title, used, this.lossData(used));
      } else {
        c.plot.setData(this.lossData(c.names));
      }
    }
    this.success.setData(this.successData());
  }
}

async function jobPage() {
  const el = $("#charts[data-job]");
  if (!el) return;
  const id = el.dataset.job;
  const curves = new JobCurves(el);
  const r = await fetch(`/jobs/${id}/curves.json`, { credentials: "same-origin" });
  if (!r.ok) {
    el.textContent = await r.text();
    return;
  }
  const data = await r.json();
  for (const e of data.events) curves.add(e);
  curves.draw();
  if (["succeeded", "failed", "cancelled"].includes(data.job.state)) {
    liveStatus("ended");
    return;
  }
  const events = $("#events tbody");
  let seen = data.last_seq;
  follow(() => `/jobs/${id}/events?after=${seen}`, {
    job: (m) => {
    const e = JSON.parse(m.data);
    seen = Math.max(seen, e.seq);
    if (curves.add(e)) curves.draw();
    if (events) {
      const tr = document.createElement("tr");
      for (const text of [e.seq, e.at, e.type, JSON.stringify(e.body).slice(0, 160)]) {
        const td = document.createElement("td");
        td.textContent = text;
        tr.appendChild(td);
      }
      events.insertBefore(tr, events.firstChild);
    }
    },
    summary: (m) => {
      $("#job-summary").innerHTML = m.data;
    },
    end: (_, source) => {
      liveStatus("ended");
      source.close();
    },
  });
}

// ----- rollout videos -----

function rollouts() {
  const button = $("#render");
  if (!button) return;
  const video = $("#rollout");
  const status = $("#render-status");
  video.addEventListener("loadedmetadata", () => {
    status.textContent = `${video.duration.toFixed(1)} s`;
    button.disabled = false;
  });
  video.addEventListener("error", async () => {
    // The element says only that it cannot play; the answer says why.
    const r = await fetch(video.src, { credentials: "same-origin" }).catch(() => null);
    status.textContent = r && !r.ok ? await r.text() : "the video does not play";
    button.disabled = false;
  });
  button.addEventListener("click", () => {
    const params = new URLSearchParams({ checkpoint: $("#rollout-checkpoint").value, seed: $("#rollout-seed").value || "0", horizon: $("#rollout-horizon").value || "200" });
    status.textContent = "rendering…";
    button.disabled = true;
    video.src = `/policies/${button.dataset.policy}/rollout.mp4?${params}`;
    video.play().catch(() => {});
  });
}

// ----- datasets -----

function histograms() {
  for (const el of $$(".histogram[data-hist]")) {
    const h = JSON.parse(el.dataset.hist);
    if (!h || !h.counts || h.counts.length === 0) {
      el.textContent = "no values";
      continue;
    }
    const mids = h.counts.map((_, i) => (h.edges[i] + h.edges[i + 1]) / 2);
    new uPlot(
      {
        width: chartWidth(el),
        height: 200,
        scales: { x: { time: false, range: [h.edges[0], h.edges[h.edges.length - 1]] } },
        series: [
          { label: "value" },
          { label: el.dataset.title, stroke: PALETTE[0], fill: "rgba(31,119,180,0.35)", paths: uPlot.paths.bars({ size: [0.9, 100] }), points: { show: false } },
        ],
      },
      [mids, h.counts],
      el,
    );
  }
}

function drawTimeline(canvas, weights) {
  const ctx = canvas.getContext("2d");
  const { width: w, height: h } = canvas;
  ctx.clearRect(0, 0, w, h);
  const top = 1.5;
  const n = Math.max(weights.length, 1);
  for (let t = 0; t < weights.length; t++) {
    ctx.fillStyle = confidenceColour(weights[t]);
    const x = (t / n) * (w - 30) + 30;
    const bh = (Math.min(weights[t], top) / top) * (h - 20);
    ctx.fillRect(x, h - 15 - bh, Math.max((w - 30) / n, 1), bh);
  }
  ctx.fillStyle = "#444";
  ctx.font = "11px sans-serif";
  ctx.fillText("w 1.5", 0, 10);
  ctx.fillText("0", 20, h - 15);
  ctx.fillText(`t = 0 … ${weights.length}`, 30, h - 2);
}

function drawPath(canvas, eef, weights, axes) {
  const ctx = canvas.getContext("2d");
  const { width: w, height: h } = canvas;
  const pts = [];
  for (let i = 0; i + 2 < eef.length; i += 3) pts.push([eef[i + axes[0]], eef[i + axes[1]]]);
  if (pts.length < 2) return;
  const xs = pts.map((p) => p[0]);
  const ys = pts.map((p) => p[1]);
  const [x0, x1, y0, y1] = [Math.min(...xs), Math.max(...xs), Math.min(...ys), Math.max(...ys)];
  const span = Math.max(x1 - x0, y1 - y0, 1e-6);
  const sx = (x) => 10 + ((x - x0) / span) * (w - 20);
  const sy = (y) => h - 10 - ((y - y0) / span) * (h - 20);
  ctx.lineWidth = 2;
  for (let i = 1; i < pts.length; i++) {
    ctx.strokeStyle = confidenceColour(weights[i - 1] ?? 0);
    ctx.beginPath();
    ctx.moveTo(sx(pts[i - 1][0]), sy(pts[i - 1][1]));
    ctx.lineTo(sx(pts[i][0]), sy(pts[i][1]));
    ctx.stroke();
  }
  ctx.fillStyle = "#444";
  ctx.font = "11px sans-serif";
  ctx.fillText(axes[1] === 1 ? "x-y, from above" : "x-z, from the side", 10, 12);
}

async function datasetPage() {
  histograms();
  const box = $("#trajectories[data-dataset]");
  if (!box) return;
  const r = await fetch(`/datasets/${box.dataset.dataset}/confidence.json?page=${box.dataset.page}`, { credentials: "same-origin" });
  if (!r.ok) {
    box.insertAdjacentText("afterbegin", await r.text());
    return;
  }
  const data = await r.json();
  for (const t of data.trajectories) {
    const el = $(`.trajectory[data-index="${t.index}"]`, box);
    if (!el) continue;
    const timeline = document.createElement("canvas");
    timeline.width = 480;
    timeline.height = 120;
    $(".timeline", el).appendChild(timeline);
    drawTimeline(timeline, t.weights);
    const [top, side] = $$("canvas.path", el);
    drawPath(top, t.eef, t.weights, [0, 1]);
    drawPath(side, t.eef, t.weights, [0, 2]);
  }
  for (const b of $$(".replay-button", box)) {
    b.addEventListener("click", () => {
      const video = $("video", b.parentElement);
      b.textContent = "rendering…";
      video.addEventListener("loadedmetadata", () => (b.textContent = "Replay"), { once: true });
      video.src = `/datasets/${b.dataset.dataset}/trajectories/${b.dataset.index}/replay.mp4`;
      video.play().catch(() => {});
    });
  }
}

// ----- sweeps -----

async function sweepPage() {
  const el = $("#sweep-curves[data-sweep]");
  if (!el) return;
  const r = await fetch(`/sweeps/${el.dataset.sweep}/curves.json`, { credentials: "same-origin" });
  if (!r.ok) {
    el.textContent = await r.text();
    return;
  }
  for (const c of (await r.json()).cells) {
    const box = document.createElement("div");
    box.className = "chart-box small";
    el.appendChild(box);
    const steps = Array.from(new Set([...c.screen.map((p) => p[0]), ...c.tests.map((p) => p[0])])).sort((a, b) => a - b);
    const at = (rows, k) => {
      const m = new Map(rows.map((p) => [p[0], 100 * p[k]]));
      return steps.map((s) => (m.has(s) ? m.get(s) : null));
    };
    const dots = (colour, size) => ({ stroke: colour, paths: () => null, points: { show: true, size, fill: colour } });
    new uPlot(
      {
        title: `job ${c.job_id}: ${c.label}`,
        width: 380,
        height: 200,
        scales: { x: { time: false }, y: { range: [0, 100] } },
        series: [
          { label: "update" },
          { label: "screening lift", stroke: PALETTE[0], spanGaps: true, points: { show: false } },
          Object.assign({ label: "re-test grasp" }, dots(PALETTE[1], 7)),
          Object.assign({ label: "low" }, dots("#e8a0a0", 4)),
          Object.assign({ label: "high" }, dots("#e8a0a0", 4)),
        ],
      },
      [steps, at(c.screen, 1), at(c.tests, 1), at(c.tests, 2), at(c.tests, 3)],
      box,
    );
  }
}

// ----- a policy's act box -----

function actBox() {
  const form = $("#act[data-policy]");
  if (!form) return;
  form.addEventListener("submit", async (ev) => {
    ev.preventDefault();
    const out = $("#act-result");
    const f = new FormData(form);
    try {
      const r = await post(`/policies/${form.dataset.policy}/act`, {
        observation: f.get("observation"),
        checkpoint: f.get("checkpoint"),
        sample: f.get("sample") === "on",
      });
      out.textContent = "action: [" + r.actions.map((a) => a.toFixed(4)).join(", ") + "]";
    } catch (e) {
      out.textContent = e.message;
    }
  });
}

jobsPage();
jobPage();
rollouts();
datasetPage();
sweepPage();
actBox();
