/**
 * Live metrics over the samples in the chart window (the page shows these definitions):
 *
 * - rms error [N]     = sqrt( mean( error_k² ) ),  error = F_sr - F_s
 * - ISE [N²·s]        = Σ error_k² · Δt_k,  Δt_k = t_{k+1} - t_k (the last sample uses the previous Δt)
 * - max |F_m| [N]     = max_k |F_m,k|
 * - effort saved [-]  = 1 - rms(tau_h) / rms(tau_req): the share of the torque the user would need
 *                       without the exoskeleton (tau_req) that the actuator now provides; 0 = no help,
 *                       1 = the user does nothing, < 0 = the actuator works against the user.
 *
 * Every value is finite or null ("not enough data"); nothing non-finite reaches the page.
 */
import type { ColumnRing } from "./ring";
import type { Column } from "./columns";

export interface WindowMetrics {
  samples: number;
  duration: number; // s
  rmsError: number | null; // N
  ise: number | null; // N² s
  maxAbsFm: number | null; // N
  effortSaved: number | null; // 1
}

export interface Series {
  t: ArrayLike<number>;
  error: ArrayLike<number>;
  F_m: ArrayLike<number>;
  tau_h: ArrayLike<number>;
  tau_req: ArrayLike<number>;
}

const finiteOrNull = (x: number): number | null => (Number.isFinite(x) ? x : null);

/** Metrics of samples [start, end) of plain arrays. */
export function metricsOf(s: Series, start = 0, end = s.t.length): WindowMetrics {
  const n = Math.max(0, end - start);
  if (n === 0) return { samples: 0, duration: 0, rmsError: null, ise: null, maxAbsFm: null, effortSaved: null };
  let se = 0;
  let ise = 0;
  let maxF = 0;
  let sh = 0;
  let sr = 0;
  let lastDt = 0;
  for (let i = start; i < end; i++) {
    const e = s.error[i] as number;
    const e2 = e * e;
    se += e2;
    if (i + 1 < end) lastDt = (s.t[i + 1] as number) - (s.t[i] as number);
    ise += e2 * lastDt;
    const f = Math.abs(s.F_m[i] as number);
    if (f > maxF) maxF = f;
    const h = s.tau_h[i] as number;
    const r = s.tau_req[i] as number;
    sh += h * h;
    sr += r * r;
  }
  const duration = (s.t[end - 1] as number) - (s.t[start] as number);
  const rmsH = Math.sqrt(sh / n);
  const rmsR = Math.sqrt(sr / n);
  // Below 1 mN m of required torque the ratio means nothing.
  const effort = rmsR > 1e-3 ? 1 - rmsH / rmsR : Number.NaN;
  return {
    samples: n,
    duration: finiteOrNull(duration) ?? 0,
    rmsError: finiteOrNull(Math.sqrt(se / n)),
    ise: n > 1 ? finiteOrNull(ise) : null,
    maxAbsFm: finiteOrNull(maxF),
    effortSaved: finiteOrNull(effort),
  };
}

const METRIC_COLUMNS = ["t", "error", "F_m", "tau_h", "tau_req"] as const;
let scratch: Record<(typeof METRIC_COLUMNS)[number], Float64Array> | null = null;

/** Metrics of the ring's samples [start, end) (copied once into reused scratch arrays). */
export function metricsOfRing(ring: ColumnRing<Column>, start: number, end: number): WindowMetrics {
  const n = Math.max(0, end - start);
  if (scratch === null || (scratch.t.length as number) < n) {
    const size = Math.max(n, ring.capacity);
    scratch = {} as Record<(typeof METRIC_COLUMNS)[number], Float64Array>;
    for (const c of METRIC_COLUMNS) scratch[c] = new Float64Array(size);
  }
  const sc = scratch;
  for (const c of METRIC_COLUMNS) ring.copyStrided(c, start, end, 1, sc[c]);
  return metricsOf(sc, 0, n);
}
