/**
 * The exoassist live dashboard: wires the stream, the charts, the controls, the metrics, the
 * recorded runs and the 3D view together.
 */
import "uplot/dist/uPlot.min.css";
import "./styles.css";
import { ApiError, api } from "./api";
import { LiveCharts } from "./charts";
import { COLUMNS, forceLimits } from "./columns";
import { ContiguityChecker, overlapMatches } from "./contiguity";
import { Controls } from "./controls";
import type { ControllerInfo, SessionState } from "./generated/wire";
import { metricsOfRing } from "./metrics";
import { ColumnRing } from "./ring";
import { RunsPanel } from "./runs";
import { type Batch, type Link, SessionStream } from "./stream";
import { askToken, getToken, onTokenChange, setToken } from "./token";
import { setViewerCookies, viewerUrl } from "./viewer";

const $ = (id: string): HTMLElement => document.getElementById(id) as HTMLElement;

/** 2^16 samples: 60 s at up to ~1 kHz (the default control period is 5 ms: 12 000 samples). */
const RING_CAPACITY = 1 << 16;

function fmt(v: number | null | undefined, digits: number): string {
  return v === null || v === undefined || !Number.isFinite(v) ? "–" : v.toFixed(digits);
}

class Dashboard {
  private readonly ring = new ColumnRing(COLUMNS, RING_CAPACITY);
  private readonly checker = new ContiguityChecker();
  private readonly charts: LiveCharts;
  private readonly controls: Controls;
  private readonly runs = new RunsPanel();
  private stream: SessionStream | null = null;
  private sessionId = "default";
  private state: SessionState | null = null;
  private received = 0;
  private batches = 0;
  private resyncs = 0;
  private lastBatchAt = 0;
  private gapMs: number[] = [];
  private rateWindow: { at: number; n: number }[] = [];
  private lastMetrics = 0;
  private bannerTimer: number | null = null;
  private viewer: string | null = null;
  private firstState = false;
  private metricsTimer: number | null = null;

  constructor() {
    this.charts = new LiveCharts($("charts"), this.ring);
    this.charts.onFrame = (start, end) => this.frame(start, end);
    this.controls = new Controls({
      patch: (p) => api.patch(this.sessionId, p),
      reset: async () => {
        await api.reset(this.sessionId);
      },
      step: async () => {
        await api.step(this.sessionId);
      },
      fail: (m) => this.flash(m),
    });
    const win = $("window") as HTMLInputElement;
    const saved = Number(localStorage.getItem("exoassist.window"));
    if (saved >= 5 && saved <= 60) win.value = String(saved);
    const setWindow = (): void => {
      this.charts.windowSeconds = Number(win.value);
      ($("window-out") as HTMLOutputElement).value = `${win.value} s`;
      localStorage.setItem("exoassist.window", win.value);
      this.charts.markDirty();
    };
    win.addEventListener("input", setWindow);
    setWindow();
    $("session-select").addEventListener("change", (ev) => this.switchTo((ev.target as HTMLSelectElement).value));
    // Sessions others created show up when the list is opened.
    $("session-select").addEventListener("pointerdown", () => void this.refreshSessions());
    $("session-select").addEventListener("focus", () => void this.refreshSessions());
    $("session-new").addEventListener("click", () => void this.createSession());
    $("session-delete").addEventListener("click", () => void this.deleteSession());
    $("access").addEventListener("click", () => void this.accessClicked());
    onTokenChange(() => {
      this.showAccess();
      this.syncViewer();
    });
    window.addEventListener("hashchange", () => {
      const id = this.hashSession();
      if (id !== this.sessionId) this.switchTo(id);
    });
    window.setInterval(() => this.tickStats(), 500);
  }

  async boot(): Promise<void> {
    this.showAccess();
    void this.loadControllers();
    void this.setupViewer();
    this.runs.start(10);
    await this.refreshSessions();
    this.switchTo(this.hashSession());
  }

  private hashSession(): string {
    const m = /session=([^&]+)/.exec(location.hash);
    return m ? decodeURIComponent(m[1] as string) : "default";
  }

  private async loadControllers(): Promise<void> {
    try {
      const res = await fetch("/api/controllers", { cache: "no-store" });
      if (!res.ok) throw new Error(`HTTP ${res.status}`);
      const list = (await res.json()) as ControllerInfo[] | string[];
      const infos = list.map((c) => (typeof c === "string" ? { name: c, fields: [] } : c));
      this.controls.setControllers(infos);
    } catch {
      this.controls.setControllers(["nmpc", "pid", "none"].map((name) => ({ name, fields: [] })));
    }
  }

