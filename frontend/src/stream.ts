/**
 * The websocket stream of one session (`/ws/sessions/{id}`), reconnecting with backoff.
 *
 * Messages are parsed and checked here (shape, equal column lengths, finite numbers);
 * anything malformed is counted and dropped, never handed to the charts.
 */
import { COLUMNS, type Column } from "./columns";
import type { SessionState } from "./generated/wire";

export type Link = "connecting" | "live" | "waiting" | "closed";

export interface Batch {
  run: number;
  k0: number;
  n: number;
  data: Record<Column, number[]>;
}

export interface StreamHandlers {
  samples(batch: Batch): void;
  state(state: SessionState): void;
  error(message: string): void;
  link(link: Link, detail: string): void;
  connected(): void;
  /** The server closed with 4404: the session does not exist (any more); no reconnect. */
  gone(reason: string): void;
}

/** Reconnect delays [ms]: 250, 500, 1000 ... capped at 8000, each with +-20 % jitter. */
export function backoffDelay(attempt: number, random: () => number = Math.random): number {
  const base = Math.min(8000, 250 * 2 ** Math.max(0, attempt));
  return Math.round(base * (0.8 + 0.4 * random()));
}

/** Parse one server message; returns null (and why) for anything malformed. */
export function parseMessage(
  raw: string,
):
  | { kind: "samples"; batch: Batch }
  | { kind: "state"; state: SessionState }
  | { kind: "error"; message: string }
  | { kind: "bad"; why: string } {
  let msg: unknown;
  try {
    msg = JSON.parse(raw);
  } catch {
    return { kind: "bad", why: "not JSON" };
  }
  if (typeof msg !== "object" || msg === null) return { kind: "bad", why: "not an object" };
  const m = msg as Record<string, unknown>;
  if (m.type === "samples") {
    const { k0, run, data } = m;
    if (!Number.isSafeInteger(k0) || (k0 as number) < 0) return { kind: "bad", why: "samples: bad k0" };
    if (!Number.isSafeInteger(run)) return { kind: "bad", why: "samples: bad run" };
    if (typeof data !== "object" || data === null) return { kind: "bad", why: "samples: no data" };
    const d = data as Record<string, unknown>;
    let n = -1;
    for (const c of COLUMNS) {
      const col = d[c];
      if (!Array.isArray(col)) return { kind: "bad", why: `samples: column ${c} missing` };
      if (n === -1) n = col.length;
      else if (col.length !== n) return { kind: "bad", why: `samples: column ${c} has ${col.length} values, t has ${n}` };
      for (let i = 0; i < col.length; i++) {
        const v = col[i];
        if (typeof v !== "number" || !Number.isFinite(v)) return { kind: "bad", why: `samples: ${c}[${i}] not finite` };
      }
    }
    return { kind: "samples", batch: { run: run as number, k0: k0 as number, n, data: d as Record<Column, number[]> } };
  }
  if (m.type === "state") {
    if (typeof m.data !== "object" || m.data === null) return { kind: "bad", why: "state: no data" };
    return { kind: "state", state: m.data as SessionState };
  }
  if (m.type === "error") return { kind: "error", message: typeof m.message === "string" ? m.message : "error" };
  return { kind: "bad", why: `unknown type ${String(m.type)}` };
}

export class SessionStream {
  private ws: WebSocket | null = null;
  private attempt = 0;
  private timer: number | null = null;
  private stopped = false;
  private openedAt = 0;
  malformed = 0;
  reconnects = 0;

  constructor(
    private readonly sessionId: string,
    private readonly handlers: StreamHandlers,
  ) {}

  get id(): string {
    return this.sessionId;
  }

  start(): void {
    this.stopped = false;
    this.open();
  }

  stop(): void {
    this.stopped = true;
    if (this.timer !== null) window.clearTimeout(this.timer);
    this.timer = null;
    if (this.ws) {
      this.ws.onclose = null;
      this.ws.close(1000, "switching session");
    }
    this.ws = null;
  }

  /** Send a client message (patch/reset/step) over the socket; false when not open. */
  send(message: Record<string, unknown>): boolean {
    if (!this.ws || this.ws.readyState !== WebSocket.OPEN) return false;
    this.ws.send(JSON.stringify(message));
    return true;
  }

  private url(): string {
    const proto = location.protocol === "https:" ? "wss:" : "ws:";
    return `${proto}//${location.host}/ws/sessions/${encodeURIComponent(this.sessionId)}`;
  }

  private open(): void {
    if (this.stopped) return;
    this.handlers.link("connecting", this.attempt > 0 ? `attempt ${this.attempt + 1}` : "");
    let ws: WebSocket;
    try {
      ws = new WebSocket(this.url());
    } catch (e) {
      this.schedule(String(e));
      return;
    }
    this.ws = ws;
    ws.onopen = () => {
      this.openedAt = performance.now();
      this.handlers.connected();
      this.handlers.link("live", "");
    };
    ws.onmessage = (ev: MessageEvent) => {
      if (typeof ev.data !== "string") {
        this.malformed++;
        return;
      }
      const p = parseMessage(ev.data);
      switch (p.kind) {
        case "samples":
          // A connection that delivered data for a while earns a fresh backoff.
          if (this.attempt > 0 && performance.now() - this.openedAt > 3000) this.attempt = 0;
          this.handlers.samples(p.batch);
          break;
        case "state":
          this.handlers.state(p.state);
          break;
        case "error":
          this.handlers.error(p.message);
          break;
        case "bad":
          this.malformed++;
          console.warn("exoassist: dropped a malformed message:", p.why);
          break;
      }
    };
    ws.onclose = (ev: CloseEvent) => {
      this.ws = null;
      if (this.stopped) return;
      if (ev.code === 4404) {
        this.stopped = true;
        this.handlers.link("closed", ev.reason || "no such session");
        this.handlers.gone(ev.reason || "no such session");
        return;
      }
      const why = ev.reason ? `${ev.code} ${ev.reason}` : `code ${ev.code}`;
      this.schedule(why);
    };
  }

  private schedule(why: string): void {
    if (this.stopped) return;
    const delay = backoffDelay(this.attempt++);
    this.reconnects++;
    this.handlers.link("waiting", `${why}; retry in ${(delay / 1000).toFixed(1)} s`);
    this.timer = window.setTimeout(() => {
      this.timer = null;
      this.open();
    }, delay);
  }
}
