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
 * Right after a (re)connect the server first sends the run's backlog, which may overlap what
 * the page already holds: the overlap is skipped (`skip` samples at the front of the batch, up
 * to the whole batch) and the rest appended, so the charts continue without a jump. A batch
 * after a reconnect that does not meet the old stream is a "start" with `resync` set, not a fault.
 */
import type { ColumnRing } from "./ring";

export type Verdict = "append" | "start" | "gap" | "repeat";

export interface Check {
  verdict: Verdict;
  /** True when this batch follows a (re)connect and did not continue the old stream. */
  resync: boolean;
  /** For "gap": how many samples are missing; for "repeat": how many were repeated. */
  missing: number;
  /** For "append": how many leading samples of the batch the page already has (after a reconnect). */
  skip: number;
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
    const expected = this.next as number;
    this.run = run;
    if (sameRun && k0 === expected) {
      this.next = k0 + n;
      return { verdict: "append", resync: false, missing: 0, skip: 0 };
    }
    if (sameRun && fresh && k0 < expected) {
      // The backlog after a reconnect: keep what is new.
      const skip = Math.min(n, expected - k0);
      this.next = Math.max(expected, k0 + n);
      if (skip === n) this.fresh = true; // still inside the backlog: the next batch may overlap too
      return { verdict: "append", resync: false, missing: 0, skip };
    }
    this.next = k0 + n;
    if (!sameRun || fresh) {
      this.starts++;
      return { verdict: "start", resync: fresh, missing: 0, skip: 0 };
    }
    const diff = k0 - expected;
    if (diff > 0) {
      this.gaps++;
      return { verdict: "gap", resync: false, missing: diff, skip: 0 };
    }
    this.repeats++;
    return { verdict: "repeat", resync: false, missing: -diff, skip: 0 };
  }
}

/**
 * Whether the last of the `skip` leading samples of a batch starting at k0 equals, in every
 * column, the sample with the same k held in `ring` (whose newest sample is k = expected - 1).
 * Guards the skip of a post-reconnect backlog: same run number but other data is a new stream.
 */
export function overlapMatches<C extends string>(
  ring: ColumnRing<C>,
  data: Readonly<Record<C, ArrayLike<number>>>,
  k0: number,
  skip: number,
  expected: number,
): boolean {
  if (skip <= 0) return true;
  const idx = ring.length - expected + (k0 + skip - 1);
  if (idx < 0 || idx >= ring.length) return false;
  return ring.columns.every((c) => data[c][skip - 1] === ring.at(c, idx));
}
