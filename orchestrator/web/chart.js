// A small canvas chart of the critic value V_t over time, with subtask changes and Brain calls marked.
// No library: the page must work without a front-end build step.
"use strict";

class CriticChart {
  constructor(canvas, tauSucc) {
    this.canvas = canvas;
    this.tauSucc = tauSucc;
    this.clear();
  }

  clear() {
    this.values = [];    // {t, v}: seconds since the task started, V_t in [-1, 0]
    this.subtasks = [];  // {t, label}
    this.brain = [];     // {t, reason}
    this.draw();
  }

  addValue(t, v) {
    const last = this.values[this.values.length - 1];
    if (last && last.t === t) return;
    this.values.push({ t, v });
  }

  addSubtask(t, label) { this.subtasks.push({ t, label }); }
  addBrainCall(t, reason) { this.brain.push({ t, reason }); }

  draw() {
    const c = this.canvas;
    const ratio = window.devicePixelRatio || 1;
    const w = c.clientWidth || c.width, h = c.clientHeight || c.height;
    if (c.width !== Math.round(w * ratio)) { c.width = Math.round(w * ratio); c.height = Math.round(h * ratio); }
    const g = c.getContext("2d");
    g.setTransform(ratio, 0, 0, ratio, 0, 0);
    g.clearRect(0, 0, w, h);
    const css = getComputedStyle(document.documentElement);
    const color = (name) => css.getPropertyValue(name).trim();
    const pad = { l: 44, r: 12, t: 22, b: 26 };
    // 5 % headroom on the right, so the newest marker and its label stay inside the plot.
    const tMax = 1.05 * Math.max(10, ...this.values.map((p) => p.t), ...this.brain.map((p) => p.t),
      ...this.subtasks.map((p) => p.t));
    const x = (t) => pad.l + (t / tMax) * (w - pad.l - pad.r);
    const y = (v) => pad.t + (-v) * (h - pad.t - pad.b);  // v in [-1, 0]; 0 at the top

    g.font = "11px system-ui, sans-serif";
    g.strokeStyle = color("--line"); g.fillStyle = color("--muted"); g.lineWidth = 1;
    for (const v of [0, -0.25, -0.5, -0.75, -1]) {
      g.beginPath(); g.moveTo(pad.l, y(v)); g.lineTo(w - pad.r, y(v)); g.stroke();
      g.fillText(v.toFixed(2), 4, y(v) + 4);
    }
    const step = tMax > 120 ? 30 : tMax > 40 ? 10 : 5;
    for (let t = 0; t <= tMax; t += step) g.fillText(`${t}s`, x(t) - 8, h - 8);

    g.strokeStyle = color("--threshold"); g.setLineDash([5, 4]);
    g.beginPath(); g.moveTo(pad.l, y(this.tauSucc)); g.lineTo(w - pad.r, y(this.tauSucc)); g.stroke();
    g.setLineDash([]);

    g.strokeStyle = color("--subtask"); g.fillStyle = color("--subtask");
    for (const s of this.subtasks) {
      g.beginPath(); g.moveTo(x(s.t), pad.t); g.lineTo(x(s.t), h - pad.b); g.stroke();
      g.save(); g.translate(x(s.t) + 3, pad.t + 2); g.rotate(Math.PI / 2);
      g.fillText(s.label.length > 38 ? s.label.slice(0, 37) + "…" : s.label, 0, 0); g.restore();
    }

    g.strokeStyle = color("--value"); g.lineWidth = 2; g.beginPath();
    this.values.forEach((p, i) => (i ? g.lineTo(x(p.t), y(p.v)) : g.moveTo(x(p.t), y(p.v))));
    g.stroke(); g.lineWidth = 1;

    // What is drawn, for people reading the DOM and for the browser test.
    c.dataset.values = this.values.length;
    c.dataset.subtasks = this.subtasks.length;
    c.dataset.brainCalls = this.brain.length;

    g.fillStyle = color("--brain");
    for (const b of this.brain) {
      const bx = x(b.t);
      g.beginPath(); g.moveTo(bx, pad.t - 2); g.lineTo(bx - 5, pad.t - 11); g.lineTo(bx + 5, pad.t - 11); g.fill();
      const width = g.measureText(b.reason).width;
      g.fillText(b.reason, bx + 6 + width > w - pad.r ? bx - 6 - width : bx + 6, pad.t - 4);
    }
  }
}

window.CriticChart = CriticChart;
