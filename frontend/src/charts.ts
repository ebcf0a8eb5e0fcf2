/**
 * The live uPlot charts: F_sr vs F_s, force error, F_m with its saturation limits,
 * tau_req / tau_e / tau_h, and phi.
 *
 * Rendering stays cheap: samples live in one typed-array ring (ring.ts); on each animation
 * frame that has new data, the window [t_last - W, t_last] is copied once, decimated to about
 * two points per pixel column, into reused Float64Arrays that every chart shares.
 */
import uPlot from "uplot";
import { type Column, type ForceLimits, forceLimits } from "./columns";
import type { ColumnRing } from "./ring";

interface SeriesSpec {
  col: Column;
  label: string;
  color: string;
  dash?: number[];
  width?: number;
  scale?: number; // display factor (rad -> deg)
}

interface ChartSpec {
  id: string;
  title: string;
  unit: string;
  series: SeriesSpec[];
}

const DEG = 180 / Math.PI;

export const CHARTS: ChartSpec[] = [
  {
    id: "force",
    title: "Spring force F_s and its reference F_sr",
    unit: "N",
    series: [
      { col: "F_sr", label: "F_sr (reference)", color: "#1f2937", dash: [6, 4], width: 1.5 },
      { col: "F_s", label: "F_s (spring)", color: "#2563eb", width: 1.5 },
    ],
  },
  {
    id: "error",
    title: "Force error F_sr − F_s",
    unit: "N",
    series: [{ col: "error", label: "error", color: "#dc2626", width: 1.25 }],
  },
  {
    id: "motor",
    title: "Motor force F_m and saturation limits",
    unit: "N",
    series: [{ col: "F_m", label: "F_m (motor)", color: "#7c3aed", width: 1.25 }],
  },
  {
    id: "torque",
    title: "Joint torques",
    unit: "N·m",
    series: [
      { col: "tau_req", label: "τ_req (needed)", color: "#6b7280", dash: [6, 4], width: 1.5 },
      { col: "tau_e", label: "τ_e (exoskeleton)", color: "#059669", width: 1.25 },
      { col: "tau_h", label: "τ_h (user)", color: "#ea580c", width: 1.5 },
    ],
  },
  {
    id: "angle",
    title: "Joint angle φ",
    unit: "deg",
    series: [{ col: "phi", label: "φ", color: "#0e7490", width: 1.5, scale: DEG }],
  },
];

const MAX_POINTS = 4096;

/** Stride that keeps at most ~2 points per pixel column (and at most MAX_POINTS). */
export function strideFor(n: number, widthPx: number): number {
  const budget = Math.max(200, Math.min(MAX_POINTS, Math.round(2 * widthPx)));
  return Math.max(1, Math.ceil(n / budget));
}

function fmt(v: number | null | undefined, digits = 1): string {
  return v === null || v === undefined || !Number.isFinite(v) ? "–" : v.toFixed(digits);
}

export class LiveCharts {
  private readonly plots: { spec: ChartSpec; plot: uPlot; el: HTMLElement }[] = [];
  private readonly xs = new Float64Array(MAX_POINTS);
  private readonly ys = new Map<Column, Float64Array>();
  private readonly scaled = new Map<Column, Float64Array>();
  private dirty = false;
  private raf = 0;
  private lastDraw = 0;
  windowSeconds = 10;
  /**
   * Saturation limits drawn on the F_m chart [N]: the session state's F_m_min / F_m_max once one
   * arrived (setLimits), the documented fallback before. Read at every draw.
   */
  private limits: ForceLimits = forceLimits(null);
  /** Points drawn in the last frame (exposed for tests as data-points on each chart). */
  points = 0;
  frames = 0;
  onFrame: ((start: number, end: number) => void) | null = null;

  constructor(
    private readonly root: HTMLElement,
    private readonly ring: ColumnRing<Column>,
  ) {
    for (const spec of CHARTS) for (const s of spec.series) this.ys.set(s.col, new Float64Array(MAX_POINTS));
    for (const spec of CHARTS) this.plots.push(this.make(spec));
    const ro = new ResizeObserver(() => this.resize());
    ro.observe(root);
  }

