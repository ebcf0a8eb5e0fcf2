/**
 * The sample columns streamed by the service (generated from backend/exoassist/sim/columns.py
 * through the wire schema: the columns of `exoassist simulate`), with their units.
 */
import { WIRE_COLUMNS } from "./generated/wire";

export const COLUMNS = WIRE_COLUMNS;

export type Column = (typeof COLUMNS)[number];

export const UNITS: Record<Column, string> = {
  t: "s",
  phi: "rad",
  dphi: "rad/s",
  ddphi: "rad/s²",
  y_m: "m",
  dy_m: "m/s",
  F_m: "N",
  F_s: "N",
  F_sr: "N",
  error: "N",
  tau_req: "N·m",
  tau_e: "N·m",
  tau_h: "N·m",
};

/** Motor force saturation limits [N] and where they came from. */
export interface ForceLimits {
  min: number;
  max: number;
  /** "state": the session's F_m_min / F_m_max (SessionState); "fallback": DEFAULT_F_M_LIMITS. */
  source: "state" | "fallback";
}

/**
 * Fallback motor force saturation limits [N] for the F_m chart, used only until the first
 * session state arrives (SessionState.F_m_min / F_m_max are the real ones): the paper's
 * values (Sec. V), also those of models/fum_physio.toml.
 */
export const DEFAULT_F_M_LIMITS = { min: -1500, max: 1500 } as const;

/**
 * The limits [N] a session state carries, or the fallback when there is no state yet or its
 * limits are unusable (not finite numbers with min < max).
 */
export function forceLimits(state: { F_m_min?: unknown; F_m_max?: unknown } | null | undefined): ForceLimits {
  const min = state?.F_m_min;
  const max = state?.F_m_max;
  if (typeof min === "number" && typeof max === "number" && Number.isFinite(min) && Number.isFinite(max) && min < max) {
    return { min, max, source: "state" };
  }
  return { ...DEFAULT_F_M_LIMITS, source: "fallback" };
}