  /**
   * The viser view: same host as the page, on the port GET /api/health names (`viser_port`,
   * present once the view runs). Without it the page does not guess a port (another server's
   * viser could answer there); it keeps asking every 5 s.
   */
  private async setupViewer(): Promise<void> {
    const frame = $("viewer") as HTMLIFrameElement;
    const open = $("viewer-open") as HTMLAnchorElement;
    const fallback = $("viewer-fallback");
    const toggle = $("viewer-toggle") as HTMLButtonElement;
    const wanted = (): boolean => localStorage.getItem("exoassist.viewer") !== "off";
    const show = (): void => {
      const on = wanted();
      toggle.textContent = on ? "Hide" : "Show";
      toggle.setAttribute("aria-pressed", String(on));
      $("viewer-frame").classList.toggle("off", !on);
      if (!on) {
        frame.hidden = true;
        frame.removeAttribute("src");
        fallback.hidden = false;
        fallback.textContent = "3D view hidden (it renders in this tab and costs CPU without a GPU).";
      } else if (this.viewer !== null) {
        fallback.hidden = true;
        frame.hidden = false;
        setViewerCookies(this.sessionId, getToken());
        if (frame.getAttribute("src") !== this.viewer) frame.src = this.viewer;
      }
    };
    toggle.addEventListener("click", () => {
      localStorage.setItem("exoassist.viewer", wanted() ? "off" : "on");
      show();
    });
    for (;;) {
      let info: Record<string, unknown> = {};
      try {
        info = await api.health();
      } catch {
        // server away: the stream shows it; ask again below
      }
      const url = viewerUrl(location, info);
      if (url !== null) {
        this.viewer = url;
        open.href = url;
        open.hidden = false;
        frame.dataset.url = url;
        show();
        return;
      }
      open.hidden = true;
      if (wanted()) {
        fallback.hidden = false;
        fallback.textContent = "The 3D view (viser) is not running on this server yet.";
      }
      await new Promise((r) => window.setTimeout(r, 5000));
    }
  }

  /** Point the 3D view at the current session, with the tab's token (reloads the iframe on a change). */
  private syncViewer(): void {
    const frame = $("viewer") as HTMLIFrameElement;
    if (setViewerCookies(this.sessionId, getToken()) && this.viewer !== null && frame.getAttribute("src")) {
      frame.src = this.viewer;
    }
  }

  private async refreshSessions(): Promise<void> {
    const sel = $("session-select") as HTMLSelectElement;
    let ids: string[] = ["default"];
    try {
      const res = await api.sessions();
      const list = Array.isArray(res) ? res : res.sessions;
      ids = list.map((s) => (typeof s === "string" ? s : s.id));
    } catch {
      // keep "default"
    }
    if (!ids.includes(this.sessionId)) ids.push(this.sessionId);
    const shown = [...sel.options].map((o) => o.value);
    if (shown.length === ids.length && shown.every((v, i) => v === ids[i])) {
      sel.value = this.sessionId;
      return;
    }
    sel.replaceChildren(
      ...ids.map((id) => {
        const o = document.createElement("option");
        o.value = id;
        o.textContent = id === "default" ? "default (shared demo)" : id;
        return o;
      }),
    );
    sel.value = this.sessionId;
  }

  switchTo(id: string): void {
    this.stream?.stop();
    this.sessionId = id;
    this.state = null;
    this.ring.clear();
    this.checker.forget();
    this.received = 0;
    this.batches = 0;
    this.resyncs = 0;
    this.gapMs = [];
    this.charts.markDirty();
    const sel = $("session-select") as HTMLSelectElement;
    if (![...sel.options].some((o) => o.value === id)) void this.refreshSessions();
    sel.value = id;
    const want = id === "default" ? "" : `#session=${encodeURIComponent(id)}`;
    if (location.hash !== want) history.replaceState(null, "", want || location.pathname);
    ($("export") as HTMLAnchorElement).href = api.exportUrl(id);
    ($("session-delete") as HTMLButtonElement).disabled = id === "default";
    this.runs.currentSession = id;
    this.syncViewer();
    api.session(id).then(
      (s) => {
        if (this.sessionId === id) this.applyState(s);
      },
      (x: unknown) => {
        if (x instanceof ApiError && x.status === 404) this.flash(`session ${id} does not exist`);
      },
    );
    this.stream = new SessionStream(id, {
      samples: (b) => this.onSamples(b),
      state: (s) => this.applyState(s),
      error: (m) => this.flash(m),
      link: (l, d) => this.showLink(l, d),
      connected: () => {
        this.checker.connected();
        this.firstState = true;
      },
      gone: (reason) => {
        if (this.sessionId !== id) return;
        void this.refreshSessions();
        if (id !== "default") {
          this.switchTo("default");
          this.flash(`Session ${id} is gone (${reason}); showing the shared default session.`, "info");
        } else this.flash(`Session ${id}: ${reason}`);
      },
    });
    this.stream.start();
  }

