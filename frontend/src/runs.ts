/**
 * Recorded runs: the list (GET /api/runs) and an overlay of two of them (A and B), drawn from
 * their CSV exports (GET /api/runs/{id}/export.csv), like the paper's Figs. 6-8.
 */
import uPlot from "uplot";
import { api } from "./api";
import { COLUMNS, type Column } from "./columns";
import type { RunSummary } from "./generated/wire";

/** One recorded run as listed by GET /api/runs (generated from the schema's RunSummary). */
export type { RunSummary };

export type RunData = Record<Column, Float64Array>;

/** Parse a `simulate`-style CSV (header of column names, one sample per line). */
export function parseCsv(text: string): RunData {
  const lines = text.split(/\r?\n/).filter((l) => l.length > 0 && !l.startsWith("#"));
  const header = (lines.shift() ?? "").split(",").map((h) => h.trim());
  const index = new Map(header.map((h, i) => [h, i]));
  for (const c of COLUMNS) if (!index.has(c)) throw new Error(`CSV has no column ${c}`);
  const n = lines.length;
  const out = {} as RunData;
  for (const c of COLUMNS) out[c] = new Float64Array(n);
  let kept = 0;
  for (let r = 0; r < n; r++) {
    const cells = (lines[r] as string).split(",");
    let ok = true;
    for (const c of COLUMNS) {
      const v = Number(cells[index.get(c) as number]);
      if (!Number.isFinite(v)) ok = false;
      out[c][kept] = v;
    }
    if (ok) kept++;
  }
  if (kept < n) for (const c of COLUMNS) out[c] = out[c].slice(0, kept);
  return out;
}

/** Every `stride`-th value of a (keeps arrays drawable for long runs). */
function decimate(a: Float64Array, stride: number): Float64Array {
  if (stride <= 1) return a;
  const out = new Float64Array(Math.ceil(a.length / stride));
  for (let i = 0, j = 0; i < a.length; i += stride, j++) out[j] = a[i] as number;
  return out;
}

const num = (v: unknown, digits: number): string =>
  typeof v === "number" && Number.isFinite(v) ? v.toFixed(digits) : "–";

interface Quantity {
  label: string;
  unit: string;
  cols: { col: Column; run: "A" | "B"; name: string; color: string; dash?: number[] }[];
  scale?: number;
}

const QUANTITIES: Record<string, Quantity> = {
  force: {
    label: "Spring force",
    unit: "N",
    cols: [
      { col: "F_sr", run: "A", name: "F_sr (reference, A)", color: "#111827", dash: [6, 4] },
      { col: "F_s", run: "A", name: "F_s A", color: "#2563eb" },
      { col: "F_s", run: "B", name: "F_s B", color: "#dc2626" },
    ],
  },
  error: {
    label: "Force error",
    unit: "N",
    cols: [
      { col: "error", run: "A", name: "error A", color: "#2563eb" },
      { col: "error", run: "B", name: "error B", color: "#dc2626" },
    ],
  },
  F_m: {
    label: "Motor force",
    unit: "N",
    cols: [
      { col: "F_m", run: "A", name: "F_m A", color: "#2563eb" },
      { col: "F_m", run: "B", name: "F_m B", color: "#dc2626" },
    ],
  },
  tau_h: {
    label: "User torque",
    unit: "N·m",
    cols: [
      { col: "tau_req", run: "A", name: "τ_req A", color: "#6b7280", dash: [6, 4] },
      { col: "tau_h", run: "A", name: "τ_h A", color: "#2563eb" },
      { col: "tau_h", run: "B", name: "τ_h B", color: "#dc2626" },
    ],
  },
  phi: {
    label: "Joint angle",
    unit: "deg",
    scale: 180 / Math.PI,
    cols: [
      { col: "phi", run: "A", name: "φ A", color: "#2563eb" },
      { col: "phi", run: "B", name: "φ B", color: "#dc2626", dash: [4, 3] },
    ],
  },
};

