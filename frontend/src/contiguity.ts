/**
 * Client-side check that the sample stream is contiguous.
 *
 * Every "samples" message carries `run` (the session's run number; a reset starts a new run)
 * and `k0`, the index within that run of its first sample. Batch after batch, k0 must equal
 * the previous k0 plus the previous batch's length. The verdict tells the page what to do:
 *
 * - "append": contiguous, add the samples to the chart buffers;
 * - "start":  first batch of a connection or of a new run: clear the buffers, then add;
 * - "gap":    samples were lost (k0 too large): clear the buffers, then add; counted;
 * - "repeat": samples already seen (k0 too small): clear the buffers, then add; counted.
 *
 * A gap right after a reconnect is expected (the server streams from "now") and is reported
 * as "start" with `resync` set, not as a fault.
 */
export type Verdict = "append" | "start" | "gap" | "repeat";

export interface Check {
  verdict: Verdict;
  /** True when this batch follows a (re)connect and did not continue the old stream. */
  resync: boolean;
  /** For "gap": how many samples are missing; for "repeat": how many were repeated. */
  missing: number;
}

export class ContiguityChecker {
  private run: number | null = null;
  private next: number | null = null;
  private fresh = true;
  /** Faults seen while connected (each one cleared the buffers). */
  gaps = 0;
  repeats = 0;
  /** Batches that started a run or followed a reconnect. */
  starts = 0;

  /** Call when the socket (re)connects: the next batch may legitimately jump. */
  connected(): void {
    this.fresh = true;
  }

  /** Forget everything (switching to another session). */
  forget(): void {
    this.run = null;
    this.next = null;
    this.fresh = true;
  }

  /** The next k0 the checker expects, or null before the first batch. */
  get expected(): number | null {
    return this.next;
  }

  get currentRun(): number | null {
    return this.run;
  }

  check(run: number, k0: number, n: number): Check {
    const fresh = this.fresh;
    this.fresh = false;
    const sameRun = this.run === run && this.next !== null;
    const expected = this.next;
    this.run = run;
    this.next = k0 + n;
    if (sameRun && k0 === expected) return { verdict: "append", resync: false, missing: 0 };
    if (!sameRun || fresh) {
      this.starts++;
      return { verdict: "start", resync: fresh, missing: 0 };
    }
    const diff = k0 - (expected as number);
    if (diff > 0) {
      this.gaps++;
      return { verdict: "gap", resync: false, missing: diff };
    }
    this.repeats++;
    return { verdict: "repeat", resync: false, missing: -diff };
  }
}
