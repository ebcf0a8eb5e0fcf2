import { describe, expect, it } from "vitest";
import { ColumnRing } from "../src/ring";

const cols = ["t", "x"] as const;
const batch = (from: number, n: number) => ({
  t: Array.from({ length: n }, (_, i) => from + i),
  x: Array.from({ length: n }, (_, i) => 10 * (from + i)),
});

describe("ColumnRing", () => {
  it("keeps samples in order until full", () => {
    const r = new ColumnRing(cols, 8);
    r.append(batch(0, 5), 5);
    expect(r.length).toBe(5);
    expect([0, 1, 2, 3, 4].map((i) => r.at("t", i))).toEqual([0, 1, 2, 3, 4]);
    expect(r.last("x")).toBe(40);
  });

  it("overwrites the oldest samples when full, across the wrap", () => {
    const r = new ColumnRing(cols, 8);
    r.append(batch(0, 5), 5);
    r.append(batch(5, 6), 6); // 11 samples into 8 slots
    expect(r.length).toBe(8);
    expect(Array.from({ length: 8 }, (_, i) => r.at("t", i))).toEqual([3, 4, 5, 6, 7, 8, 9, 10]);
    expect(Array.from({ length: 8 }, (_, i) => r.at("x", i))).toEqual([30, 40, 50, 60, 70, 80, 90, 100]);
  });

  it("keeps only the last capacity samples of a huge batch", () => {
    const r = new ColumnRing(cols, 4);
    r.append(batch(0, 2), 2);
    r.append(batch(2, 10), 10);
    expect(Array.from({ length: 4 }, (_, i) => r.at("t", i))).toEqual([8, 9, 10, 11]);
  });

  it("finds the window start by binary search and copies with a stride over the wrap", () => {
    const r = new ColumnRing(cols, 10);
    r.append(batch(0, 7), 7);
    r.append(batch(7, 8), 8); // holds 5..14, physically wrapped
    expect(r.lowerBound("t", 8.5)).toBe(4); // t = 9 is logical index 4
    expect(r.lowerBound("t", -1)).toBe(0);
    expect(r.lowerBound("t", 100)).toBe(10);
    const out = new Float64Array(10);
    const n = r.copyStrided("t", 1, 10, 3, out);
    expect(Array.from(out.subarray(0, n))).toEqual([6, 9, 12]);
    const all = new Float64Array(10);
    expect(r.copyStrided("x", 0, 10, 1, all)).toBe(10);
    expect(Array.from(all)).toEqual([50, 60, 70, 80, 90, 100, 110, 120, 130, 140]);
  });

  it("clears and refuses a bad capacity", () => {
    const r = new ColumnRing(cols, 3);
    r.append(batch(0, 3), 3);
    r.clear();
    expect(r.length).toBe(0);
    expect(Number.isNaN(r.last("t"))).toBe(true);
    expect(() => new ColumnRing(cols, 0)).toThrow(/capacity/);
  });
});