export class RunsPanel {
  private runs: RunSummary[] = [];
  private a: number | null = null;
  private b: number | null = null;
  private cache = new Map<string, RunData>();
  private plot: uPlot | null = null;
  private timer: number | null = null;
  private loading = 0;
  currentSession = "";
  currentRun: number | null = null;

  private readonly tbody = document.querySelector("#runs-table tbody") as HTMLTableSectionElement;
  private readonly empty = document.getElementById("runs-empty") as HTMLElement;
  private readonly chartEl = document.getElementById("overlay-chart") as HTMLElement;
  private readonly status = document.getElementById("overlay-status") as HTMLElement;
  private readonly quantity = document.getElementById("overlay-quantity") as HTMLSelectElement;

  constructor() {
    document.getElementById("runs-refresh")?.addEventListener("click", () => void this.refresh());
    this.quantity.addEventListener("change", () => void this.draw());
    this.tbody.addEventListener("change", (ev) => {
      const t = ev.target as HTMLInputElement;
      if (t.name !== "run-a" && t.name !== "run-b") return;
      const id = Number(t.value);
      if (t.name === "run-a") this.a = id;
      else this.b = id;
      this.markSelection();
      void this.draw();
    });
    new ResizeObserver(() => {
      if (this.plot) this.plot.setSize({ width: this.width(), height: 290 });
    }).observe(this.chartEl);
  }

  /** Refresh the list now and then every `seconds` while the page is visible. */
  start(seconds = 10): void {
    void this.refresh();
    this.timer = window.setInterval(() => {
      if (document.visibilityState === "visible") void this.refresh();
    }, seconds * 1000);
  }

  stop(): void {
    if (this.timer !== null) window.clearInterval(this.timer);
  }

  async refresh(): Promise<void> {
    try {
      const list = await api.runs();
      if (!Array.isArray(list)) throw new Error("unexpected runs list");
      this.runs = list;
      this.render();
    } catch (x) {
      this.empty.hidden = false;
      this.empty.textContent = `Recorded runs unavailable: ${x instanceof Error ? x.message : String(x)}`;
    }
  }

  private render(): void {
    this.empty.hidden = this.runs.length > 0;
    if (this.runs.length === 0) this.empty.textContent = "No recorded runs yet.";
    const rows = this.runs.map((r) => {
      const tr = document.createElement("tr");
      tr.dataset.run = String(r.id);
      if (r.session === this.currentSession && r.status === "running") tr.classList.add("current");
      const s = r.settings ?? {};
      const m = r.metrics ?? {};
      const started = new Date(r.started_at * 1000);
      const effort = typeof m.effort_saved === "number" ? m.effort_saved * 100 : null;
      const cells: (string | Node)[] = [
        radio("run-a", r.id, this.a === r.id, `Overlay run ${r.id} as A`),
        radio("run-b", r.id, this.b === r.id, `Overlay run ${r.id} as B`),
        `#${r.id}`,
        String(r.session),
        String(s.controller ?? "–"),
        String(s.trajectory ?? "–"),
        num(s.alpha, 2),
        started.toLocaleTimeString(),
        `${num(r.t_end ?? m.t_end, 1)} s`,
        `${num(m.rms_error, 1)} N`,
        `${num(m.max_abs_F_m, 0)} N`,
        effort === null ? "–" : `${effort.toFixed(0)} %`,
        link(api.runCsvUrl(r.id), "CSV"),
      ];
      cells.forEach((c, i) => {
        const td = document.createElement("td");
        if (typeof c === "string") td.textContent = c;
        else td.appendChild(c);
        if (i === 2 && r.status !== "finished") {
          const st = document.createElement("span");
          st.className = "run-status";
          st.textContent = r.status;
          td.appendChild(st);
        }
        tr.appendChild(td);
      });
      return tr;
    });
    this.tbody.replaceChildren(...rows);
    this.markSelection();
  }

  private markSelection(): void {
    for (const tr of this.tbody.querySelectorAll("tr")) {
      const id = Number((tr as HTMLElement).dataset.run);
      tr.classList.toggle("sel-a", id === this.a);
      tr.classList.toggle("sel-b", id === this.b);
    }
  }

