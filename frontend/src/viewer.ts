/**
 * Where the viser 3D view is: viser runs in the same process on another port of the same host.
 * The port comes from the server (`viser_port` of GET /api/config or /api/health, or a full
 * `viewer_url`); without either, viser's default 8080.
 */
export const DEFAULT_VISER_PORT = 8080;

export function viewerUrl(loc: Pick<Location, "protocol" | "hostname">, info: Record<string, unknown>): string {
  if (typeof info.viewer_url === "string" && /^https?:\/\//.test(info.viewer_url)) return info.viewer_url;
  const p = info.viser_port;
  const port = typeof p === "number" && Number.isInteger(p) && p > 0 && p < 65536 ? p : DEFAULT_VISER_PORT;
  const host = loc.hostname.includes(":") ? `[${loc.hostname}]` : loc.hostname;
  return `${loc.protocol === "https:" ? "https:" : "http:"}//${host}:${port}/`;
}

/**
 * Hand the session (and the tab's token, if any) to the viser view through cookies, which are
 * scoped by host, not port (backend/exoassist/service/viewer3d.py reads `exoassist_session`
 * and `exoassist_token` from its websocket handshake). Returns whether anything changed, i.e.
 * whether the iframe must be reloaded.
 */
export function setViewerCookies(session: string, token: string | null): boolean {
  const before = document.cookie;
  const attrs = "; path=/; SameSite=Strict";
  document.cookie = `exoassist_session=${encodeURIComponent(session)}${attrs}`;
  if (token) document.cookie = `exoassist_token=${encodeURIComponent(token)}${attrs}`;
  else document.cookie = `exoassist_token=; max-age=0${attrs}`;
  return document.cookie !== before;
}