  private make(spec: ChartSpec): { spec: ChartSpec; plot: uPlot; el: HTMLElement } {
    const card = document.createElement("figure");
    card.className = "chart";
    card.id = `chart-${spec.id}`;
    card.dataset.points = "0";
    const cap = document.createElement("figcaption");
    const title = document.createElement("span");
    title.className = "chart-title";
    title.textContent = `${spec.title} [${spec.unit}]`;
    cap.appendChild(title);
    card.appendChild(cap);
    const last = spec === CHARTS[CHARTS.length - 1];
    const holder = document.createElement("div");
    holder.className = "chart-plot";
    holder.setAttribute("role", "img");
    holder.setAttribute("aria-label", `${spec.title}, live chart over the time window`);
    card.appendChild(holder);
    this.root.appendChild(card);
    const isMotor = spec.id === "motor";
    const opts: uPlot.Options = {
      width: Math.max(200, holder.clientWidth || 600),
      height: last ? 150 : 130,
      pxAlign: false,
      cursor: { sync: { key: "exo-live" }, drag: { x: false, y: false } },
      legend: { live: true, mount: (_u, el) => cap.appendChild(el) },
      scales: {
        x: { time: false },
        y: isMotor
          ? {
              range: (_u, lo, hi) => {
                const a = Math.min(lo, this.limits.min);
                const b = Math.max(hi, this.limits.max);
                const pad = 0.06 * (b - a || 1);
                return [a - pad, b + pad];
              },
            }
          : {
              range: (_u, lo, hi) => {
                const span = hi - lo;
                const pad = span > 0 ? 0.08 * span : Math.max(1, Math.abs(hi) * 0.1);
                return [lo - pad, hi + pad];
              },
            },
      },
      axes: [
        last
          ? { label: "simulation time t [s]", labelSize: 16, size: 40, grid: { stroke: "#e5e7eb" }, ticks: { stroke: "#d1d5db" } }
          : { size: 24, grid: { stroke: "#e5e7eb" }, ticks: { stroke: "#d1d5db" } },
        { size: 56, grid: { stroke: "#e5e7eb" }, ticks: { stroke: "#d1d5db" } },
      ],
      series: [
        { label: "t [s]", value: (_u, v) => fmt(v, 2) },
        ...spec.series.map((s) => ({
          label: s.label,
          stroke: s.color,
          width: s.width ?? 1.25,
          dash: s.dash,
          points: { show: false },
          value: (_u: uPlot, v: number | null) => fmt(v, spec.unit === "N" ? 1 : 2),
        })),
      ],
      hooks: isMotor
        ? {
            draw: [
              (u: uPlot) => {
                const limits = this.limits;
                const ctx = u.ctx;
                ctx.save();
                ctx.strokeStyle = "#b91c1c";
                ctx.lineWidth = 1.5 * devicePixelRatio;
                ctx.setLineDash([8 * devicePixelRatio, 5 * devicePixelRatio]);
                ctx.font = `${11 * devicePixelRatio}px system-ui, sans-serif`;
                ctx.fillStyle = "#b91c1c";
                ctx.textAlign = "left";
                ctx.textBaseline = "alphabetic";
                for (const [v, name] of [
                  [limits.max, "F_m,max"],
                  [limits.min, "F_m,min"],
                ] as const) {
                  const y = u.valToPos(v, "y", true);
                  ctx.beginPath();
                  ctx.moveTo(u.bbox.left, y);
                  ctx.lineTo(u.bbox.left + u.bbox.width, y);
                  ctx.stroke();
                  ctx.fillText(`${name} = ${v} N`, u.bbox.left + 6 * devicePixelRatio, y + (v > 0 ? 13 : -5) * devicePixelRatio);
                }
                ctx.restore();
                // What was drawn, for tests and tools: the limit lines' values [N] and their source.
                if (card.dataset.fmMin !== String(limits.min)) card.dataset.fmMin = String(limits.min);
                if (card.dataset.fmMax !== String(limits.max)) card.dataset.fmMax = String(limits.max);
                if (card.dataset.limits !== limits.source) card.dataset.limits = limits.source;
              },
            ],
          }
        : {},
    };
    const empty: uPlot.AlignedData = [new Float64Array(0), ...spec.series.map(() => new Float64Array(0))];
    const plot = new uPlot(opts, empty, holder);
    return { spec, plot, el: card };
  }

