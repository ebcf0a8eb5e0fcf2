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

/**
 * Motor force saturation limits [N] drawn on the F_m chart: the paper's F_m_min / F_m_max
 * (Sec. V), also the values of models/fum_physio.toml. Neither the session state nor
 * /api/health carries them (yet); when /api/health names F_m_min and F_m_max the page uses those.
 */
export const DEFAULT_F_M_LIMITS = { min: -1500, max: 1500 } as const;
