import { describe, expect, it } from "vitest";
import { DEFAULT_F_M_LIMITS, forceLimits } from "../src/columns";

describe("F_m chart limits", () => {
  it("come from the session state when it carries usable ones", () => {
    expect(forceLimits({ F_m_min: -200, F_m_max: 350 })).toEqual({ min: -200, max: 350, source: "state" });
  });

  it("fall back to the documented constant before the first state", () => {
    expect(forceLimits(null)).toEqual({ ...DEFAULT_F_M_LIMITS, source: "fallback" });
    expect(forceLimits(undefined).source).toBe("fallback");
    expect(DEFAULT_F_M_LIMITS).toEqual({ min: -1500, max: 1500 });
  });

  it("refuse limits that are missing, not numbers, not finite or not ordered", () => {
    for (const bad of [
      {},
      { F_m_min: -200 },
      { F_m_min: "-200", F_m_max: 200 },
      { F_m_min: Number.NaN, F_m_max: 200 },
      { F_m_min: -200, F_m_max: Number.POSITIVE_INFINITY },
      { F_m_min: 200, F_m_max: 200 },
      { F_m_min: 300, F_m_max: -300 },
    ]) {
      expect(forceLimits(bad).source, JSON.stringify(bad)).toBe("fallback");
    }
  });
});