  private async load(id: number): Promise<RunData> {
    const run = this.runs.find((r) => r.id === id);
    // A run still being recorded grows: key its cache by its length.
    const key = `${id}:${run?.n_samples ?? ""}`;
    const hit = this.cache.get(key);
    if (hit) return hit;
    const res = await fetch(api.runCsvUrl(id), { cache: "no-store" });
    if (!res.ok) throw new Error(`run ${id}: HTTP ${res.status}`);
    const data = parseCsv(await res.text());
    if (this.cache.size > 8) this.cache.clear();
    this.cache.set(key, data);
    return data;
  }

  private width(): number {
    return Math.max(260, this.chartEl.clientWidth - 10);
  }

  async draw(): Promise<void> {
    const q = QUANTITIES[this.quantity.value] ?? (QUANTITIES.force as Quantity);
    const picks = [this.a, this.b].filter((x): x is number => x !== null);
    if (picks.length === 0) {
      this.status.textContent = "Pick run A and run B in the table.";
      return;
    }
    const ticket = ++this.loading;
    this.status.textContent = "loading…";
    let data: Partial<Record<"A" | "B", RunData>>;
    try {
      data = {};
      if (this.a !== null) data.A = await this.load(this.a);
      if (this.b !== null) data.B = await this.load(this.b);
    } catch (x) {
      this.status.textContent = x instanceof Error ? x.message : String(x);
      return;
    }
    if (ticket !== this.loading) return; // a newer selection won
    const cols = q.cols.filter((c) => data[c.run] !== undefined);
    const tables: uPlot.AlignedData[] = [];
    const series: uPlot.Series[] = [{ label: "t [s]" }];
    const scale = q.scale ?? 1;
    for (const c of cols) {
      const d = data[c.run] as RunData;
      const stride = Math.max(1, Math.ceil(d.t.length / 3000));
      const y = decimate(d[c.col], stride);
      if (scale !== 1) for (let i = 0; i < y.length; i++) y[i] = (y[i] as number) * scale;
      tables.push([Array.from(decimate(d.t, stride)), Array.from(y)]);
      const runId = c.run === "A" ? this.a : this.b;
      series.push({
        label: `${c.name} (#${runId})`,
        stroke: c.color,
        dash: c.dash,
        width: 1.5,
        spanGaps: true,
        points: { show: false },
        value: (_u, v) => (v === null || v === undefined ? "–" : v.toFixed(2)),
      });
    }
    const joined = uPlot.join(tables);
    this.plot?.destroy();
    this.plot = new uPlot(
      {
        width: this.width(),
        height: 290,
        scales: { x: { time: false } },
        cursor: { drag: { x: true, y: false } },
        axes: [
          { label: "t [s]", size: 34, grid: { stroke: "#e5e7eb" } },
          { label: `${q.label} [${q.unit}]`, size: 60, grid: { stroke: "#e5e7eb" } },
        ],
        series,
      },
      joined,
      this.chartEl,
    );
    this.chartEl.dataset.series = String(cols.length);
    this.chartEl.dataset.points = String(joined[0].length);
    const desc = (k: "A" | "B", id: number | null): string => {
      const r = this.runs.find((x) => x.id === id);
      return r ? `${k}: #${r.id} ${String(r.settings?.controller ?? "")}` : "";
    };
    this.status.textContent = [desc("A", this.a), desc("B", this.b)].filter(Boolean).join(" · ");
  }
}

function radio(name: string, id: number, checked: boolean, label: string): HTMLInputElement {
  const r = document.createElement("input");
  r.type = "radio";
  r.name = name;
  r.value = String(id);
  r.checked = checked;
  r.setAttribute("aria-label", label);
  return r;
}

function link(href: string, text: string): HTMLAnchorElement {
  const a = document.createElement("a");
  a.href = href;
  a.textContent = text;
  a.setAttribute("download", "");
  return a;
}
