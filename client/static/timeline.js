// The preview's timeline of the stream: packets received, lost and recovered by FEC over
// time (cumulative, as the client counts them), and a mark at each refinement.
//
// window.sgiTimeline.draw(canvas, timeline) draws the JSON of GET /timeline
// ({seconds, end, complete, samples: {seconds, received, lost, recovered},
// refinements: [{frame, seconds, layers, final}]}) and returns what it drew:
// {samples, refinements, received, lost, recovered, seconds, complete, marks}
// (marks: the x of each refinement's line, in CSS pixels).  legend(drawn) is the
// caption's HTML.  Received packets are the upper panel; lost and recovered, far
// fewer, have the lower panel and its own scale, so one lost packet is visible.
(function () {
  "use strict";
  const COLORS = {
    received: "#4caf50",
    lost: "#e53935",
    recovered: "#42a5f5",
    refinement: "#ffd54f",
    axis: "#8a8a8a",
    grid: "#3a3a3a",
    text: "#dddddd",
    background: "#2a2a2a",
  };
  const MARGIN = { left: 64, right: 18, top: 24, bottom: 26, gap: 16 };

  // A round step for about `count` ticks over [0, span].
  function tickStep(span, count) {
    const raw = span / Math.max(count, 1);
    const power = Math.pow(10, Math.floor(Math.log10(raw)));
    for (const k of [1, 2, 5, 10]) {
      if (k * power >= raw) return k * power;
    }
    return 10 * power;
  }

  // Cumulative counts as a step curve from t = 0 to `end`, in panel pixels.
  function stepPath(ctx, times, values, x, y, end) {
    ctx.beginPath();
    ctx.moveTo(x(0), y(0));
    let previous = 0;
    for (let i = 0; i < times.length; i++) {
      ctx.lineTo(x(times[i]), y(previous));
      ctx.lineTo(x(times[i]), y(values[i]));
      previous = values[i];
    }
    ctx.lineTo(x(end), y(previous));
  }

  function curve(ctx, times, values, x, y, end, color, fill, baseline) {
    if (fill) {
      stepPath(ctx, times, values, x, y, end);
      ctx.lineTo(x(end), baseline);
      ctx.lineTo(x(0), baseline);
      ctx.closePath();
      ctx.globalAlpha = 0.25;
      ctx.fillStyle = color;
      ctx.fill();
      ctx.globalAlpha = 1;
    }
    stepPath(ctx, times, values, x, y, end);
    ctx.strokeStyle = color;
    ctx.lineWidth = 2;
    ctx.stroke();
  }

  function draw(canvas, timeline) {
    const width = canvas.clientWidth || canvas.width;
    const height = canvas.clientHeight || canvas.height;
    const ratio = window.devicePixelRatio || 1;
    if (canvas.width !== Math.round(width * ratio)) {
      canvas.width = Math.round(width * ratio);
      canvas.height = Math.round(height * ratio);
    }
    const ctx = canvas.getContext("2d");
    ctx.setTransform(ratio, 0, 0, ratio, 0, 0);
    ctx.fillStyle = COLORS.background;
    ctx.fillRect(0, 0, width, height);
    ctx.font = "12px sans-serif";

    const samples = timeline.samples;
    const times = samples.seconds;
    const last = times.length - 1;
    const received = last < 0 ? 0 : samples.received[last];
    const lost = last < 0 ? 0 : samples.lost[last];
    const recovered = last < 0 ? 0 : samples.recovered[last];
    const refinements = timeline.refinements;
    let end = timeline.end === null ? timeline.seconds : timeline.end;
    for (const r of refinements) end = Math.max(end, r.seconds);
    if (last >= 0) end = Math.max(end, times[last]);
    const span = Math.max(end * 1.04, 1);

    const left = MARGIN.left;
    const right = width - MARGIN.right;
    const plotHeight = height - MARGIN.top - MARGIN.bottom - MARGIN.gap;
    const upper = { top: MARGIN.top, bottom: MARGIN.top + plotHeight * 0.6 };
    const lower = { top: upper.bottom + MARGIN.gap, bottom: height - MARGIN.bottom };
    const x = (t) => left + ((right - left) * t) / span;
    const scale = (panel, max) => (v) => panel.bottom - ((panel.bottom - panel.top) * v) / max;
    const receivedMax = Math.max(received, 1);
    const lossMax = Math.max(lost, 1);
    const yUpper = scale(upper, receivedMax);
    const yLower = scale(lower, lossMax);

    // Time axis: a grid line and a label per round step.
    const step = tickStep(span, 8);
    ctx.textAlign = "center";
    ctx.textBaseline = "top";
    for (let t = 0; t <= span + 1e-9; t += step) {
      ctx.strokeStyle = COLORS.grid;
      ctx.lineWidth = 1;
      ctx.beginPath();
      ctx.moveTo(x(t), upper.top);
      ctx.lineTo(x(t), lower.bottom);
      ctx.stroke();
      ctx.fillStyle = COLORS.axis;
      const label = (step < 1 ? t.toFixed(1) : t.toFixed(0)) + " s";
      ctx.fillText(label, x(t), lower.bottom + 6);
    }
    // Each panel: its frame, its name and its scale.
    ctx.textAlign = "right";
    ctx.textBaseline = "middle";
    for (const [panel, max, name] of [
      [upper, receivedMax, "received"],
      [lower, lossMax, "lost"],
    ]) {
      ctx.strokeStyle = COLORS.axis;
      ctx.lineWidth = 1;
      ctx.strokeRect(left, panel.top, right - left, panel.bottom - panel.top);
      ctx.fillStyle = COLORS.axis;
      ctx.fillText(String(max), left - 6, panel.top);
      ctx.fillText("0", left - 6, panel.bottom);
      ctx.fillText(name, left - 6, (panel.top + panel.bottom) / 2);
    }
    curve(ctx, times, samples.received, x, yUpper, end, COLORS.received, true, upper.bottom);
    curve(ctx, times, samples.lost, x, yLower, end, COLORS.lost, true, lower.bottom);
    curve(ctx, times, samples.recovered, x, yLower, end, COLORS.recovered, false, lower.bottom);

    // A dashed line and a label at each refinement.
    const marks = [];
    ctx.textAlign = "left";
    ctx.textBaseline = "bottom";
    refinements.forEach((r, i) => {
      const at = x(r.seconds);
      marks.push(at);
      ctx.strokeStyle = COLORS.refinement;
      ctx.lineWidth = 2;
      ctx.setLineDash([5, 4]);
      ctx.beginPath();
      ctx.moveTo(at, upper.top - 4);
      ctx.lineTo(at, lower.bottom);
      ctx.stroke();
      ctx.setLineDash([]);
      ctx.fillStyle = COLORS.refinement;
      // The layers too where the next mark leaves room for them.
      const next = i + 1 < refinements.length ? x(refinements[i + 1].seconds) : width;
      const long = r.layers === null ? null : r.frame + ": " + r.layers +
        (r.layers === 1 ? " layer" : " layers");
      const fits = long !== null && at + 3 + ctx.measureText(long).width < next - 4;
      ctx.fillText(fits ? long : String(r.frame), at + 3, upper.top - 4);
    });
    return {
      samples: times.length,
      refinements: refinements.length,
      received,
      lost,
      recovered,
      seconds: end,
      complete: Boolean(timeline.complete),
      marks,
    };
  }

  function key(color) {
    return '<span class="key" style="background:' + color + '"></span>';
  }

  function legend(drawn) {
    const when = drawn.complete ? "in " : "so far, ";
    return (
      "packets " + when + drawn.seconds.toFixed(2) + " s:" +
      key(COLORS.received) + drawn.received + " received" +
      key(COLORS.lost) + drawn.lost + " lost" +
      key(COLORS.recovered) + drawn.recovered + " of them recovered by FEC" +
      key(COLORS.refinement) + drawn.refinements +
      (drawn.refinements === 1 ? " refinement" : " refinements")
    );
  }

  window.sgiTimeline = { draw, legend, COLORS };
})();