  private onSamples(b: Batch): void {
    const now = performance.now();
    if (this.lastBatchAt > 0) this.gapMs.push(now - this.lastBatchAt);
    if (this.gapMs.length > 400) this.gapMs.splice(0, this.gapMs.length - 400);
    this.lastBatchAt = now;
    const before = this.checker.expected;
    let check = this.checker.check(b.run, b.k0, b.n);
    if (check.skip > 0 && !this.sameAsHeld(b, check.skip, before as number)) {
      // Same run number but other samples (e.g. the server restarted): a new stream.
      this.checker.forget();
      this.checker.connected();
      check = this.checker.check(b.run, b.k0, b.n);
    }
    if (check.verdict !== "append") {
      this.ring.clear();
      if (check.resync) this.resyncs++;
      if (check.verdict === "gap") console.warn(`exoassist: ${check.missing} samples missing before k0=${b.k0}`);
      if (check.verdict === "repeat") console.warn(`exoassist: ${check.missing} samples repeated at k0=${b.k0}`);
    }
    this.ring.append(b.data, b.n - check.skip, check.skip);
    this.received += b.n - check.skip;
    this.batches++;
    this.rateWindow.push({ at: now, n: b.n });
    this.charts.markDirty();
  }

  /**
   * Whether the last of the `skip` leading samples of a post-reconnect batch equals, in every
   * column, the sample with the same k that the ring holds (`expected` = k after the ring's newest).
   */
  private sameAsHeld(b: Batch, skip: number, expected: number): boolean {
    return overlapMatches(this.ring, b.data, b.k0, skip, expected);
  }

  private applyState(s: SessionState): void {
    if (s.id !== this.sessionId) return;
    if (this.firstState) {
      // The first state after a (re)connect: a run that is behind what the page holds is not the
      // run the page was showing (the server restarted): start afresh rather than wait for it.
      this.firstState = false;
      if (this.ring.length > 0 && s.run === this.checker.currentRun && s.t < this.ring.last("t")) this.checker.forget();
    }
    this.state = s;
    this.charts.setLimits(forceLimits(s));
    this.controls.apply(s);
    $("sim-t").textContent = fmt(s.t, 2);
    $("run-no").textContent = String(s.run);
    $("run-status").textContent = s.status;
    $("run-status").className = s.status === "error" ? "fault" : "";
    renderEvents($("v-events"), s.events ?? {});
    $("ctl-name").textContent = s.controller;
    if (s.status === "error") this.banner(`Session ${s.id} stopped: ${s.error ?? "error"}. Reset to start a new run.`);
    else if ($("banner").dataset.kind === "session") this.banner(null);
    this.runs.currentRun = s.run;
  }

  /** Per drawn frame: latest values, and the window metrics at most 4 times a second. */
  private frame(start: number, end: number): void {
    const r = this.ring;
    if (r.length > 0) {
      $("v-F_sr").textContent = fmt(r.last("F_sr"), 1);
      $("v-F_s").textContent = fmt(r.last("F_s"), 1);
      $("v-F_m").textContent = fmt(r.last("F_m"), 1);
      $("v-tau_h").textContent = fmt(r.last("tau_h"), 2);
      $("v-phi").textContent = fmt((r.last("phi") * 180) / Math.PI, 1);
      $("sim-t").textContent = fmt(r.last("t"), 2);
    }
    const now = performance.now();
    if (now - this.lastMetrics < 250) {
      // Throttled: make sure the last window is computed too (e.g. right before a pause).
      if (this.metricsTimer === null) {
        this.metricsTimer = window.setTimeout(() => {
          this.metricsTimer = null;
          this.charts.markDirty();
        }, 260 - (now - this.lastMetrics));
      }
      return;
    }
    this.lastMetrics = now;
    const m = metricsOfRing(r, start, end);
    $("m-rms").textContent = fmt(m.rmsError, 1);
    $("m-ise").textContent = fmt(m.ise, m.ise !== null && m.ise < 100 ? 2 : 0);
    $("m-fmax").textContent = fmt(m.maxAbsFm, 0);
    $("m-effort").textContent = fmt(m.effortSaved === null ? null : m.effortSaved * 100, 1);
  }

