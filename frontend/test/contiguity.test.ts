import { describe, expect, it } from "vitest";
import { ContiguityChecker } from "../src/contiguity";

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
    expect(gap).toEqual({ verdict: "gap", resync: false, missing: 2 });
    const rep = c.check(3, 114, 4); // expected 116
    expect(rep).toEqual({ verdict: "repeat", resync: false, missing: 2 });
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
    expect(v).toEqual({ verdict: "start", resync: true, missing: 0 });
    expect(c.gaps).toBe(0);
  });

  it("forgets everything when switching session", () => {
    const c = new ContiguityChecker();
    c.check(1, 0, 20);
    c.forget();
    expect(c.expected).toBeNull();
    expect(c.check(1, 500, 1).verdict).toBe("start");
  });
});
