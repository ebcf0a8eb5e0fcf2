import { describe, expect, it } from "vitest";
import { WIRE_COLUMNS } from "../src/generated/wire";
import { backoffDelay, parseMessage } from "../src/stream";
import { viewerUrl } from "../src/viewer";
import { parseCsv } from "../src/runs";
import { errorMessage } from "../src/api";
import { sliderFromSpeed, speedFromSlider } from "../src/controls";

const samples = (n: number, override: Record<string, unknown> = {}) =>
  JSON.stringify({
    type: "samples",
    run: 1,
    k0: 40,
    data: { ...Object.fromEntries(WIRE_COLUMNS.map((c) => [c, Array.from({ length: n }, (_, i) => i)])), ...override },
  });

describe("parseMessage", () => {
  it("accepts a well-formed samples batch", () => {
    const p = parseMessage(samples(3));
    expect(p.kind).toBe("samples");
    if (p.kind === "samples") expect([p.batch.run, p.batch.k0, p.batch.n]).toEqual([1, 40, 3]);
  });
  it("rejects missing columns, unequal lengths and non-finite values", () => {
    expect(parseMessage(samples(3, { F_sr: undefined })).kind).toBe("bad");
    expect(parseMessage(samples(3, { F_sr: [1, 2] })).kind).toBe("bad");
    expect(parseMessage(samples(2, { F_sr: [1, null] })).kind).toBe("bad");
    expect(parseMessage(samples(2, { F_sr: [1, "2"] })).kind).toBe("bad");
    expect(parseMessage('{"type":"samples","run":1,"k0":-1,"data":{}}').kind).toBe("bad");
    expect(parseMessage("{nope").kind).toBe("bad");
    expect(parseMessage('{"type":"other"}').kind).toBe("bad");
  });
  it("passes state and error messages", () => {
    expect(parseMessage('{"type":"error","message":"alpha: too big"}')).toEqual({ kind: "error", message: "alpha: too big" });
    expect(parseMessage('{"type":"state","data":{"id":"default"}}').kind).toBe("state");
  });
});

describe("backoff", () => {
  it("doubles from 250 ms up to 8 s with +-20 % jitter", () => {
    expect(backoffDelay(0, () => 0.5)).toBe(250);
    expect(backoffDelay(3, () => 0.5)).toBe(2000);
    expect(backoffDelay(20, () => 0.5)).toBe(8000);
    expect(backoffDelay(20, () => 0)).toBe(6400);
    expect(backoffDelay(20, () => 1)).toBe(9600);
  });
});

describe("viewerUrl", () => {
  it("uses the page's host and the port the server gives", () => {
    expect(viewerUrl({ protocol: "http:", hostname: "lab-pc" }, { viser_port: 8123 })).toBe("http://lab-pc:8123/");
    expect(viewerUrl({ protocol: "http:", hostname: "::1" }, { viser_port: 8080 })).toBe("http://[::1]:8080/");
  });
  it("guesses no port when the server names none", () => {
    expect(viewerUrl({ protocol: "http:", hostname: "h" }, {})).toBeNull();
    expect(viewerUrl({ protocol: "http:", hostname: "h" }, { viser_port: "8080" })).toBeNull();
    expect(viewerUrl({ protocol: "http:", hostname: "h" }, { viser_port: 70000 })).toBeNull();
  });
});

describe("parseCsv", () => {
  it("reads the simulate columns by name, dropping non-finite rows", () => {
    const head = ["t", ...WIRE_COLUMNS.filter((c) => c !== "t").reverse()].join(",");
    const row = (t: number) => [t, ...WIRE_COLUMNS.filter((c) => c !== "t").reverse().map((c) => (c === "F_sr" ? 2 * t : 0))].join(",");
    const d = parseCsv(`${head}\n${row(0)}\n${row(0.5)}\nnan,${"0,".repeat(11)}0\n`);
    expect(Array.from(d.t)).toEqual([0, 0.5]);
    expect(Array.from(d.F_sr)).toEqual([0, 1]);
    expect(() => parseCsv("t,phi\n0,0\n")).toThrow(/no column/);
  });
});

describe("errorMessage", () => {
  it("names the field of a 422", () => {
    expect(errorMessage(422, { detail: [{ loc: ["body", "alpha"], msg: "must be <= 1" }] })).toBe("alpha: must be <= 1");
    expect(errorMessage(401, { detail: "token required" })).toBe("token required");
    expect(errorMessage(500, null)).toBe("HTTP 500");
  });
});

describe("speed slider", () => {
  it("maps [-1, 1] onto 0.1x .. 10x logarithmically", () => {
    expect(speedFromSlider(-1)).toBe(0.1);
    expect(speedFromSlider(0)).toBe(1);
    expect(speedFromSlider(1)).toBe(10);
    expect(speedFromSlider(sliderFromSpeed(2.5))).toBe(2.5);
  });
});