  /** Draw the F_m chart's saturation lines at `limits` [N] (a session state's; see forceLimits). */
  setLimits(limits: ForceLimits): void {
    const cur = this.limits;
    if (limits.min === cur.min && limits.max === cur.max && limits.source === cur.source) return;
    this.limits = { ...limits };
    this.markDirty();
  }

  private resize(): void {
    for (const { plot, el } of this.plots) {
      const holder = el.querySelector(".chart-plot") as HTMLElement;
      const w = Math.max(200, Math.floor(holder.clientWidth));
      const h = plot.height;
      if (plot.width !== w || plot.height !== h) plot.setSize({ width: w, height: h });
    }
    this.markDirty();
  }

  markDirty(): void {
    this.dirty = true;
    if (this.raf === 0) this.raf = requestAnimationFrame((ts) => this.frame(ts));
  }

  private frame(ts: number): void {
    this.raf = 0;
    if (!this.dirty) return;
    // At most ~30 redraws a second: plenty for a scope view, half the work of 60.
    if (ts - this.lastDraw < 30) {
      this.raf = requestAnimationFrame((t2) => this.frame(t2));
      return;
    }
    this.lastDraw = ts;
    this.dirty = false;
    this.draw();
  }

  /** Duration of the last redraw and its running mean [ms] (shown on the page). */
  drawMs = 0;
  drawMsMean = 0;

  /** Copy the current window out of the ring and hand it to every chart. */
  draw(): void {
    const t0 = performance.now();
    this.drawCharts();
    this.drawMs = performance.now() - t0;
    this.drawMsMean = this.frames <= 1 ? this.drawMs : 0.95 * this.drawMsMean + 0.05 * this.drawMs;
  }

  private drawCharts(): void {
    const ring = this.ring;
    const n = ring.length;
    let start = 0;
    let x0 = 0;
    let x1 = this.windowSeconds;
    if (n > 0) {
      const tFirst = ring.at("t", 0);
      const tLast = ring.last("t");
      if (tLast - tFirst >= this.windowSeconds) {
        x0 = tLast - this.windowSeconds;
        x1 = tLast;
      } else {
        x0 = tFirst;
        x1 = tFirst + this.windowSeconds;
      }
      start = ring.lowerBound("t", x0);
    }
    const end = n;
    const width = this.plots[0]?.plot.bbox.width ? this.plots[0].plot.bbox.width / devicePixelRatio : 600;
    const stride = strideFor(end - start, width);
    const m = ring.copyStrided("t", start, end, stride, this.xs);
    for (const [col, buf] of this.ys) ring.copyStrided(col, start, end, stride, buf);
    this.points = m;
    this.frames++;
    const x = this.xs.subarray(0, m);
    for (const { spec, plot, el } of this.plots) {
      const data: uPlot.AlignedData = [
        x,
        ...spec.series.map((s) => {
          const buf = (this.ys.get(s.col) as Float64Array).subarray(0, m);
          if (s.scale === undefined) return buf;
          let out = this.scaled.get(s.col);
          if (!out) this.scaled.set(s.col, (out = new Float64Array(MAX_POINTS)));
          for (let i = 0; i < m; i++) out[i] = (buf[i] as number) * s.scale;
          return out.subarray(0, m);
        }),
      ];
      plot.batch(() => {
        plot.setData(data);
        plot.setScale("x", { min: x0, max: x1 });
        // Not hovering: the legend shows the newest values.
        if (m > 0 && (plot.cursor.left ?? -1) < 0) plot.setLegend({ idx: m - 1 });
      });
      el.dataset.points = String(m);
    }
    this.onFrame?.(start, end);
  }
}
