/**
 * Where the viser 3D view is: viser runs in the same process on another port of the same host,
 * named by `viser_port` in GET /api/health (or a full `viewer_url`). Null when the server names
 * none: the page never guesses a port.
 */
export function viewerUrl(loc: Pick<Location, "protocol" | "hostname">, info: Record<string, unknown>): string | null {
  if (typeof info.viewer_url === "string" && /^https?:\/\//.test(info.viewer_url)) return info.viewer_url;
  const p = info.viser_port;
  if (typeof p !== "number" || !Number.isInteger(p) || p <= 0 || p >= 65536) return null;
  const host = loc.hostname.includes(":") ? `[${loc.hostname}]` : loc.hostname;
  return `${loc.protocol === "https:" ? "https:" : "http:"}//${host}:${p}/`;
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
