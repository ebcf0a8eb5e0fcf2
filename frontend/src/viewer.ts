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
