/**
 * HTTP client of the exoassist API (same origin as the page).
 *
 * Changes (POST/PATCH/DELETE) carry the tab's token when it has one; a 401 opens the token
 * dialog once and retries with the token entered. Errors become ApiError with a readable
 * message naming the field the server complained about.
 */
import type { RunDetail, RunSummary, SessionCreate, SessionPatch, SessionState } from "./generated/wire";
import { askToken, getToken } from "./token";

export class ApiError extends Error {
  readonly status: number;
  constructor(status: number, message: string) {
    super(message);
    this.status = status;
  }
}

/** A readable message from a FastAPI error body ({detail: str | [{loc, msg}]}). */
export function errorMessage(status: number, body: unknown): string {
  const detail = (body as { detail?: unknown } | null)?.detail;
  if (typeof detail === "string") return detail;
  if (Array.isArray(detail) && detail.length > 0) {
    return detail
      .map((d: { loc?: unknown[]; msg?: string }) => {
        const loc = Array.isArray(d.loc) ? d.loc.filter((x) => x !== "body").join(".") : "";
        return loc ? `${loc}: ${d.msg ?? "invalid"}` : (d.msg ?? "invalid");
      })
      .join("; ");
  }
  const message = (body as { message?: unknown } | null)?.message;
  if (typeof message === "string") return message;
  return `HTTP ${status}`;
}

/** How many times one refused change asks for the token before giving up. */
const TOKEN_TRIES = 3;

async function send(method: string, path: string, body?: unknown, attempt = 0): Promise<unknown> {
  const headers: Record<string, string> = { Accept: "application/json" };
  if (body !== undefined) headers["Content-Type"] = "application/json";
  const token = getToken();
  if (token && method !== "GET") headers.Authorization = `Bearer ${token}`;
  const res = await fetch(path, {
    method,
    headers,
    body: body === undefined ? undefined : JSON.stringify(body),
    cache: "no-store",
  });
  if (res.status === 401 && method !== "GET") {
    if (attempt >= TOKEN_TRIES) throw new ApiError(401, "the control token was refused");
    const entered = await askToken(
      token ? "The token was refused. Enter the control token:" : "Changing this session needs the control token.",
    );
    if (entered !== null) return send(method, path, body, attempt + 1);
    throw new ApiError(401, "read-only: changes need the control token");
  }
  const text = await res.text();
  let parsed: unknown = null;
  if (text) {
    try {
      parsed = JSON.parse(text);
    } catch {
      parsed = { detail: text.slice(0, 200) };
    }
  }
  if (!res.ok) throw new ApiError(res.status, errorMessage(res.status, parsed));
  return parsed;
}

export const api = {
  health: () => send("GET", "/api/health") as Promise<Record<string, unknown>>,
  sessions: () => send("GET", "/api/sessions") as Promise<SessionState[] | { sessions: SessionState[] }>,
  session: (id: string) => send("GET", `/api/sessions/${encodeURIComponent(id)}`) as Promise<SessionState>,
  create: (body: SessionCreate) => send("POST", "/api/sessions", body) as Promise<{ id: string }>,
  patch: (id: string, body: SessionPatch) =>
    send("PATCH", `/api/sessions/${encodeURIComponent(id)}`, body) as Promise<SessionState | null>,
  remove: (id: string) => send("DELETE", `/api/sessions/${encodeURIComponent(id)}`),
  reset: (id: string) => send("POST", `/api/sessions/${encodeURIComponent(id)}/reset`),
  step: (id: string) => send("POST", `/api/sessions/${encodeURIComponent(id)}/step`),
  runs: () => send("GET", "/api/runs") as Promise<RunSummary[]>,
  run: (id: string | number) => send("GET", `/api/runs/${encodeURIComponent(String(id))}`) as Promise<RunDetail>,
  exportUrl: (id: string) => `/api/sessions/${encodeURIComponent(id)}/export.csv`,
  runCsvUrl: (id: string | number) => `/api/runs/${encodeURIComponent(String(id))}/export.csv`,
};