  private tickStats(): void {
    const now = performance.now();
    this.rateWindow = this.rateWindow.filter((x) => now - x.at < 2000);
    const n = this.rateWindow.reduce((a, x) => a + x.n, 0);
    $("s-samples").textContent = String(this.received);
    $("s-rate").textContent = this.rateWindow.length ? (n / 2).toFixed(0) : "0";
    const recent = this.gapMs.slice(-120);
    if (recent.length) {
      const sorted = [...recent].sort((a, b) => a - b);
      const p50 = sorted[Math.floor(sorted.length / 2)] as number;
      const max = sorted[sorted.length - 1] as number;
      $("s-gap").textContent = `${p50.toFixed(0)} (max ${max.toFixed(0)})`;
    }
    const faults = this.checker.gaps + this.checker.repeats;
    $("s-faults").textContent = `${this.checker.gaps} · ${this.checker.repeats}`;
    $("s-faults").className = faults ? "fault" : "";
    $("s-resyncs").textContent = String(this.resyncs);
    $("s-reconnects").textContent = String(this.stream?.reconnects ?? 0);
    $("s-draw").textContent = this.charts.frames ? this.charts.drawMsMean.toFixed(1) : "–";
  }

  private showLink(l: Link, detail: string): void {
    const el = $("link");
    const text: Record<Link, string> = {
      connecting: "connecting…",
      live: "live",
      waiting: "reconnecting",
      closed: "offline",
    };
    el.textContent = text[l];
    el.title = detail || text[l];
    el.dataset.state = l;
    el.className = `pill ${l === "live" ? "pill-live" : l === "closed" ? "pill-down" : "pill-wait"}`;
  }

  private showAccess(): void {
    const el = $("access");
    const has = getToken() !== null;
    el.textContent = has ? "token set" : "no token";
    el.dataset.token = has ? "set" : "none";
    el.title = has
      ? "A control token is kept for this tab. Click to forget it."
      : "Changes are sent without a token; if the server wants one you will be asked. Click to enter one.";
  }

  private async accessClicked(): Promise<void> {
    if (getToken() !== null) setToken(null);
    else await askToken("Enter the control token for this server:");
  }

  private async createSession(): Promise<void> {
    try {
      const created = await api.create(this.controls.current());
      await this.refreshSessions();
      this.switchTo(created.id);
      this.flash(`Created session ${created.id}`, "info");
    } catch (x) {
      this.flash(x instanceof Error ? x.message : String(x));
    }
  }

  private async deleteSession(): Promise<void> {
    const id = this.sessionId;
    if (id === "default") return;
    if (!confirm(`Delete session ${id}? Its recorded runs are kept.`)) return;
    try {
      await api.remove(id);
      await this.refreshSessions();
      this.switchTo("default");
    } catch (x) {
      this.flash(x instanceof Error ? x.message : String(x));
    }
  }

  private banner(text: string | null, kind = "session"): void {
    const b = $("banner");
    b.hidden = text === null;
    b.textContent = text ?? "";
    b.dataset.kind = text === null ? "" : kind;
    b.className = kind === "info" ? "banner info" : "banner";
  }

  /** A passing message (refused change, server error) for 6 s. */
  private flash(text: string, kind: "error" | "info" = "error"): void {
    if (this.state?.status === "error" && kind !== "info") return;
    this.banner(text, kind === "info" ? "info" : "flash");
    if (this.bannerTimer !== null) window.clearTimeout(this.bannerTimer);
    this.bannerTimer = window.setTimeout(() => {
      if ($("banner").dataset.kind !== "session") this.banner(null);
    }, 6000);
  }
}

/** The controller's counters and timings (SessionState.events), e.g. solves, fallbacks, solve_ms_mean. */
function renderEvents(el: HTMLElement, events: Record<string, number | undefined>): void {
  const entries = Object.entries(events).filter((e): e is [string, number] => typeof e[1] === "number");
  if (entries.length === 0) {
    el.replaceChildren(Object.assign(document.createElement("dd"), { textContent: "no counters", className: "hint" }));
    return;
  }
  const nodes: HTMLElement[] = [];
  for (const [k, v] of entries) {
    const ms = k.endsWith("_ms") || k.includes("_ms_");
    const name = k.replace(/_ms(_|$)/, "$1").replace(/_/g, " ").trim();
    const value = Number.isInteger(v) ? String(v) : v.toPrecision(3);
    const wrap = document.createElement("div");
    wrap.dataset.key = k;
    wrap.append(
      Object.assign(document.createElement("dt"), { textContent: name }),
      Object.assign(document.createElement("dd"), { textContent: ms ? `${value} ms` : value }),
    );
    nodes.push(wrap);
  }
  el.replaceChildren(...nodes);
}

const dash = new Dashboard();
void dash.boot();
