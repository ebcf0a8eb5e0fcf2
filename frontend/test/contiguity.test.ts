import { describe, expect, it } from "vitest";
import { ContiguityChecker, overlapMatches } from "../src/contiguity";
import { ColumnRing } from "../src/ring";

describe("ContiguityChecker", () => {
  it("accepts batches that continue k0", () => {
    const c = new ContiguityChecker();
    c.connected();
    expect(c.check(0, 0, 10).verdict).toBe("start");
    expect(c.check(0, 10, 5).verdict).toBe("append");
    expect(c.check(0, 15, 1).verdict).toBe("append");
    expect(c.expected).toBe(16);
    expect(c.gaps + c.repeats).toBe(0);
  });

  it("flags a gap and a repeat within one connection", () => {
    const c = new ContiguityChecker();
    c.check(3, 100, 10);
    const gap = c.check(3, 112, 4);
    expect(gap).toEqual({ verdict: "gap", resync: false, missing: 2, skip: 0 });
    const rep = c.check(3, 114, 4); // expected 116
    expect(rep).toEqual({ verdict: "repeat", resync: false, missing: 2, skip: 0 });
    expect([c.gaps, c.repeats]).toEqual([1, 1]);
  });

  it("treats a new run as a fresh start, not a fault", () => {
    const c = new ContiguityChecker();
    c.check(1, 0, 50);
    const v = c.check(2, 0, 3);
    expect(v.verdict).toBe("start");
    expect(c.gaps + c.repeats).toBe(0);
    expect(c.currentRun).toBe(2);
  });

  it("continues seamlessly after a reconnect when nothing was missed, resyncs otherwise", () => {
    const c = new ContiguityChecker();
    c.check(1, 0, 20);
    c.connected();
    expect(c.check(1, 20, 5).verdict).toBe("append");
    c.connected();
    const v = c.check(1, 400, 5);
    expect(v).toEqual({ verdict: "start", resync: true, missing: 0, skip: 0 });
    expect(c.gaps).toBe(0);
  });

  it("skips the part of a post-reconnect backlog the page already has", () => {
    const c = new ContiguityChecker();
    c.check(4, 0, 100); // holds 0..99
    c.connected();
    // backlog from k = 0 in batches of 40: 0..39 and 40..79 are known, 80..119 is half new
    expect(c.check(4, 0, 40)).toMatchObject({ verdict: "append", skip: 40 });
    expect(c.check(4, 40, 40)).toMatchObject({ verdict: "append", skip: 40 });
    expect(c.check(4, 80, 40)).toMatchObject({ verdict: "append", skip: 20 });
    expect(c.expected).toBe(120);
    expect(c.check(4, 120, 5)).toMatchObject({ verdict: "append", skip: 0 });
    // within a connection an overlap is a fault, not skipped
    expect(c.check(4, 100, 5)).toMatchObject({ verdict: "repeat", missing: 25 });
    expect(c.gaps + c.repeats).toBe(1);
  });

  it("forgets everything when switching session", () => {
    const c = new ContiguityChecker();
    c.check(1, 0, 20);
    c.forget();
    expect(c.expected).toBeNull();
    expect(c.check(1, 500, 1).verdict).toBe("start");
  });
});

describe("overlapMatches", () => {
  const ring = new ColumnRing(["t", "x"] as const, 8);
  // holds k = 10..17 (t = k / 100, x = k^2)
  const held = Array.from({ length: 8 }, (_, i) => 10 + i);
  ring.append({ t: held.map((k) => k / 100), x: held.map((k) => k * k) }, 8);
  const batch = (from: number, n: number, dx = 0) => {
    const ks = Array.from({ length: n }, (_, i) => from + i);
    return { t: ks.map((k) => k / 100), x: ks.map((k) => k * k + dx) };
  };
  it("accepts the same samples and refuses other data under the same k", () => {
    expect(overlapMatches(ring, batch(14, 6), 14, 4, 18)).toBe(true);
    expect(overlapMatches(ring, batch(14, 6, 1e-9), 14, 4, 18)).toBe(false);
  });
  it("refuses when the ring no longer holds that sample", () => {
    expect(overlapMatches(ring, batch(2, 4), 2, 4, 18)).toBe(false);
  });
});
