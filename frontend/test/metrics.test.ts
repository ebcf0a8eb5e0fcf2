import { describe, expect, it } from "vitest";
import { WIRE_COLUMNS } from "../src/generated/wire";
import { metricsOf, metricsOfRing } from "../src/metrics";
import { ColumnRing } from "../src/ring";

describe("window metrics", () => {
  it("match hand-worked values", () => {
    // error 3, -4 at dt = 0.5: rms = sqrt((9+16)/2), ISE = 9*0.5 + 16*0.5 (last sample uses the previous dt)
    const m = metricsOf({ t: [0, 0.5], error: [3, -4], F_m: [-700, 200], tau_h: [1, 1], tau_req: [2, 2] });
    expect(m.rmsError).toBeCloseTo(Math.sqrt(12.5), 12);
    expect(m.ise).toBeCloseTo(12.5, 12);
    expect(m.maxAbsFm).toBe(700);
    expect(m.effortSaved).toBeCloseTo(0.5, 12);
    expect(m.duration).toBe(0.5);
  });

  it("effort saved is alpha under ideal tracking (tau_h = (1 - alpha) tau_req, Eq. 14)", () => {
    const t = Array.from({ length: 200 }, (_, i) => i * 0.005);
    const req = t.map((x) => 5 * Math.sin(2 * x) + 1);
    const alpha = 0.65;
    const m = metricsOf({ t, error: t.map(() => 0), F_m: t.map(() => 0), tau_req: req, tau_h: req.map((r) => (1 - alpha) * r) });
    expect(m.effortSaved).toBeCloseTo(alpha, 12);
    expect(m.rmsError).toBe(0);
  });

  it("reports null, never NaN, for empty or degenerate windows", () => {
    const empty = metricsOf({ t: [], error: [], F_m: [], tau_h: [], tau_req: [] });
    expect(empty).toMatchObject({ samples: 0, rmsError: null, ise: null, maxAbsFm: null, effortSaved: null });
    const still = metricsOf({ t: [0], error: [1], F_m: [0], tau_h: [0], tau_req: [0] });
    expect(still.effortSaved).toBeNull(); // no required torque: ratio undefined
    expect(still.ise).toBeNull();
  });

  it("over a wrapped ring equals the plain computation on the same samples", () => {
    const ring = new ColumnRing(WIRE_COLUMNS, 64);
    const rows = 150;
    const data = Object.fromEntries(WIRE_COLUMNS.map((c, j) => [c, Array.from({ length: rows }, (_, i) => (c === "t" ? i * 0.01 : Math.sin(i * 0.1 + j)))]));
    ring.append(data as never, rows);
    const start = ring.lowerBound("t", 1.0);
    const got = metricsOfRing(ring, start, ring.length);
    const slice = (c: string) => (data[c] as number[]).slice(rows - ring.length + start);
    const want = metricsOf({ t: slice("t"), error: slice("error"), F_m: slice("F_m"), tau_h: slice("tau_h"), tau_req: slice("tau_req") });
    expect(got).toEqual(want);
  });
});
